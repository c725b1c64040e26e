//! Accounts, tokens and browser sessions. Tokens and session ids are random, shown once, and
//! stored only as SHA-256 hashes; every lookup checks `revoked_at_ms`, so revoking works at once.

use super::sql_types::columns;
use super::{Store, StoreError, now_ms};
use rand::Rng;
use rusqlite::{Connection, OptionalExtension};
use sha2::{Digest, Sha256};

/// How long a browser session lasts.
pub const SESSION_MS: i64 = 30 * 24 * 3600 * 1000;

/// Most live browser sessions one account keeps: opening another ends its oldest (a person has
/// a few browsers, not hundreds; logins cannot grow the table without bound).
pub const MAX_SESSIONS_PER_ACCOUNT: i64 = 16;

/// Deletes every expired session (inside a write).
fn prune_expired(c: &Connection, now: i64) -> rusqlite::Result<usize> {
    c.prepare_cached("DELETE FROM sessions WHERE expires_at_ms <= ?")?
        .execute([now])
}

/// What an account may do. Stored as its lowercase name (`annotator`, `adjudicator`, `admin`);
/// the same spelling on the command line (`--role`), in JSON and on the pages.
#[derive(
    Debug, Clone, Copy, PartialEq, Eq, Hash, clap::ValueEnum, serde::Serialize, serde::Deserialize,
)]
#[serde(rename_all = "lowercase")]
pub enum Role {
    /// Labels steps (and sees no one else's labels).
    Annotator,
    /// Sees agreement and every annotator's labels, resolves disagreements; never labels.
    Adjudicator,
    /// Sees progress and agreement, adjudicates, exports; never labels.
    Admin,
}

impl Role {
    /// The role's name, as stored and shown.
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Annotator => "annotator",
            Role::Adjudicator => "adjudicator",
            Role::Admin => "admin",
        }
    }

    /// Parses the stored spelling.
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "annotator" => Some(Role::Annotator),
            "adjudicator" => Some(Role::Adjudicator),
            "admin" => Some(Role::Admin),
            _ => None,
        }
    }

    /// Only annotators label steps: a role that sees others' labels (adjudicator, admin) never
    /// labels, so no label is ever given after reading someone else's (blindness by role).
    pub fn labels(self) -> bool {
        self == Role::Annotator
    }

    /// Adjudicators and admins see agreement and decide disagreements.
    pub fn reviews(self) -> bool {
        matches!(self, Role::Adjudicator | Role::Admin)
    }

    /// Admins see progress and calibration.
    pub fn is_admin(self) -> bool {
        self == Role::Admin
    }
}

impl std::fmt::Display for Role {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

/// An authenticated account.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Account {
    /// Row id (`annotators.id`).
    pub id: i64,
    /// Account name.
    pub name: String,
    /// What it may do.
    pub role: Role,
}

impl Account {
    /// Admins see the progress page.
    pub fn is_admin(&self) -> bool {
        self.role.is_admin()
    }
    /// Only annotators label steps (see [`Role::labels`]).
    pub fn labels(&self) -> bool {
        self.role.labels()
    }
    /// Adjudicators and admins review.
    pub fn reviews(&self) -> bool {
        self.role.reviews()
    }
}

/// One row of `annotators list`.
#[derive(Debug, Clone, serde::Serialize)]
pub struct AccountRow {
    /// Account name.
    pub name: String,
    /// Role.
    pub role: Role,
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
    Db(#[from] StoreError),
}

impl From<rusqlite::Error> for AccountError {
    fn from(e: rusqlite::Error) -> Self {
        AccountError::Db(e.into())
    }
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

/// The live account owning this token (inside a read or write transaction).
fn by_token_in(c: &Connection, token: &str) -> rusqlite::Result<Option<Account>> {
    c.prepare_cached(
        "SELECT id, name, role FROM annotators WHERE token_sha256 = ? AND revoked_at_ms IS NULL",
    )?
    .query_row(
        [hash_secret(token.trim())],
        columns!(Account { id, name, role }),
    )
    .optional()
}

/// Account management (the CLI) and authentication (the web), all on the engine.
impl Store {
    /// Creates an account; returns its token (the only time it exists in clear).
    pub async fn create_account(&self, name: &str, role: Role) -> Result<String, AccountError> {
        if !valid_name(name) {
            return Err(AccountError::BadName(name.to_string()));
        }
        let token = new_secret();
        let (name, hash) = (name.to_string(), hash_secret(&token));
        self.engine()
            .write(move |c, now| {
                let res = c
                    .prepare_cached(
                        "INSERT INTO annotators (name, role, token_sha256, created_at_ms)                          VALUES (?, ?, ?, ?)",
                    )?
                    .execute(rusqlite::params![name, role, hash, now])
                    .map_err(StoreError::from);
                match res {
                    Ok(_) => Ok(()),
                    Err(e) if e.is_unique_violation() => Err(AccountError::Exists(name)),
                    Err(e) => Err(e.into()),
                }
            })
            .await?;
        Ok(token)
    }

    /// Replaces an account's token with a fresh one (and un-revokes it); the old token and every
    /// session stop working. Returns the new token.
    pub async fn rotate_token(&self, name: &str) -> Result<String, AccountError> {
        let token = new_secret();
        let (name, hash) = (name.to_string(), hash_secret(&token));
        self.engine()
            .write(move |c, _| {
                let id: Option<i64> = c
                    .prepare_cached(
                        "UPDATE annotators SET token_sha256 = ?, revoked_at_ms = NULL                          WHERE name = ? RETURNING id",
                    )?
                    .query_row(rusqlite::params![hash, name], |r| r.get(0))
                    .optional()?;
                let id = id.ok_or(AccountError::Unknown(name))?;
                c.prepare_cached("DELETE FROM sessions WHERE annotator_id = ?")?
                    .execute([id])?;
                Ok::<_, AccountError>(())
            })
            .await?;
        Ok(token)
    }

    /// Revokes an account: its token and sessions stop working at once.
    pub async fn revoke_account(&self, name: &str) -> Result<(), AccountError> {
        let name = name.to_string();
        self.engine()
            .write(move |c, now| {
                let id: Option<i64> = c
                    .prepare_cached(
                        "UPDATE annotators SET revoked_at_ms = COALESCE(revoked_at_ms, ?)                          WHERE name = ? RETURNING id",
                    )?
                    .query_row(rusqlite::params![now, name], |r| r.get(0))
                    .optional()?;
                let id = id.ok_or(AccountError::Unknown(name))?;
                c.prepare_cached("DELETE FROM sessions WHERE annotator_id = ?")?
                    .execute([id])?;
                c.prepare_cached("DELETE FROM step_leases WHERE annotator_id = ?")?
                    .execute([id])?;
                Ok(())
            })
            .await
    }

    /// Every account, by name.
    pub async fn accounts(&self) -> Result<Vec<AccountRow>, StoreError> {
        self.read(|c| {
            c.prepare_cached(
                "SELECT name, role, created_at_ms, revoked_at_ms FROM annotators ORDER BY name",
            )?
            .query_map(
                [],
                columns!(AccountRow {
                    name,
                    role,
                    created_at_ms,
                    revoked_at_ms
                }),
            )?
            .collect()
        })
        .await
    }

    /// The live (not revoked) account owning this token.
    pub async fn account_by_token(&self, token: &str) -> Result<Option<Account>, StoreError> {
        self.read_inline(|c| by_token_in(c, token))
    }

    /// The live account of a session id (not expired, account not revoked).
    pub async fn account_by_session(&self, sid: &str) -> Result<Option<Account>, StoreError> {
        let hash = hash_secret(sid);
        self.read_inline(|c| {
            c.prepare_cached(
                "SELECT a.id, a.name, a.role FROM sessions s \
                 JOIN annotators a ON a.id = s.annotator_id \
                 WHERE s.id_sha256 = ? AND s.expires_at_ms > ? AND a.revoked_at_ms IS NULL",
            )?
            .query_row(
                rusqlite::params![hash, now_ms()],
                columns!(Account { id, name, role }),
            )
            .optional()
        })
    }

    /// Opens a browser session for the live account owning `token`: the account and the session
    /// id for the cookie, or `None` for an unknown or revoked token. One write: the token is
    /// checked in the same transaction that stores the session, which also deletes every
    /// expired session and the account's oldest beyond [`MAX_SESSIONS_PER_ACCOUNT`].
    pub async fn open_session(&self, token: &str) -> Result<Option<(Account, String)>, StoreError> {
        let token = token.to_string();
        self.write(move |c, now| {
            let Some(account) = by_token_in(c, &token)? else {
                return Ok(None);
            };
            prune_expired(c, now)?;
            let sid = new_secret();
            c.prepare_cached(
                "INSERT INTO sessions (id_sha256, annotator_id, created_at_ms, expires_at_ms) \
                     VALUES (?, ?, ?, ?)",
            )?
            .execute(rusqlite::params![
                hash_secret(&sid),
                account.id,
                now,
                now + SESSION_MS
            ])?;
            c.prepare_cached(
                "DELETE FROM sessions WHERE annotator_id = ?1 AND rowid NOT IN \
                 (SELECT rowid FROM sessions WHERE annotator_id = ?1 \
                  ORDER BY created_at_ms DESC, rowid DESC LIMIT ?2)",
            )?
            .execute(rusqlite::params![account.id, MAX_SESSIONS_PER_ACCOUNT])?;
            Ok(Some((account, sid)))
        })
        .await
    }

    /// Deletes every expired session (the server does at start; each login does too). Returns
    /// how many.
    pub async fn prune_sessions(&self) -> Result<usize, StoreError> {
        self.write(prune_expired).await
    }

    /// Ends a session (logout).
    pub async fn close_session(&self, sid: &str) -> Result<(), StoreError> {
        let hash = hash_secret(sid);
        self.write(move |c, _| {
            c.prepare_cached("DELETE FROM sessions WHERE id_sha256 = ?")?
                .execute([hash])?;
            Ok(())
        })
        .await
    }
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
