//! Client labels of cases and jobs: key/value strings a client sets at creation (the part
//! `labels` of a case upload, the field `labels` of `POST /v1/jobs`) so that an integration
//! finds its work again by its own ids (`label=key:value` on the listings).

use crate::problem::Problem;
use crate::store::Labels;
use serde_json::Value;

/// Labels per case or job, at most.
pub const MAX_LABELS: usize = 16;
/// Characters of a key, at most (at least 1).
pub const MAX_KEY_CHARS: usize = 63;
/// Characters of a value, at most.
pub const MAX_VALUE_CHARS: usize = 255;

const KEY_RULE: &str =
    "a label key is 1-63 characters of lower-case letters, digits, `.`, `_`, `-` and `/`";

/// Why `key` is not a label key, if it is not.
pub fn check_key(key: &str) -> Result<(), String> {
    let shown = shown(key);
    if key.is_empty() {
        return Err(format!("a label key is empty; {KEY_RULE}"));
    }
    if key.chars().count() > MAX_KEY_CHARS {
        return Err(format!("the label key `{shown}` is too long; {KEY_RULE}"));
    }
    if let Some(c) = key
        .chars()
        .find(|c| !matches!(c, 'a'..='z' | '0'..='9' | '.' | '_' | '-' | '/'))
    {
        return Err(format!(
            "the label key `{shown}` contains `{}`; {KEY_RULE}",
            c.escape_debug()
        ));
    }
    Ok(())
}

/// Why `value` is not the value of label `key`, if it is not.
pub fn check_value(key: &str, value: &str) -> Result<(), String> {
    if value.chars().count() > MAX_VALUE_CHARS {
        return Err(format!(
            "the value of label `{key}` is {} characters long; at most {MAX_VALUE_CHARS} are allowed",
            value.chars().count()
        ));
    }
    if value.chars().any(char::is_control) {
        return Err(format!(
            "the value of label `{key}` contains a control character; use printable text"
        ));
    }
    Ok(())
}

/// A key as quoted in an error: escaped and cut short (it may be anything a client sent).
fn shown(key: &str) -> String {
    let mut s: String = key.chars().take(MAX_KEY_CHARS + 1).collect();
    if s.len() < key.len() {
        s.push('…');
    }
    s.escape_debug().to_string()
}

/// The labels in `value` (a JSON object of strings), or a `422` problem naming `field` and
/// saying what to fix.
pub fn parse(value: &Value, field: &str) -> Result<Labels, Problem> {
    let bad = |detail: String| Problem::invalid(field, detail);
    let Some(map) = value.as_object() else {
        return Err(bad(format!(
            "`{field}` must be a JSON object of strings, such as {{\"patient\": \"p-17\"}}"
        )));
    };
    if map.len() > MAX_LABELS {
        return Err(bad(format!(
            "`{field}` has {} labels; at most {MAX_LABELS} are allowed",
            map.len()
        )));
    }
    let mut out = Labels::new();
    for (k, v) in map {
        check_key(k).map_err(bad)?;
        let Some(v) = v.as_str() else {
            return Err(bad(format!(
                "the value of label `{k}` must be a string (write numbers as text, e.g. \"17\")"
            )));
        };
        check_value(k, v).map_err(bad)?;
        out.insert(k.clone(), v.to_string());
    }
    Ok(out)
}

/// A `label=key:value` filter of a listing.
pub fn parse_filter(s: &str) -> Result<(String, String), Problem> {
    let bad = |detail: String| Problem::invalid("label", detail);
    let Some((k, v)) = s.split_once(':') else {
        return Err(bad(format!(
            "the filter `label={}` has no `:`; write `label=key:value`",
            shown(s)
        )));
    };
    check_key(k).map_err(bad)?;
    check_value(k, v).map_err(bad)?;
    Ok((k.to_string(), v.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn labels_are_bounded_and_say_what_to_fix() {
        let ok = parse(&json!({"patient": "p-17", "ward/bed.no_1-a": ""}), "labels").unwrap();
        assert_eq!(ok.len(), 2);
        let long_key = "k".repeat(64);
        let many: serde_json::Map<String, Value> =
            (0..17).map(|i| (format!("k{i}"), json!("v"))).collect();
        for (bad, says) in [
            (json!(["a"]), "must be a JSON object"),
            (json!({"Patient": "x"}), "contains `P`"),
            (json!({"": "x"}), "is empty"),
            (json!({long_key: "x"}), "too long"),
            (json!({"a b": "x"}), "contains ` `"),
            (json!({"n": 17}), "must be a string"),
            (json!({"n": "x".repeat(256)}), "256 characters"),
            (json!({"n": "a\nb"}), "control character"),
            (Value::Object(many), "17 labels"),
        ] {
            let p = parse(&bad, "labels").unwrap_err();
            assert_eq!(p.status, 422);
            assert!(p.detail.contains(says), "{bad}: {}", p.detail);
            assert_eq!(p.extensions["field"], "labels");
        }
        assert!(
            parse(&json!({"n": "é".repeat(255)}), "labels").is_ok(),
            "characters, not bytes"
        );
    }

    #[test]
    fn filters_split_at_the_first_colon() {
        assert_eq!(
            parse_filter("ward/bed:3: left").unwrap(),
            ("ward/bed".into(), "3: left".into())
        );
        assert_eq!(parse_filter("k:").unwrap(), ("k".into(), String::new()));
        assert!(parse_filter("novalue")
            .unwrap_err()
            .detail
            .contains("no `:`"));
        assert!(parse_filter("K:v").is_err());
    }
}
