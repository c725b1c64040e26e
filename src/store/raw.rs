//! Test support, hidden from the docs and never used by the app: raw SQL against the store's
//! database, for tests that must set up or inspect rows no store operation reaches (an expired
//! lease, a corrupted row, a label's history).
//!
//! Parameters are any `Serialize` value: a tuple or array binds its elements in order, `()`
//! binds nothing, anything else is one parameter. Rows come back as JSON arrays deserialised
//! into `T` (a tuple, one element per column); SQLite's booleans are integers.
//!
//! Every statement runs as one write of the engine (a query may write: `INSERT ... RETURNING`),
//! so it queues behind the app's writes like any other.

use super::{Store, StoreError};
use rusqlite::types::{Value, ValueRef};
use serde::Serialize;
use serde::de::DeserializeOwned;
use serde_json::Value as Json;

fn params(p: impl Serialize) -> Result<Vec<Value>, StoreError> {
    let v = serde_json::to_value(p).map_err(|e| StoreError::corrupt(e.to_string()))?;
    let list = match v {
        Json::Null => Vec::new(),
        Json::Array(a) => a,
        other => vec![other],
    };
    list.into_iter()
        .map(|j| match j {
            Json::Null => Ok(Value::Null),
            Json::Bool(b) => Ok(Value::Integer(b.into())),
            Json::Number(n) => Ok(match n.as_i64() {
                Some(i) => Value::Integer(i),
                None => Value::Real(n.as_f64().unwrap_or(f64::NAN)),
            }),
            Json::String(s) => Ok(Value::Text(s)),
            other => Err(StoreError::corrupt(format!("cannot bind {other}"))),
        })
        .collect()
}

fn json_of(v: ValueRef<'_>) -> Json {
    match v {
        ValueRef::Null => Json::Null,
        ValueRef::Integer(i) => Json::from(i),
        ValueRef::Real(f) => Json::from(f),
        ValueRef::Text(t) => Json::from(String::from_utf8_lossy(t).into_owned()),
        ValueRef::Blob(b) => Json::from(hex::encode(b)),
    }
}

fn decode<T: DeserializeOwned>(j: Json) -> Result<T, StoreError> {
    serde_json::from_value(j.clone()).map_err(|e| StoreError::corrupt(format!("{j}: {e}")))
}

#[doc(hidden)]
impl Store {
    /// Test support: records that the queue gave `step` to `annotator` (the work row `next`
    /// writes), so their saves of it follow the queue's rule without walking the queue there.
    pub async fn give_step(&self, step: i64, annotator: i64) -> Result<(), StoreError> {
        self.write(move |c, now| super::queue::mark_seen(c, step, annotator, now))
            .await
    }

    /// Test support: runs one statement; returns the rows it changed.
    pub async fn raw_execute(&self, sql: &str, p: impl Serialize) -> Result<usize, StoreError> {
        let (sql, p) = (sql.to_string(), params(p)?);
        self.write(move |c, _| c.execute(&sql, rusqlite::params_from_iter(p)))
            .await
    }

    /// Test support: every row of a query, each deserialised from a JSON array into `T`.
    pub async fn raw_rows<T: DeserializeOwned>(
        &self,
        sql: &str,
        p: impl Serialize,
    ) -> Result<Vec<T>, StoreError> {
        let (sql, p) = (sql.to_string(), params(p)?);
        let rows: Vec<Vec<Json>> = self
            .write(move |c, _| {
                let mut st = c.prepare(&sql)?;
                let n = st.column_count();
                st.query_map(rusqlite::params_from_iter(p), |r| {
                    (0..n).map(|i| Ok(json_of(r.get_ref(i)?))).collect()
                })?
                .collect::<rusqlite::Result<Vec<Vec<Json>>>>()
            })
            .await?;
        rows.into_iter().map(|r| decode(Json::Array(r))).collect()
    }

    /// Test support: the first row (an error when there is none).
    pub async fn raw_row<T: DeserializeOwned>(
        &self,
        sql: &str,
        p: impl Serialize,
    ) -> Result<T, StoreError> {
        self.raw_rows(sql, p)
            .await?
            .into_iter()
            .next()
            .ok_or_else(|| StoreError::corrupt("the query returned no row"))
    }

    /// Test support: the first column of every row.
    pub async fn raw_column<T: DeserializeOwned>(
        &self,
        sql: &str,
        p: impl Serialize,
    ) -> Result<Vec<T>, StoreError> {
        let rows: Vec<Vec<Json>> = self.raw_rows(sql, p).await?;
        rows.into_iter()
            .map(|r| decode(r.into_iter().next().unwrap_or(Json::Null)))
            .collect()
    }

    /// Test support: the first column of the first row (an error when there is no row).
    pub async fn raw_scalar<T: DeserializeOwned>(
        &self,
        sql: &str,
        p: impl Serialize,
    ) -> Result<T, StoreError> {
        self.raw_column(sql, p)
            .await?
            .into_iter()
            .next()
            .ok_or_else(|| StoreError::corrupt("the query returned no row"))
    }
}
