//! `ptp-calib status [--json]`: what is stored and how far labelling has come.

use super::Ctx;
use crate::store::Store;
use clap::Args;

/// `status`.
#[derive(Debug, Args)]
pub struct StatusArgs {
    /// Print JSON instead of a table.
    #[arg(long)]
    pub json: bool,
    /// Annotators a step needs to count as done.
    #[arg(long, default_value_t = 2)]
    pub per_step: u32,
}

/// Runs `status`.
pub async fn run(args: &StatusArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let store = Store::open(&ctx.data).await?;
    let s = store.status(args.per_step).await?;
    if args.json {
        println!("{}", serde_json::to_string(&s)?);
    } else {
        print!("{}", s.table());
    }
    store.close().await;
    Ok(())
}
