//! Accounts, tokens and browser sessions. Tokens and session ids are random, shown once, and
//! stored only as SHA-256 hashes; every lookup checks `revoked_at_ms`, so revoking works at once.

use crate::store::now_ms;
use rand::Rng;
use sha2::{Digest, Sha256};
use sqlx::SqlitePool;

/// How long a browser session lasts.
pub const SESSION_MS: i64 = 30 * 24 * 3600 * 1000;

/// An authenticated account.
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct Account {
    /// Row id (`annotators.id`).
    pub id: i64,
    /// Account name.
    pub name: String,
    /// `annotator`, `adjudicator` or `admin`.
    pub role: String,
}

impl Account {
    /// Admins see the progress page.
    pub fn is_admin(&self) -> bool {
        self.role == "admin"
    }
    /// Annotators and adjudicators label steps.
    pub fn labels(&self) -> bool {
        self.role == "annotator" || self.role == "adjudicator"
    }
}

/// One row of `annotators list`.
#[derive(Debug, Clone, serde::Serialize, sqlx::FromRow)]
pub struct AccountRow {
    /// Account name.
    pub name: String,
    /// Role.
    pub role: String,
    /// Creation time (Unix ms).
    pub created_at_ms: i64,
    /// Revocation time (Unix ms), if revoked.
    pub revoked_at_ms: Option<i64>,
}

/// Errors of account management.
#[derive(Debug, thiserror::Error)]
pub enum AccountError {
    /// The name is taken.
    #[error("an account named {0:?} already exists")]
    Exists(String),
    /// No such account.
    #[error("no account named {0:?}")]
    Unknown(String),
    /// The name is not usable.
    #[error("invalid account name {0:?}: use 1-64 letters, digits, '.', '_' or '-'")]
    BadName(String),
    /// Database failure.
    #[error(transparent)]
    Db(#[from] sqlx::Error),
}

/// SHA-256 of a secret, hex.
pub fn hash_secret(secret: &str) -> String {
    hex::encode(Sha256::digest(secret.as_bytes()))
}

/// A fresh random secret: 32 bytes, hex (256 bits).
pub fn new_secret() -> String {
    let bytes: [u8; 32] = rand::rng().random();
    hex::encode(bytes)
}

fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 64
        && name
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || matches!(c, '.' | '_' | '-'))
}

/// Creates an account; returns its token (the only time it exists in clear).
pub async fn create(pool: &SqlitePool, name: &str, role: &str) -> Result<String, AccountError> {
    if !valid_name(name) {
        return Err(AccountError::BadName(name.to_string()));
    }
    let token = new_secret();
    let res = sqlx::query(
        "INSERT INTO annotators (name, role, token_sha256, created_at_ms) VALUES (?, ?, ?, ?)",
    )
    .bind(name)
    .bind(role)
    .bind(hash_secret(&token))
    .bind(now_ms())
    .execute(pool)
    .await;
    match res {
        Ok(_) => Ok(token),
        Err(sqlx::Error::Database(e)) if e.is_unique_violation() => {
            Err(AccountError::Exists(name.to_string()))
        }
        Err(e) => Err(e.into()),
    }
}

/// Replaces an account's token with a fresh one (and un-revokes it); the old token and every
/// session stop working. Returns the new token.
pub async fn rotate_token(pool: &SqlitePool, name: &str) -> Result<String, AccountError> {
    let token = new_secret();
    let mut tx = pool.begin().await?;
    let id: Option<i64> = sqlx::query_scalar(
        "UPDATE annotators SET token_sha256 = ?, revoked_at_ms = NULL WHERE name = ? RETURNING id",
    )
    .bind(hash_secret(&token))
    .bind(name)
    .fetch_optional(&mut *tx)
    .await?;
    let id = id.ok_or_else(|| AccountError::Unknown(name.to_string()))?;
    sqlx::query("DELETE FROM sessions WHERE annotator_id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(token)
}

/// Revokes an account: its token and sessions stop working at once.
pub async fn revoke(pool: &SqlitePool, name: &str) -> Result<(), AccountError> {
    let mut tx = pool.begin().await?;
    let id: Option<i64> = sqlx::query_scalar(
        "UPDATE annotators SET revoked_at_ms = COALESCE(revoked_at_ms, ?) WHERE name = ? RETURNING id",
    )
    .bind(now_ms())
    .bind(name)
    .fetch_optional(&mut *tx)
    .await?;
    let id = id.ok_or_else(|| AccountError::Unknown(name.to_string()))?;
    sqlx::query("DELETE FROM sessions WHERE annotator_id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    sqlx::query("DELETE FROM step_leases WHERE annotator_id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await?;
    tx.commit().await?;
    Ok(())
}

/// Every account, by name.
pub async fn list(pool: &SqlitePool) -> Result<Vec<AccountRow>, sqlx::Error> {
    sqlx::query_as::<_, AccountRow>(
        "SELECT name, role, created_at_ms, revoked_at_ms FROM annotators ORDER BY name",
    )
    .fetch_all(pool)
    .await
}

/// The live (not revoked) account owning this token.
pub async fn by_token(pool: &SqlitePool, token: &str) -> Result<Option<Account>, sqlx::Error> {
    sqlx::query_as::<_, Account>(
        "SELECT id, name, role FROM annotators WHERE token_sha256 = ? AND revoked_at_ms IS NULL",
    )
    .bind(hash_secret(token.trim()))
    .fetch_optional(pool)
    .await
}

/// Opens a browser session for an account; returns the session id for the cookie.
pub async fn open_session(pool: &SqlitePool, account_id: i64) -> Result<String, sqlx::Error> {
    let sid = new_secret();
    let now = now_ms();
    sqlx::query(
        "INSERT INTO sessions (id_sha256, annotator_id, created_at_ms, expires_at_ms) VALUES (?, ?, ?, ?)",
    )
    .bind(hash_secret(&sid))
    .bind(account_id)
    .bind(now)
    .bind(now + SESSION_MS)
    .execute(pool)
    .await?;
    Ok(sid)
}

/// The live account of a session id (not expired, account not revoked).
pub async fn by_session(pool: &SqlitePool, sid: &str) -> Result<Option<Account>, sqlx::Error> {
    sqlx::query_as::<_, Account>(
        "SELECT a.id, a.name, a.role FROM sessions s JOIN annotators a ON a.id = s.annotator_id \
         WHERE s.id_sha256 = ? AND s.expires_at_ms > ? AND a.revoked_at_ms IS NULL",
    )
    .bind(hash_secret(sid))
    .bind(now_ms())
    .fetch_optional(pool)
    .await
}

/// Ends a session (logout).
pub async fn close_session(pool: &SqlitePool, sid: &str) -> Result<(), sqlx::Error> {
    sqlx::query("DELETE FROM sessions WHERE id_sha256 = ?")
        .bind(hash_secret(sid))
        .execute(pool)
        .await?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names() {
        assert!(valid_name("ana"));
        assert!(valid_name("ben.k-2_x"));
        assert!(!valid_name(""));
        assert!(!valid_name("a b"));
        assert!(!valid_name("<script>"));
        assert!(!valid_name(&"x".repeat(65)));
    }

    #[test]
    fn secrets_are_random_and_hash_is_stable() {
        let a = new_secret();
        assert_eq!(a.len(), 64);
        assert_ne!(a, new_secret());
        assert_eq!(hash_secret("x"), hash_secret("x"));
        assert_ne!(hash_secret(&a), a);
    }
}
