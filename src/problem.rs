//! Problem documents (RFC 9457): the one error type of the API layer, also stored as the
//! `error` of a failed job. Each has a stable `type` (`urn:boneset:problem:<slug>`) and a
//! `detail` that says what to fix; internals never appear in it.
//!
//! A document, not a response: its `status` is the HTTP status code the RFC makes part of
//! it (hence `http::StatusCode`), but how it is sent, and how the other modules' errors
//! become problems, is the API's business (`api::errors`).

use crate::lifecycle::GivenUp;
use http::StatusCode;
use serde::{Deserialize, Serialize};
use serde_json::{Map, Value};

/// The media type of problem documents.
pub const PROBLEM_JSON: &str = "application/problem+json";

/// An RFC 9457 problem document.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Problem {
    /// Stable machine-readable type, `urn:boneset:problem:<slug>`.
    #[serde(rename = "type")]
    pub type_uri: String,
    /// Short summary of the type.
    pub title: String,
    /// The HTTP status code.
    pub status: u16,
    /// What went wrong in this occurrence and what to do about it.
    pub detail: String,
    /// Extension members (`fragment`, `part`, `fault`, `field`, `limit`, ...).
    #[serde(flatten)]
    pub extensions: Map<String, Value>,
    /// Seconds a client should wait before retrying (sent as `Retry-After`).
    #[serde(skip)]
    pub retry_after: Option<u64>,
}

impl Problem {
    /// A problem of type `slug` with a status, a title and a detail.
    pub fn new(status: StatusCode, slug: &str, title: &str, detail: impl Into<String>) -> Self {
        Problem {
            type_uri: format!("urn:boneset:problem:{slug}"),
            title: title.to_string(),
            status: status.as_u16(),
            detail: detail.into(),
            extensions: Map::new(),
            retry_after: None,
        }
    }

    /// Add an extension member.
    pub fn with(mut self, key: &str, value: impl Into<Value>) -> Self {
        self.extensions.insert(key.to_string(), value.into());
        self
    }

    /// Ask the client to retry after `seconds`.
    pub fn retry_after(mut self, seconds: u64) -> Self {
        self.retry_after = Some(seconds);
        self
    }

    /// The slug of the type (`invalid-case` for `urn:boneset:problem:invalid-case`).
    pub fn slug(&self) -> &str {
        self.type_uri.rsplit(':').next().unwrap_or("")
    }

    /// `404`: nothing of that kind with that id is visible to the caller.
    pub fn not_found(what: &str, id: &str) -> Self {
        Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            "Not found",
            format!("no {what} with id `{id}`"),
        )
    }

    /// `400`: the request is malformed (syntax, headers, encoding).
    pub fn bad_request(detail: impl Into<String>) -> Self {
        Problem::new(
            StatusCode::BAD_REQUEST,
            "malformed-request",
            "Malformed request",
            detail,
        )
    }

    /// `422`: the request is well-formed but a value is not acceptable.
    pub fn invalid(field: &str, detail: impl Into<String>) -> Self {
        Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "validation-failed",
            "A value in the request is not acceptable",
            detail,
        )
        .with("field", field)
    }

    /// `413`: the body is larger than the configured limit.
    pub fn too_large(limit_bytes: usize) -> Self {
        Problem::new(
            StatusCode::PAYLOAD_TOO_LARGE,
            "payload-too-large",
            "Request body too large",
            format!("the request body exceeds the limit of {limit_bytes} bytes; reduce the meshes (decimate) or ask the operator to raise BONESET_MAX_BODY_BYTES"),
        )
        .with("limit", limit_bytes)
    }

    /// `500`: something failed on our side. The detail never carries internals; they are logged.
    pub fn internal() -> Self {
        Problem::new(
            StatusCode::INTERNAL_SERVER_ERROR,
            "internal",
            "Internal error",
            "the service failed to handle the request; it has been logged, try again later",
        )
    }

    /// `503` with `Retry-After`: the service cannot take the request now.
    pub fn unavailable(slug: &str, detail: impl Into<String>, retry_after: u64) -> Self {
        Problem::new(
            StatusCode::SERVICE_UNAVAILABLE,
            slug,
            "Service unavailable",
            detail,
        )
        .retry_after(retry_after)
    }
}

impl std::fmt::Display for Problem {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{} ({}): {}", self.title, self.status, self.detail)
    }
}

impl std::error::Error for Problem {}

impl From<GivenUp> for Problem {
    /// The error stored with a job the lifecycle gave up.
    fn from(g: GivenUp) -> Self {
        match g {
            GivenUp::WorkerLost { times } => Problem::new(
                StatusCode::INTERNAL_SERVER_ERROR,
                "worker-lost",
                "The job's worker stopped repeatedly",
                format!(
                    "the worker running this job stopped {times} times without finishing \
                     (crash or restart); the job was given up"
                ),
            ),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The stored error is a problem document with the four members of RFC 9457.
    #[test]
    fn worker_lost_is_a_problem_document() {
        let p = Problem::from(GivenUp::WorkerLost { times: 3 });
        assert_eq!((p.slug(), p.status), ("worker-lost", 500));
        let v = serde_json::to_value(p).unwrap();
        assert_eq!(v["type"], "urn:boneset:problem:worker-lost");
        assert_eq!(v["title"], "The job's worker stopped repeatedly");
        assert_eq!(v["status"], 500);
        assert_eq!(
            v["detail"],
            "the worker running this job stopped 3 times without finishing (crash or restart); \
             the job was given up"
        );
        assert_eq!(v.as_object().unwrap().len(), 4);
    }
}
