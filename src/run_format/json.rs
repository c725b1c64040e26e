//! JSON parsing that tolerates the non-standard `NaN`, `Infinity` and `-Infinity` tokens.
//!
//! Python's `json.dump` writes a NaN logit as a bare `NaN`. Refusing that as "invalid JSON at
//! line 41" would hide the real problem, so such tokens outside strings become marker strings
//! that the reader reports as "must be a finite number, got NaN" at the right JSON path.

use serde_json::Value;

/// Prefix of the marker strings standing for non-finite numbers (a control character, which
/// cannot appear unescaped in a logged string).
pub(crate) const NONFINITE: char = '\u{1}';

/// Parses `text`; on failure retries with non-finite tokens turned into markers. The error is
/// always the one of the original text, so positions stay right.
pub(crate) fn parse(text: &str) -> Result<Value, serde_json::Error> {
    match serde_json::from_str(text) {
        Ok(v) => Ok(v),
        Err(e) => {
            if text.contains("NaN") || text.contains("Infinity") {
                if let Ok(v) = serde_json::from_str(&mark_nonfinite(text)) {
                    return Ok(v);
                }
            }
            Err(e)
        }
    }
}

/// The text with each bare `NaN` / `Infinity` / `-Infinity` (outside strings) replaced by a
/// marker string `"\u0001NaN"` etc.
fn mark_nonfinite(text: &str) -> String {
    let mut out = String::with_capacity(text.len() + 64);
    let mut in_string = false;
    let mut escaped = false;
    let mut rest = text;
    while let Some(ch) = rest.chars().next() {
        if in_string {
            out.push(ch);
            if escaped {
                escaped = false;
            } else if ch == '\\' {
                escaped = true;
            } else if ch == '"' {
                in_string = false;
            }
            rest = &rest[ch.len_utf8()..];
            continue;
        }
        let token = ["-Infinity", "Infinity", "NaN"]
            .into_iter()
            .find(|t| rest.starts_with(t));
        if let Some(t) = token {
            out.push_str("\"\\u0001");
            out.push_str(t);
            out.push('"');
            rest = &rest[t.len()..];
            continue;
        }
        if ch == '"' {
            in_string = true;
        }
        out.push(ch);
        rest = &rest[ch.len_utf8()..];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tokens_outside_strings_become_markers() {
        let v =
            parse(r#"{"a": NaN, "b": -Infinity, "c": "NaN Infinity", "d": [Infinity]}"#).unwrap();
        assert_eq!(v["a"], Value::String(format!("{NONFINITE}NaN")));
        assert_eq!(v["b"], Value::String(format!("{NONFINITE}-Infinity")));
        assert_eq!(v["c"], Value::String("NaN Infinity".into()));
        assert_eq!(v["d"][0], Value::String(format!("{NONFINITE}Infinity")));
    }

    #[test]
    fn escaped_quotes_keep_string_state() {
        let v = parse(r#"{"q": "say \"NaN\"", "x": NaN}"#).unwrap();
        assert_eq!(v["q"], Value::String("say \"NaN\"".into()));
        assert!(v["x"].as_str().unwrap().starts_with(NONFINITE));
    }

    #[test]
    fn real_syntax_errors_keep_their_position() {
        let e = parse("{\n\"a\": NaN,\n}").unwrap_err();
        assert_eq!(e.line(), 2);
    }
}
