//! Reading and writing the result document (`boneset-result/1`).

use boneset_engine::{Reconstruction, RESULT_FORMAT};

/// A result document that could not be read.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ResultError {
    /// Not JSON, or not shaped like a result document.
    #[error("not a boneset result document: {0}")]
    Invalid(String),
    /// A result of another format version.
    #[error("result format is {0:?}, expected \"boneset-result/1\"")]
    WrongFormat(String),
}

/// Parse a result document (as written by the CLI or served by the API), checking its format.
pub fn read_result(bytes: &[u8]) -> Result<Reconstruction, ResultError> {
    let r: Reconstruction =
        serde_json::from_slice(bytes).map_err(|e| ResultError::Invalid(e.to_string()))?;
    if r.format != RESULT_FORMAT {
        return Err(ResultError::WrongFormat(r.format));
    }
    Ok(r)
}

/// Serialise a result document as pretty JSON with a trailing newline.
pub fn write_result(result: &Reconstruction) -> Vec<u8> {
    // Serialising plain data into a Vec cannot fail; non-finite numbers become `null`.
    let mut out = serde_json::to_vec_pretty(result).unwrap_or_default();
    out.push(b'\n');
    out
}
