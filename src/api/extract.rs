//! axum's extractors wrapped so that their rejections are problem documents.

use crate::problem::Problem;
use axum::extract::rejection::{JsonRejection, PathRejection};
use axum::extract::{FromRequest, FromRequestParts, Request};
use axum::http::request::Parts;
use axum::http::StatusCode;
use serde::de::DeserializeOwned;

/// `axum::Json` with problem-document rejections.
pub struct ApiJson<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned> FromRequest<S> for ApiJson<T> {
    type Rejection = Problem;

    async fn from_request(req: Request, state: &S) -> Result<Self, Problem> {
        // Every request body of the API is a JSON object; serde's derived structs would also
        // take an array of their fields in order (`[]` made an adjustment with no changes).
        let value = match axum::Json::<serde_json::Value>::from_request(req, state).await {
            Ok(axum::Json(v)) => v,
            Err(rej) => return Err(json_problem(rej)),
        };
        if !value.is_object() {
            return Err(not_acceptable(
                "the request body must be a JSON object".into(),
            ));
        }
        serde_json::from_value(value)
            .map(ApiJson)
            .map_err(|e| not_acceptable(e.to_string()))
    }
}

/// `422`: the body is JSON but not what the operation takes.
fn not_acceptable(detail: String) -> Problem {
    Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "validation-failed",
        "A value in the request is not acceptable",
        detail,
    )
}

/// The body is read as a `serde_json::Value` first, so only its media type, its size and its
/// syntax can fail here; what does not fit the operation is [`not_acceptable`].
fn json_problem(rej: JsonRejection) -> Problem {
    let status = rej.status();
    let text = rej.body_text();
    match status {
        StatusCode::UNSUPPORTED_MEDIA_TYPE => Problem::new(
            status,
            "unsupported-media-type",
            "Unsupported media type",
            "send the body as JSON with `Content-Type: application/json`",
        ),
        StatusCode::PAYLOAD_TOO_LARGE => {
            Problem::new(status, "payload-too-large", "Request body too large", text)
        }
        _ => Problem::bad_request(text),
    }
}

/// `axum::extract::Path` with problem-document rejections.
pub struct ApiPath<T>(pub T);

impl<S: Send + Sync, T: DeserializeOwned + Send> FromRequestParts<S> for ApiPath<T> {
    type Rejection = Problem;

    async fn from_request_parts(parts: &mut Parts, state: &S) -> Result<Self, Problem> {
        match axum::extract::Path::<T>::from_request_parts(parts, state).await {
            Ok(axum::extract::Path(v)) => Ok(ApiPath(v)),
            Err(rej) => Err(path_problem(rej)),
        }
    }
}

fn path_problem(rej: PathRejection) -> Problem {
    if rej.status().is_server_error() {
        tracing::error!(error = %rej.body_text(), "path extraction failed");
        return Problem::internal();
    }
    Problem::bad_request(format!("invalid path: {}", rej.body_text()))
}
