//! Text cells of the CSV files ptp-calib writes, safe to open in a spreadsheet.
//!
//! A spreadsheet treats a cell that starts with `=`, `+`, `-`, `@`, a tab or a carriage return
//! as a formula (CSV injection). Every *text* column of every CSV ptp-calib writes (episode ids,
//! frontier letters, annotator names, categories, notes, run names) goes through [`text`], which
//! prefixes such a cell with `'`, as OWASP advises: the spreadsheet then shows the text as it
//! is. Numeric columns (step numbers, scores, rates) are written as they are: a number is never
//! a formula, and a negative number must stay a number.
//!
//! The prefix is reversible, so the labels CSV reads its own export back unchanged
//! ([`restore`]): a cell is prefixed when it matches `'*[=+\-@\t\r]…` (any run of quotes, then a
//! trigger), and a cell read back loses one leading `'` when it matches `'+[=+\-@\t\r]…`. Every
//! other cell, e.g. `O'Brien` or `'quoted'`, is written and read unchanged.
//!
//! ```
//! use ptp_calib::csv_cell::{restore, text};
//! assert_eq!(text("=1+2"), "'=1+2");
//! assert_eq!(text("-x"), "'-x");
//! assert_eq!(text("'=1+2"), "''=1+2");
//! assert_eq!(text("kitchen"), "kitchen");
//! for s in ["=1+2", "-x", "'=1+2", "@SUM(A1)", "'quoted'", "ep-1", ""] {
//!     assert_eq!(restore(&text(s)), s);
//! }
//! ```

use std::borrow::Cow;

/// The first characters that make a spreadsheet read a cell as a formula.
const TRIGGERS: [char; 6] = ['=', '+', '-', '@', '\t', '\r'];

/// True when `s`, after any leading `'`s, starts with a formula trigger.
fn quoted_trigger(s: &str) -> bool {
    s.trim_start_matches('\'').starts_with(TRIGGERS)
}

/// A text cell as written: prefixed with `'` when a spreadsheet would read it as a formula
/// (see the module docs).
pub fn text(s: &str) -> Cow<'_, str> {
    if quoted_trigger(s) {
        Cow::Owned(format!("'{s}"))
    } else {
        Cow::Borrowed(s)
    }
}

/// A text cell as read back: the inverse of [`text`] (one leading `'` dropped when a trigger
/// follows the quotes).
pub fn restore(s: &str) -> &str {
    match s.strip_prefix('\'') {
        Some(rest) if quoted_trigger(rest) => rest,
        _ => s,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn every_trigger_is_neutralised() {
        for t in TRIGGERS {
            let cell = format!("{t}cmd|' /C calc'!A0");
            assert_eq!(text(&cell), format!("'{cell}"));
        }
        for plain in [
            "A", "ep_1", "1.5", "kitchen", "O'Brien", "'quoted'", " =x", "",
        ] {
            assert_eq!(text(plain), plain, "{plain:?}");
        }
    }

    proptest! {
        #[test]
        fn text_then_restore_is_the_identity(s in "['=+@a\\-\t\r]{0,6}\\PC{0,4}") {
            let written = text(&s);
            prop_assert!(!written.starts_with(TRIGGERS), "{:?} written as {:?}", s, written);
            prop_assert_eq!(restore(&written), s.as_str());
        }
    }
}
