//! Authentication: `Authorization: Bearer <key>`, looked up by the key's SHA-256 (keys are
//! configured and kept hashed). The key's tenant filters every lookup of the request.

use super::AppState;
use crate::config::DEV_TENANT;
use crate::problem::Problem;
use crate::util::sha256_hex;
use axum::extract::FromRequestParts;
use axum::http::request::Parts;
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};

/// The authenticated caller.
#[derive(Debug, Clone)]
pub struct Caller {
    /// The tenant bound to the caller's key.
    pub tenant: String,
}

/// A `401` problem with the `WWW-Authenticate` challenge.
pub struct Unauthorized(Problem);

impl IntoResponse for Unauthorized {
    fn into_response(self) -> Response {
        let mut res = self.0.into_response();
        res.headers_mut().insert(
            header::WWW_AUTHENTICATE,
            header::HeaderValue::from_static("Bearer"),
        );
        res
    }
}

impl FromRequestParts<AppState> for Caller {
    type Rejection = Unauthorized;

    async fn from_request_parts(parts: &mut Parts, st: &AppState) -> Result<Self, Unauthorized> {
        let keys = &st.cfg.keys;
        let tenant = if keys.is_empty() {
            DEV_TENANT.to_string()
        } else {
            let key = parts
                .headers
                .get(header::AUTHORIZATION)
                .and_then(|v| v.to_str().ok())
                .and_then(|v| {
                    v.strip_prefix("Bearer ")
                        .or_else(|| v.strip_prefix("bearer "))
                })
                .map(str::trim)
                .filter(|k| !k.is_empty());
            let Some(key) = key else {
                return Err(Unauthorized(Problem::new(
                    StatusCode::UNAUTHORIZED,
                    "unauthorized",
                    "Authentication required",
                    "send `Authorization: Bearer <API key>`",
                )));
            };
            // Hash lookups do not leak the key through timing: only its SHA-256 is compared.
            match keys.get(&sha256_hex(key.as_bytes())) {
                Some(t) => t.clone(),
                None => {
                    tracing::warn!("request with an unknown API key");
                    return Err(Unauthorized(Problem::new(
                        StatusCode::UNAUTHORIZED,
                        "unauthorized",
                        "Authentication required",
                        "the API key is not valid",
                    )));
                }
            }
        };
        tracing::Span::current().record("tenant", tenant.as_str());
        Ok(Caller { tenant })
    }
}
