//! `backup`, `restore` and `check`.

use super::Ctx;
use crate::store::Store;
use clap::Args;
use std::path::PathBuf;

/// `backup OUT`.
#[derive(Debug, Args)]
pub struct BackupArgs {
    /// Folder to write (must not exist).
    pub out: PathBuf,
}

/// `restore BACKUP`.
#[derive(Debug, Args)]
pub struct RestoreArgs {
    /// A folder written by `backup`.
    pub backup: PathBuf,
}

/// `check`.
#[derive(Debug, Args)]
pub struct CheckArgs {
    /// Print JSON.
    #[arg(long)]
    pub json: bool,
}

/// `ptp-calib backup OUT`.
pub async fn backup(args: &BackupArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if ctx.data.is_fresh() {
        anyhow::bail!("{}: no database to back up", ctx.data.root().display());
    }
    let store = Store::open(&ctx.data).await?;
    let m = store.backup(&args.out).await?;
    store.close().await;
    println!(
        "backup written to {} ({} files, manifest.json lists their SHA-256)",
        args.out.display(),
        m.files.len()
    );
    Ok(())
}

/// `ptp-calib restore BACKUP`.
pub async fn restore(args: &RestoreArgs, ctx: &Ctx) -> anyhow::Result<()> {
    let n = Store::restore(&args.backup, &ctx.data).await?;
    println!("restored {n} files into {}", ctx.data.root().display());
    Ok(())
}

/// `ptp-calib check`: exit code 1 and a list when anything is wrong.
pub async fn check(args: &CheckArgs, ctx: &Ctx) -> anyhow::Result<()> {
    if ctx.data.is_fresh() {
        anyhow::bail!("{}: no database to check", ctx.data.root().display());
    }
    let store = Store::open(&ctx.data).await?;
    let problems = store.check().await?;
    store.close().await;
    if args.json {
        println!(
            "{}",
            serde_json::json!({"ok": problems.is_empty(), "problems": problems})
        );
    } else if problems.is_empty() {
        println!("check: ok (database integrity, foreign keys, every image and thumbnail hash)");
    } else {
        for p in &problems {
            println!("{}: {}", p.kind, p.detail);
        }
    }
    if problems.is_empty() {
        Ok(())
    } else {
        Err(anyhow::anyhow!("check found {} problem(s)", problems.len()))
    }
}
