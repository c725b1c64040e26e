//! `ptp-calib annotators add|list|revoke`.

use super::Ctx;
use crate::store::{Role, Store};
use clap::Subcommand;

/// `annotators ...`.
#[derive(Debug, Subcommand)]
pub enum AnnotatorsCmd {
    /// Create an account and print its token and login link, once.
    Add {
        /// Account name.
        name: String,
        /// Role of the account.
        #[arg(long, value_enum, default_value_t = Role::Annotator)]
        role: Role,
        /// Print JSON.
        #[arg(long)]
        json: bool,
        /// Base of the login link.
        #[arg(long, default_value = "http://127.0.0.1:8080")]
        base_url: String,
    },
    /// List accounts.
    List {
        /// Print JSON.
        #[arg(long)]
        json: bool,
    },
    /// Revoke an account's token; its sessions stop working at once.
    Revoke {
        /// Account name.
        name: String,
    },
}

/// Runs an `annotators` subcommand.
pub async fn run(cmd: &AnnotatorsCmd, ctx: &Ctx) -> anyhow::Result<()> {
    let store = Store::open(&ctx.data).await?;
    match cmd {
        AnnotatorsCmd::Add {
            name,
            role,
            json,
            base_url,
        } => {
            let token = store.create_account(name, *role).await?;
            let login_url = format!("{}/login?token={token}", base_url.trim_end_matches('/'));
            if *json {
                println!(
                    "{}",
                    serde_json::json!({"name": name, "role": role.as_str(), "token": token, "login_url": login_url})
                );
            } else {
                println!("Created {} account {name:?}.", role.as_str());
                println!("Token (shown this once; only its hash is stored): {token}");
                println!("Login link: {login_url}");
            }
        }
        AnnotatorsCmd::List { json } => {
            let rows = store.accounts().await?;
            if *json {
                println!("{}", serde_json::to_string(&rows)?);
            } else if rows.is_empty() {
                println!("No accounts. Create one with `ptp-calib annotators add NAME`.");
            } else {
                println!("{:<24} {:<12} {:<22} status", "name", "role", "created");
                for r in rows {
                    let status = if r.revoked_at_ms.is_some() {
                        "revoked"
                    } else {
                        "active"
                    };
                    println!(
                        "{:<24} {:<12} {:<22} {status}",
                        r.name,
                        r.role,
                        crate::web::annotate::fmt_ms(&r.created_at_ms)
                    );
                }
            }
        }
        AnnotatorsCmd::Revoke { name } => {
            store.revoke_account(name).await?;
            println!("Revoked {name:?}: its token and sessions no longer work.");
        }
    }
    Ok(())
}
