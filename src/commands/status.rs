//! `ptp-calib status [--json]`: what is stored and how far labelling has come.

use super::Ctx;
use crate::cli::StatusArgs;
use crate::store::Store;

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
