//! The domain enums as SQL values, mapped once: [`Label`] and [`Role`] are stored as their
//! `as_str` spelling (`TEXT`), and a stored value that does not parse is a decoding error (never
//! silently another value).

use crate::calib::policy::Label;
use crate::store::Role;
use rusqlite::types::{FromSql, FromSqlError, FromSqlResult, ToSql, ToSqlOutput, ValueRef};

macro_rules! text_enum {
    ($t:ty, $what:literal) => {
        impl ToSql for $t {
            fn to_sql(&self) -> rusqlite::Result<ToSqlOutput<'_>> {
                Ok(ToSqlOutput::from(self.as_str()))
            }
        }

        impl FromSql for $t {
            fn column_result(value: ValueRef<'_>) -> FromSqlResult<Self> {
                let s = value.as_str()?;
                <$t>::parse(s)
                    .ok_or_else(|| FromSqlError::Other(format!("invalid {} {s:?}", $what).into()))
            }
        }
    };
}

text_enum!(Label, "label");
text_enum!(Role, "role");

/// A rusqlite row mapper: `columns!(T { a, b, c })` reads column 0 into `a`, 1 into `b`, and so
/// on (the fields in the order the query selects them); `columns!(T { a, b; c: expr })` sets
/// the fields after `;` to values instead.
macro_rules! columns {
    ($t:ident { $($f:ident),+ $(; $($k:ident : $v:expr),+)? }) => {
        |r: &rusqlite::Row<'_>| {
            let mut col = 0usize..;
            Ok($t {
                $($f: r.get(col.next().expect("an unbounded range"))?,)+
                $($($k: $v,)+)?
            })
        }
    };
}
pub(super) use columns;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_unknown_spellings() {
        let c = rusqlite::Connection::open_in_memory().unwrap();
        for l in [Label::Bad, Label::NotBad] {
            let back: Label = c.query_row("SELECT ?", [l], |r| r.get(0)).unwrap();
            assert_eq!(back, l);
        }
        for r in [Role::Annotator, Role::Adjudicator, Role::Admin] {
            let back: Role = c.query_row("SELECT ?", [r], |row| row.get(0)).unwrap();
            assert_eq!(back, r);
        }
        let bad: rusqlite::Result<Label> = c.query_row("SELECT 'maybe'", [], |r| r.get(0));
        assert!(bad.is_err());
        let bad: rusqlite::Result<Role> = c.query_row("SELECT 'Admin'", [], |r| r.get(0));
        assert!(bad.is_err());
    }
}
