//! How a JSON value is named in error messages, shared by the manifest and its `study`
//! object (a leaf module, so neither imports the other for it).

use serde_json::Value;

/// What kind of JSON value was found, for messages.
pub(crate) fn json_kind(v: &Value) -> &'static str {
    match v {
        Value::Null => "`null`",
        Value::Bool(_) => "a boolean",
        Value::Number(_) => "a number",
        Value::String(_) => "a string",
        Value::Array(_) => "an array",
        Value::Object(_) => "an object",
    }
}
