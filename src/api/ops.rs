//! Probes, metrics, the OpenAPI document, and the problem answers for unknown routes.

use super::AppState;
use crate::problem::Problem;
use axum::extract::State;
use axum::http::{header, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::json;

/// The OpenAPI 3.1 contract, as served at `/openapi.yaml`.
pub const OPENAPI_YAML: &str = include_str!("../../openapi.yaml");

/// `GET /healthz`: the process is alive.
pub async fn healthz() -> Json<serde_json::Value> {
    Json(json!({"status": "ok"}))
}

/// `GET /readyz`: the store answers and the process is not shutting down.
pub async fn readyz(State(st): State<AppState>) -> Response {
    if st.rt.is_draining() {
        return Problem::unavailable("not-ready", "the service is shutting down", 5)
            .into_response();
    }
    match st.rt.store.ping().await {
        Ok(()) => Json(json!({"status": "ready"})).into_response(),
        Err(e) => {
            tracing::warn!(error = %e, "readiness: store unavailable");
            Problem::unavailable("not-ready", "the store is not available", 5).into_response()
        }
    }
}

/// `GET /metrics`: Prometheus text format.
pub async fn metrics(State(st): State<AppState>) -> Result<Response, Problem> {
    let stats = st.rt.store.stats().await?;
    let body = st.rt.metrics.render(&stats, st.rt.hub.running().len());
    Ok((
        [(
            header::CONTENT_TYPE,
            "text/plain; version=0.0.4; charset=utf-8",
        )],
        body,
    )
        .into_response())
}

/// `GET /openapi.yaml`.
pub async fn openapi() -> Response {
    ([(header::CONTENT_TYPE, "application/yaml")], OPENAPI_YAML).into_response()
}

/// Unmatched routes.
pub async fn not_found(uri: Uri) -> Problem {
    Problem::new(
        StatusCode::NOT_FOUND,
        "not-found",
        "Not found",
        format!("no resource at `{}`", uri.path()),
    )
}

/// A known route with another method.
pub async fn method_not_allowed() -> Problem {
    Problem::new(
        StatusCode::METHOD_NOT_ALLOWED,
        "method-not-allowed",
        "Method not allowed",
        "this resource does not support that method; see /openapi.yaml",
    )
}

#[cfg(test)]
mod tests {
    use super::OPENAPI_YAML;

    /// The keys of a component schema's `properties`, one per line at eight spaces.
    fn schema_properties(schema: &str) -> Vec<String> {
        let start = OPENAPI_YAML
            .find(&format!("\n    {schema}:\n"))
            .unwrap_or_else(|| panic!("openapi.yaml has no schema {schema}"));
        let block = &OPENAPI_YAML[start + 1..];
        let props = block
            .find("      properties:\n")
            .expect("a properties block")
            + 1;
        block[props..]
            .lines()
            .skip(1)
            .take_while(|l| l.starts_with("        "))
            .filter(|l| !l.starts_with("         "))
            .filter_map(|l| l.trim().split_once(':').map(|(k, _)| k.to_string()))
            .collect()
    }

    #[test]
    fn the_parameters_schema_names_every_engine_parameter_and_no_other() {
        let engine = serde_json::to_value(boneset_engine::Params::default()).unwrap();
        let mut want: Vec<String> = engine.as_object().unwrap().keys().cloned().collect();
        let mut have = schema_properties("EngineParameters");
        want.sort();
        have.sort();
        assert_eq!(
            have, want,
            "openapi.yaml EngineParameters vs Params::default()"
        );
    }
}
