//! JSON parsing that tolerates the non-standard `NaN`, `Infinity` and `-Infinity` tokens.
//!
//! Python's `json.dump` writes a NaN logit as a bare `NaN`. Refusing that as "invalid JSON at
//! line 41" would hide the real problem, so such tokens outside strings become marker strings
//! that the reader reports as "must be a finite number, got NaN" at the right JSON path.
//!
//! The text is parsed into [`Json`], a value that borrows its strings from the text where it can
//! and keeps an object's fields as a list: the reader walks it once, so it is built and dropped
//! far more cheaply than a `serde_json::Value`, with the same numbers, the same errors and the
//! same rule for a key given twice (the last one counts).

use serde::de::{self, Deserialize, Deserializer, MapAccess, SeqAccess, Visitor};
use serde_json::Number;
use std::borrow::Cow;
use std::fmt;

/// Prefix of the marker strings standing for non-finite numbers (a control character, which
/// cannot appear unescaped in a logged string).
pub(crate) const NONFINITE: char = '\u{1}';

/// A JSON value as parsed from a text: strings borrowed from it unless they hold escapes.
#[derive(Debug, Clone, PartialEq)]
pub(crate) enum Json<'a> {
    /// `null`.
    Null,
    /// `true` or `false`.
    Bool(bool),
    /// A number, exactly as `serde_json::Value` holds it.
    Number(Number),
    /// A string.
    String(Cow<'a, str>),
    /// An array.
    Array(Vec<Json<'a>>),
    /// An object.
    Object(Fields<'a>),
}

/// An object's fields, in the order written.
#[derive(Debug, Clone, PartialEq, Default)]
pub(crate) struct Fields<'a>(Vec<(Cow<'a, str>, Json<'a>)>);

impl<'a> Fields<'a> {
    /// The value of field `key`; of the last one when the key is written twice.
    pub(crate) fn get(&self, key: &str) -> Option<&Json<'a>> {
        self.0.iter().rev().find(|(k, _)| k == key).map(|(_, v)| v)
    }

    fn into_owned(self) -> Fields<'static> {
        Fields(
            self.0
                .into_iter()
                .map(|(k, v)| (Cow::Owned(k.into_owned()), v.into_owned()))
                .collect(),
        )
    }
}

impl<'a> Json<'a> {
    /// The array, if this is one.
    pub(crate) fn as_array(&self) -> Option<&Vec<Json<'a>>> {
        match self {
            Json::Array(a) => Some(a),
            _ => None,
        }
    }

    /// The object, if this is one.
    pub(crate) fn as_object(&self) -> Option<&Fields<'a>> {
        match self {
            Json::Object(m) => Some(m),
            _ => None,
        }
    }

    /// True for `null`.
    pub(crate) fn is_null(&self) -> bool {
        matches!(self, Json::Null)
    }

    /// The number as a `u64`, as `serde_json::Value::as_u64` gives it.
    pub(crate) fn as_u64(&self) -> Option<u64> {
        match self {
            Json::Number(n) => n.as_u64(),
            _ => None,
        }
    }

    /// The number as an `f64`, as `serde_json::Value::as_f64` gives it.
    pub(crate) fn as_f64(&self) -> Option<f64> {
        match self {
            Json::Number(n) => n.as_f64(),
            _ => None,
        }
    }

    fn into_owned(self) -> Json<'static> {
        match self {
            Json::Null => Json::Null,
            Json::Bool(b) => Json::Bool(b),
            Json::Number(n) => Json::Number(n),
            Json::String(s) => Json::String(Cow::Owned(s.into_owned())),
            Json::Array(a) => Json::Array(a.into_iter().map(Json::into_owned).collect()),
            Json::Object(m) => Json::Object(m.into_owned()),
        }
    }
}

impl<'a> std::ops::Index<&str> for Json<'a> {
    type Output = Json<'a>;
    /// Field `key` of an object, `null` when absent or not an object.
    fn index(&self, key: &str) -> &Json<'a> {
        self.as_object()
            .and_then(|m| m.get(key))
            .unwrap_or(&Json::Null)
    }
}

impl<'a> std::ops::Index<usize> for Json<'a> {
    type Output = Json<'a>;
    /// Element `i` of an array, `null` when absent or not an array.
    fn index(&self, i: usize) -> &Json<'a> {
        self.as_array()
            .and_then(|a| a.get(i))
            .unwrap_or(&Json::Null)
    }
}

/// A string or key, borrowed from the text when it holds no escape.
struct Text<'a>(Cow<'a, str>);

impl<'de: 'a, 'a> Deserialize<'de> for Text<'a> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Text<'de>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("a string")
            }
            fn visit_borrowed_str<E: de::Error>(self, s: &'de str) -> Result<Text<'de>, E> {
                Ok(Text(Cow::Borrowed(s)))
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Text<'de>, E> {
                Ok(Text(Cow::Owned(s.to_owned())))
            }
            fn visit_string<E: de::Error>(self, s: String) -> Result<Text<'de>, E> {
                Ok(Text(Cow::Owned(s)))
            }
        }
        d.deserialize_str(V)
    }
}

impl<'de: 'a, 'a> Deserialize<'de> for Json<'a> {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Json<'de>;
            fn expecting(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
                f.write_str("any valid JSON value")
            }
            fn visit_bool<E>(self, b: bool) -> Result<Json<'de>, E> {
                Ok(Json::Bool(b))
            }
            fn visit_i64<E>(self, i: i64) -> Result<Json<'de>, E> {
                Ok(Json::Number(i.into()))
            }
            fn visit_u64<E>(self, u: u64) -> Result<Json<'de>, E> {
                Ok(Json::Number(u.into()))
            }
            fn visit_f64<E>(self, f: f64) -> Result<Json<'de>, E> {
                Ok(Number::from_f64(f).map_or(Json::Null, Json::Number))
            }
            fn visit_borrowed_str<E: de::Error>(self, s: &'de str) -> Result<Json<'de>, E> {
                Ok(Json::String(Cow::Borrowed(s)))
            }
            fn visit_str<E: de::Error>(self, s: &str) -> Result<Json<'de>, E> {
                Ok(Json::String(Cow::Owned(s.to_owned())))
            }
            fn visit_string<E: de::Error>(self, s: String) -> Result<Json<'de>, E> {
                Ok(Json::String(Cow::Owned(s)))
            }
            fn visit_none<E>(self) -> Result<Json<'de>, E> {
                Ok(Json::Null)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Json<'de>, D::Error> {
                Deserialize::deserialize(d)
            }
            fn visit_unit<E>(self) -> Result<Json<'de>, E> {
                Ok(Json::Null)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Json<'de>, A::Error> {
                let mut a = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
                while let Some(v) = seq.next_element()? {
                    a.push(v);
                }
                Ok(Json::Array(a))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Json<'de>, A::Error> {
                // The objects of a run folder have a handful of fields: one allocation.
                let mut fields = Vec::with_capacity(map.size_hint().unwrap_or(8).min(64));
                while let Some(Text(k)) = map.next_key()? {
                    let v = map.next_value()?;
                    fields.push((k, v));
                }
                Ok(Json::Object(Fields(fields)))
            }
        }
        d.deserialize_any(V)
    }
}

/// Parses `text`; on failure retries with non-finite tokens turned into markers. The error is
/// always the one of the original text, so positions stay right.
pub(crate) fn parse(text: &str) -> Result<Json<'_>, serde_json::Error> {
    match serde_json::from_str(text) {
        Ok(v) => Ok(v),
        Err(e) => {
            if text.contains("NaN") || text.contains("Infinity") {
                if let Ok(v) = serde_json::from_str::<Json>(&mark_nonfinite(text)) {
                    return Ok(v.into_owned());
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
        assert_eq!(v["a"], Json::String(format!("{NONFINITE}NaN").into()));
        assert_eq!(v["b"], Json::String(format!("{NONFINITE}-Infinity").into()));
        assert_eq!(v["c"], Json::String("NaN Infinity".into()));
        assert_eq!(
            v["d"][0],
            Json::String(format!("{NONFINITE}Infinity").into())
        );
    }

    #[test]
    fn escaped_quotes_keep_string_state() {
        let v = parse(r#"{"q": "say \"NaN\"", "x": NaN}"#).unwrap();
        assert_eq!(v["q"], Json::String("say \"NaN\"".into()));
        assert!(matches!(&v["x"], Json::String(s) if s.starts_with(NONFINITE)));
    }

    #[test]
    fn real_syntax_errors_keep_their_position() {
        let e = parse("{\n\"a\": NaN,\n}").unwrap_err();
        assert_eq!(e.line(), 2);
    }
}
