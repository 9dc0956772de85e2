//! How the service's errors become HTTP answers, the one place that maps them: a
//! [`Problem`] is sent as `application/problem+json` with its status (and `Retry-After`),
//! and a store failure becomes the problem a client may see (`503` busy, `507` full, else a
//! generic `500`; the cause is logged here, never sent).
//!
//! The job runner stores the same problem as the error of a job whose case could not be
//! read (`?` on a [`StoreError`] in `jobs`), so a job and a request fail alike.

use crate::problem::{Problem, PROBLEM_JSON};
use crate::store::StoreError;
use axum::http::{header, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};

impl IntoResponse for Problem {
    fn into_response(self) -> Response {
        let status = StatusCode::from_u16(self.status).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = serde_json::to_vec(&self).unwrap_or_default();
        let mut res = (status, body).into_response();
        let h = res.headers_mut();
        h.insert(header::CONTENT_TYPE, HeaderValue::from_static(PROBLEM_JSON));
        if let Some(s) = self.retry_after {
            h.insert(header::RETRY_AFTER, HeaderValue::from(s));
        }
        res
    }
}

impl From<StoreError> for Problem {
    fn from(e: StoreError) -> Self {
        // Logged here, once, with the cause; the client sees a generic 500 or 503.
        match e {
            StoreError::Busy => {
                tracing::warn!(error = %e, "store busy");
                Problem::unavailable("store-busy", "the store is busy; retry shortly", 1)
            }
            StoreError::Full(_) => {
                tracing::error!(error = %e, "storage full");
                Problem::new(
                    StatusCode::INSUFFICIENT_STORAGE,
                    "insufficient-storage",
                    "Insufficient storage",
                    "the service has run out of storage space; nothing was stored. Retry later; the operator has been alerted",
                )
                .retry_after(60)
            }
            other => {
                tracing::error!(error = %other, "store failure");
                Problem::internal()
            }
        }
    }
}
