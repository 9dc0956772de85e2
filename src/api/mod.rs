//! The HTTP API: thin handlers over the store and the job runtime. Every error, including
//! axum's extractor rejections, unmatched routes and middleware refusals, is an
//! `application/problem+json` document.

pub mod adjust;
pub mod artifacts;
pub mod auth;
pub mod cases;
pub mod errors;
pub mod events;
pub mod extract;
pub mod jobs;
pub mod labels;
pub mod listing;
pub mod ops;

use crate::config::{Config, Mode};
use crate::jobs::Runtime;
use crate::problem::{Problem, PROBLEM_JSON};
use axum::extract::{DefaultBodyLimit, MatchedPath, Request, State};
use axum::http::{header, HeaderName, HeaderValue, Method, StatusCode};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::Router;
use std::sync::Arc;
use std::time::{Duration, Instant};
use tower_http::cors::{AllowOrigin, CorsLayer};
use tower_http::request_id::{MakeRequestUuid, PropagateRequestIdLayer, SetRequestIdLayer};
use tower_http::timeout::TimeoutLayer;
use tower_http::trace::TraceLayer;

/// The state every handler gets.
#[derive(Clone)]
pub struct AppState {
    /// The job runtime (store, hub, metrics).
    pub rt: Arc<Runtime>,
    /// The configuration.
    pub cfg: Arc<Config>,
    /// Uploads being received: each may hold up to the body limit in memory.
    pub uploads: Arc<tokio::sync::Semaphore>,
    /// Cases prepared for interactive adjustment, kept between a surgeon's nudges.
    pub adjust_sessions: Arc<adjust::Sessions>,
}

impl AppState {
    /// The state of a server with this runtime and configuration.
    pub fn new(rt: Arc<Runtime>, cfg: Arc<Config>) -> Self {
        let uploads = Arc::new(tokio::sync::Semaphore::new(cfg.args.max_concurrent_uploads));
        AppState {
            rt,
            cfg,
            uploads,
            adjust_sessions: Default::default(),
        }
    }
}

const REQUEST_ID: HeaderName = HeaderName::from_static("x-request-id");

/// The application's router with all its layers.
pub fn router(state: AppState) -> Router {
    let cfg = state.cfg.clone();
    let cors = match cfg.args.mode {
        Mode::Development => CorsLayer::permissive(),
        Mode::Production => CorsLayer::new()
            .allow_origin(AllowOrigin::list(
                cfg.args
                    .cors_origins
                    .iter()
                    .filter_map(|o| HeaderValue::from_str(o.trim()).ok()),
            ))
            .allow_methods([Method::GET, Method::POST, Method::DELETE])
            .allow_headers([
                header::AUTHORIZATION,
                header::CONTENT_TYPE,
                HeaderName::from_static("idempotency-key"),
                HeaderName::from_static("last-event-id"),
            ])
            .expose_headers([
                header::LOCATION,
                header::ETAG,
                header::RETRY_AFTER,
                header::CONTENT_DISPOSITION,
                REQUEST_ID,
            ]),
    };
    Router::new()
        .route("/v1/cases", post(cases::upload).get(listing::cases))
        .route("/v1/cases/{id}", get(cases::get).delete(cases::delete))
        .route("/v1/cases/{id}/fracture-lines", get(artifacts::case_fracture_lines))
        .route("/v1/cases/{id}/fragments/{fragment}/mesh.stl", get(artifacts::case_fragment_stl))
        .route("/v1/jobs", post(jobs::create).get(listing::jobs))
        .route("/v1/jobs/{id}", get(jobs::get).delete(jobs::delete))
        .route("/v1/jobs/{id}/cancel", post(jobs::cancel))
        .route("/v1/jobs/{id}/dicom-push", post(jobs::dicom_push))
        .route("/v1/jobs/{id}/events", get(events::stream))
        .route("/v1/jobs/{id}/result", get(artifacts::result))
        .route("/v1/jobs/{id}/solutions/{rank}/scene.glb", get(artifacts::scene))
        .route("/v1/jobs/{id}/solutions/{rank}/model.stl", get(artifacts::model_stl))
        .route("/v1/jobs/{id}/solutions/{rank}/model.ply", get(artifacts::model_ply))
        .route("/v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.stl", get(artifacts::fragment_stl))
        .route("/v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.ply", get(artifacts::fragment_ply))
        .route("/v1/jobs/{id}/solutions/{rank}/measures", get(artifacts::measures))
        .route("/v1/jobs/{id}/solutions/{rank}/adjust", post(adjust::adjust_solution))
        .route("/v1/jobs/{id}/solutions/{rank}/dicom", get(artifacts::dicom))
        .route("/healthz", get(ops::healthz))
        .route("/readyz", get(ops::readyz))
        .route("/metrics", get(ops::metrics))
        .route("/openapi.yaml", get(ops::openapi))
        .fallback(ops::not_found)
        .method_not_allowed_fallback(ops::method_not_allowed)
        .layer(DefaultBodyLimit::max(cfg.args.max_body_bytes))
        .layer(TimeoutLayer::with_status_code(StatusCode::REQUEST_TIMEOUT, Duration::from_secs(cfg.args.request_timeout_seconds)))
        .layer(middleware::from_fn(problem_bodies))
        .layer(middleware::from_fn_with_state(state.clone(), observe))
        .layer(cors)
        .layer(TraceLayer::new_for_http().make_span_with(|req: &Request| {
            let rid = req.headers().get(REQUEST_ID).and_then(|v| v.to_str().ok()).unwrap_or("");
            // The path is not logged: ids are fine, but keep the route template only.
            let route = req.extensions().get::<MatchedPath>().map(|m| m.as_str().to_string()).unwrap_or_default();
            tracing::info_span!("request", request_id = %rid, method = %req.method(), route = %route, tenant = tracing::field::Empty)
        }))
        .layer(PropagateRequestIdLayer::new(REQUEST_ID))
        .layer(SetRequestIdLayer::new(REQUEST_ID, MakeRequestUuid))
        .with_state(state)
}

/// Request metrics by route template, and an access log line.
async fn observe(State(st): State<AppState>, req: Request, next: Next) -> Response {
    let started = Instant::now();
    let method = req.method().to_string();
    let route = req
        .extensions()
        .get::<MatchedPath>()
        .map(|m| m.as_str().to_string())
        .unwrap_or_else(|| "unmatched".into());
    let res = next.run(req).await;
    let secs = started.elapsed().as_secs_f64();
    st.rt
        .metrics
        .observe_request(&method, &route, res.status().as_u16(), secs);
    tracing::info!(status = res.status().as_u16(), route = %route, latency_ms = (secs * 1000.0) as u64, "request done");
    res
}

/// Turn the bare error responses of middleware (timeouts, body limits) into problem documents.
async fn problem_bodies(req: Request, next: Next) -> Response {
    let res = next.run(req).await;
    let status = res.status();
    let is_problem = res
        .headers()
        .get(header::CONTENT_TYPE)
        .is_some_and(|v| v.as_bytes().starts_with(PROBLEM_JSON.as_bytes()));
    if !(status.is_client_error() || status.is_server_error()) || is_problem {
        return res;
    }
    let p = match status {
        StatusCode::PAYLOAD_TOO_LARGE => Problem::new(
            status,
            "payload-too-large",
            "Request body too large",
            "the request body exceeds the configured limit",
        ),
        StatusCode::REQUEST_TIMEOUT => Problem::new(
            status,
            "timeout",
            "Request timed out",
            "the request took longer than the configured limit; retry, or upload smaller meshes",
        ),
        s if s.is_server_error() => Problem::internal(),
        s => Problem::new(
            s,
            "http-error",
            s.canonical_reason().unwrap_or("Error"),
            s.canonical_reason()
                .unwrap_or("the request was refused")
                .to_string(),
        ),
    };
    let mut out = p.into_response();
    for (k, v) in res.headers() {
        if k != header::CONTENT_TYPE && k != header::CONTENT_LENGTH {
            out.headers_mut().insert(k.clone(), v.clone());
        }
    }
    out
}
