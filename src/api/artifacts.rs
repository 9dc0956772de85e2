//! Immutable artefacts of a succeeded job: the result document and, per ranked solution,
//! a binary glTF scene. Both carry strong ETags and answer `If-None-Match` with `304`.

use super::auth::Caller;
use super::extract::ApiPath;
use super::jobs::POLL_AFTER_S;
use super::AppState;
use crate::export::gltf::{scene_glb, SceneFragment};
use crate::problem::Problem;
use crate::store::{JobRecord, JobStatus};
use crate::util::sha256_hex;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use boneset_engine::Reconstruction;

fn etag_matches(headers: &HeaderMap, etag: &str) -> bool {
    headers
        .get(header::IF_NONE_MATCH)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| v.split(',').any(|t| t.trim() == etag || t.trim() == "*"))
}

fn immutable(
    headers: &HeaderMap,
    sha: &str,
    content_type: &'static str,
    body: Vec<u8>,
) -> Response {
    let etag = format!("\"{sha}\"");
    let status = if etag_matches(headers, &etag) {
        StatusCode::NOT_MODIFIED
    } else {
        StatusCode::OK
    };
    let mut res = if status == StatusCode::NOT_MODIFIED {
        status.into_response()
    } else {
        (status, body).into_response()
    };
    let h = res.headers_mut();
    h.insert(
        header::ETAG,
        HeaderValue::from_str(&etag).expect("hex is a valid header"),
    );
    h.insert(header::CONTENT_TYPE, HeaderValue::from_static(content_type));
    h.insert(
        header::CACHE_CONTROL,
        HeaderValue::from_static("private, max-age=31536000, immutable"),
    );
    res
}

/// The job must exist for the tenant and have succeeded.
async fn finished_job(st: &AppState, tenant: &str, id: &str) -> Result<JobRecord, Problem> {
    let job = st
        .rt
        .store
        .get_job(tenant, id)
        .await?
        .ok_or_else(|| Problem::not_found("job", id))?;
    match job.status {
        JobStatus::Succeeded => Ok(job),
        JobStatus::Queued | JobStatus::Running => Err(Problem::new(
            StatusCode::CONFLICT,
            "job-not-finished",
            "The job has not finished",
            format!(
                "job `{id}` is {}; wait for it (GET /v1/jobs/{id} or its events)",
                job.status.as_str()
            ),
        )
        .retry_after(POLL_AFTER_S)),
        s => Err(Problem::new(
            StatusCode::CONFLICT,
            "job-has-no-result",
            "The job has no result",
            format!("job `{id}` is {}; see its `error`", s.as_str()),
        )),
    }
}

/// `GET /v1/jobs/{id}/result`: the result document (`409` while not finished).
pub async fn result(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    finished_job(&st, &caller.tenant, &id).await?;
    let r = st
        .rt
        .store
        .get_result(&caller.tenant, &id)
        .await?
        .ok_or_else(|| {
            tracing::error!(job_id = %id, "succeeded job without a result");
            Problem::internal()
        })?;
    tracing::info!(target: "audit", action = "result.read", job_id = %id, tenant = %caller.tenant, "result read");
    Ok(immutable(
        &headers,
        &r.sha256,
        "application/json",
        r.body.into_bytes(),
    ))
}

/// `GET /v1/jobs/{id}/solutions/{rank}/scene.glb`.
pub async fn scene(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let job = finished_job(&st, &caller.tenant, &id).await?;
    let r = st
        .rt
        .store
        .get_result(&caller.tenant, &id)
        .await?
        .ok_or_else(Problem::internal)?;
    let result: Reconstruction = serde_json::from_str(&r.body).map_err(|e| {
        tracing::error!(error = %e, "stored result does not parse");
        Problem::internal()
    })?;
    let solution = rank
        .parse::<usize>()
        .ok()
        .and_then(|rank| result.solutions.iter().find(|s| s.rank == rank).cloned())
        .ok_or_else(|| {
            Problem::new(
                StatusCode::NOT_FOUND,
                "not-found",
                "Not found",
                format!(
                    "job `{id}` has no solution of rank `{rank}`; ranks are 1..={}",
                    result.solutions.len()
                ),
            )
        })?;
    let case = st
        .rt
        .store
        .get_case(&caller.tenant, &job.case_id)
        .await?
        .ok_or_else(|| Problem::not_found("case", &job.case_id))?;
    let bytes = st.rt.store.read_case(&case).await?;
    let limits = st.cfg.limits;
    let glb = tokio::task::spawn_blocking(move || -> Result<Vec<u8>, Problem> {
        let case = super::cases::build(&bytes, &limits)?;
        let frags: Vec<SceneFragment> = case
            .fragments
            .iter()
            .filter_map(|f| {
                solution.transforms.get(&f.id).map(|t| SceneFragment {
                    id: &f.id,
                    mesh: &f.mesh,
                    lines: &f.fracture_lines,
                    transform: *t,
                })
            })
            .collect();
        Ok(scene_glb(
            &frags,
            &result.case_id,
            solution.rank,
            solution.frem,
        ))
    })
    .await
    .map_err(|_| Problem::internal())??;
    tracing::info!(target: "audit", action = "scene.read", job_id = %id, tenant = %caller.tenant, rank = solution.rank, "scene read");
    let sha = sha256_hex(&glb);
    Ok(immutable(&headers, &sha, "model/gltf-binary", glb))
}
