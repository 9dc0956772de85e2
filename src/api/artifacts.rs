//! Artefacts of a succeeded job: the result document and, per ranked solution, a binary glTF
//! scene, the reduced model (per fragment and whole, STL and PLY, streamed) and the clinical
//! measures. All carry strong ETags and answer `If-None-Match` with `304`; everything but the
//! result is immutable (the result grows when an adjustment is saved as a new solution).

use super::auth::Caller;
use super::extract::ApiPath;
use super::jobs::POLL_AFTER_S;
use super::AppState;
use crate::export::gltf::{scene_glb, SceneFragment};
use crate::export::mesh::{merged, posed, stream, ModelFormat};
use crate::problem::Problem;
use crate::store::{CaseRecord, JobRecord, JobStatus};
use crate::util::sha256_hex;
use axum::body::Body;
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use boneset_engine::clinical::{measure, ClinicalMeasures};
use boneset_engine::{Case, Mesh, Params, Reconstruction, Solution};
use serde::Serialize;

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
    cached(headers, sha, content_type, body, IMMUTABLE)
}

const IMMUTABLE: &str = "private, max-age=31536000, immutable";
/// The result document changes when an adjustment is saved: revalidate (cheap with the ETag).
const REVALIDATE: &str = "private, no-cache";

fn cached(
    headers: &HeaderMap,
    sha: &str,
    content_type: &'static str,
    body: Vec<u8>,
    cache: &'static str,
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
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(cache));
    res
}

/// The job must exist for the tenant (`404`) and have succeeded (`409`).
pub(super) async fn finished_job(
    st: &AppState,
    tenant: &str,
    id: &str,
) -> Result<JobRecord, Problem> {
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
    Ok(cached(
        &headers,
        &r.sha256,
        "application/json",
        r.body.into_bytes(),
        REVALIDATE,
    ))
}

/// A succeeded job's solution with everything needed to work on it.
pub(crate) struct Loaded {
    /// The job.
    pub job: JobRecord,
    /// The stored result (its hash is the expected one when saving an adjustment).
    pub stored: crate::store::ResultRecord,
    /// The parsed result document.
    pub result: Reconstruction,
    /// The solution asked for.
    pub solution: Solution,
    /// The job's case.
    pub case: CaseRecord,
}

/// Load solution `rank` of a tenant's succeeded job (`404` for an unknown rank).
pub(crate) async fn load_solution(
    st: &AppState,
    tenant: &str,
    id: &str,
    rank: &str,
) -> Result<Loaded, Problem> {
    let job = finished_job(st, tenant, id).await?;
    let stored = st
        .rt
        .store
        .get_result(tenant, id)
        .await?
        .ok_or_else(Problem::internal)?;
    let result: Reconstruction = serde_json::from_str(&stored.body).map_err(|e| {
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
        .get_case(tenant, &job.case_id)
        .await?
        .ok_or_else(|| Problem::not_found("case", &job.case_id))?;
    Ok(Loaded {
        job,
        stored,
        result,
        solution,
        case,
    })
}

/// The engine parameters the job ran with: the manifest's, then the job's overrides.
pub(crate) fn job_params(l: &Loaded) -> Result<Params, Problem> {
    Params::default()
        .with_overrides(&l.case.parameters)
        .and_then(|p| p.with_overrides(&l.job.parameters))
        .map_err(|e| {
            tracing::error!(error = %e, "stored parameters no longer valid");
            Problem::internal()
        })
}

/// The case's bytes, parsed and validated on a blocking thread, then `work` on it there.
pub(crate) async fn with_case<T: Send + 'static>(
    st: &AppState,
    case: &CaseRecord,
    work: impl FnOnce(Case) -> Result<T, Problem> + Send + 'static,
) -> Result<T, Problem> {
    let bytes = st.rt.store.read_case(case).await?;
    let limits = st.cfg.limits;
    let id = case.id.clone();
    tokio::task::spawn_blocking(move || {
        let mut case = crate::cases::build(&bytes, &limits)?.case;
        case.id = id;
        work(case)
    })
    .await
    .map_err(|_| Problem::internal())?
}

/// `GET /v1/jobs/{id}/solutions/{rank}/scene.glb`.
pub async fn scene(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let l = load_solution(&st, &caller.tenant, &id, &rank).await?;
    let solution = l.solution.clone();
    let case_id = l.result.case_id.clone();
    let glb = with_case(&st, &l.case, move |case| {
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
        Ok(scene_glb(&frags, &case_id, solution.rank, solution.frem))
    })
    .await?;
    tracing::info!(target: "audit", action = "scene.read", job_id = %id, tenant = %caller.tenant, rank = l.solution.rank, "scene read");
    let sha = sha256_hex(&glb);
    Ok(immutable(&headers, &sha, "model/gltf-binary", glb))
}

/// `GET /v1/jobs/{id}/solutions/{rank}/model.stl`: the whole reduced model.
pub async fn model_stl(
    st: State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    download(st, caller, id, rank, None, ModelFormat::Stl, headers).await
}

/// `GET /v1/jobs/{id}/solutions/{rank}/model.ply`.
pub async fn model_ply(
    st: State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    download(st, caller, id, rank, None, ModelFormat::Ply, headers).await
}

/// `GET /v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.stl`: one fragment, posed.
pub async fn fragment_stl(
    st: State<AppState>,
    caller: Caller,
    ApiPath((id, rank, fragment)): ApiPath<(String, String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    download(
        st,
        caller,
        id,
        rank,
        Some(fragment),
        ModelFormat::Stl,
        headers,
    )
    .await
}

/// `GET /v1/jobs/{id}/solutions/{rank}/fragments/{fragment}/mesh.ply`.
pub async fn fragment_ply(
    st: State<AppState>,
    caller: Caller,
    ApiPath((id, rank, fragment)): ApiPath<(String, String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    download(
        st,
        caller,
        id,
        rank,
        Some(fragment),
        ModelFormat::Ply,
        headers,
    )
    .await
}

async fn download(
    State(st): State<AppState>,
    caller: Caller,
    id: String,
    rank: String,
    fragment: Option<String>,
    format: ModelFormat,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let l = load_solution(&st, &caller.tenant, &id, &rank).await?;
    if let Some(f) = &fragment {
        if !l.solution.transforms.contains_key(f) {
            return Err(Problem::new(
                StatusCode::NOT_FOUND,
                "not-found",
                "Not found",
                format!(
                    "solution {} of job `{id}` has no fragment `{f}`; its fragments are {}",
                    l.solution.rank,
                    l.solution
                        .transforms
                        .keys()
                        .map(|k| format!("`{k}`"))
                        .collect::<Vec<_>>()
                        .join(", ")
                ),
            ));
        }
    }
    // The bytes depend only on the (immutable) case and the solution's transforms: the ETag
    // is known before any mesh is read, so a revalidation costs no encoding.
    let key = format!(
        "model/1 {} {} {} {}",
        l.case.manifest.sha256,
        serde_json::to_string(&l.solution.transforms).map_err(|_| Problem::internal())?,
        fragment.as_deref().unwrap_or("*"),
        format.extension()
    );
    let etag = format!("\"{}\"", sha256_hex(key.as_bytes()));
    let name = format!(
        "{id}-solution-{}-{}.{}",
        l.solution.rank,
        fragment.as_deref().unwrap_or("model"),
        format.extension()
    );
    let mut res = if etag_matches(&headers, &etag) {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        let transforms = l.solution.transforms.clone();
        let only = fragment.clone();
        let mesh = with_case(&st, &l.case, move |case| {
            Ok(merged(case.fragments.iter().filter_map(|f| {
                let t = transforms.get(&f.id)?;
                (only.is_none() || only.as_deref() == Some(f.id.as_str()))
                    .then(|| posed(&f.mesh, t))
            })))
        })
        .await?;
        let res = streamed(mesh, format);
        tracing::info!(target: "audit", action = "model.read", job_id = %id, tenant = %caller.tenant, rank = l.solution.rank, format = format.extension(), "model read");
        res
    };
    let h = res.headers_mut();
    h.insert(
        header::ETAG,
        HeaderValue::from_str(&etag).expect("hex is a valid header"),
    );
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(format.content_type()),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(IMMUTABLE));
    // Fragment ids are [A-Za-z0-9_.-] and job ids alike: nothing to escape in the quotes.
    h.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!("attachment; filename=\"{name}\""))
            .map_err(|_| Problem::internal())?,
    );
    Ok(res)
}

/// `GET /v1/cases/{id}/fragments/{fragment}/mesh.stl`: one fragment's surface exactly as the
/// engine gets it (the uploaded mesh, or the surface extracted from the case's labelled
/// volume), in the case's own coordinates (a volume's world frame), binary STL.
pub async fn case_fragment_stl(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, fragment)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let case = st
        .rt
        .store
        .get_case(&caller.tenant, &id)
        .await?
        .ok_or_else(|| Problem::not_found("case", &id))?;
    if !case.fragments.contains(&fragment) {
        return Err(Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            "Not found",
            format!(
                "case `{id}` has no fragment `{fragment}`; its fragments are {}",
                case.fragments
                    .iter()
                    .map(|k| format!("`{k}`"))
                    .collect::<Vec<_>>()
                    .join(", ")
            ),
        ));
    }
    // The surface depends only on the stored (immutable) bytes.
    let mut key = format!("case-mesh/1 {} {fragment}", case.manifest.sha256);
    for f in &case.files {
        key.push(' ');
        key.push_str(&f.sha256);
    }
    let etag = format!("\"{}\"", sha256_hex(key.as_bytes()));
    let mut res = if etag_matches(&headers, &etag) {
        StatusCode::NOT_MODIFIED.into_response()
    } else {
        let only = fragment.clone();
        let mesh = with_case(&st, &case, move |case| {
            case.fragments
                .into_iter()
                .find(|f| f.id == only)
                .map(|f| f.mesh)
                .ok_or_else(Problem::internal)
        })
        .await?;
        let res = streamed(mesh, ModelFormat::Stl);
        tracing::info!(target: "audit", action = "case_mesh.read", case_id = %id, tenant = %caller.tenant, "case fragment mesh read");
        res
    };
    let h = res.headers_mut();
    h.insert(
        header::ETAG,
        HeaderValue::from_str(&etag).expect("hex is a valid header"),
    );
    h.insert(
        header::CONTENT_TYPE,
        HeaderValue::from_static(ModelFormat::Stl.content_type()),
    );
    h.insert(header::CACHE_CONTROL, HeaderValue::from_static(IMMUTABLE));
    h.insert(
        header::CONTENT_DISPOSITION,
        HeaderValue::from_str(&format!("attachment; filename=\"{id}-{fragment}.stl\""))
            .map_err(|_| Problem::internal())?,
    );
    Ok(res)
}

/// The document of `GET /v1/jobs/{id}/solutions/{rank}/measures`.
#[derive(Debug, Serialize)]
pub struct MeasuresDocument {
    /// The job.
    pub job_id: String,
    /// The solution's rank.
    pub rank: usize,
    /// The measures.
    #[serde(flatten)]
    pub measures: ClinicalMeasures,
}

/// `GET /v1/jobs/{id}/solutions/{rank}/measures`: the clinical measures of a solution.
pub async fn measures(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let l = load_solution(&st, &caller.tenant, &id, &rank).await?;
    let params = job_params(&l)?;
    let transforms = l.solution.transforms.clone();
    // Sequential and light (a few fits over the meshes): on the blocking thread itself.
    let measures = with_case(&st, &l.case, move |case| {
        measure(&case, &params, &transforms).map_err(|e| crate::jobs::engine_problem(&e))
    })
    .await?;
    let doc = MeasuresDocument {
        job_id: id,
        rank: l.solution.rank,
        measures,
    };
    let body = serde_json::to_vec(&doc).map_err(|_| Problem::internal())?;
    let sha = sha256_hex(&body);
    // Revalidated, not immutable: another engine version may find other lines.
    Ok(cached(&headers, &sha, "application/json", body, REVALIDATE))
}

/// Which body `GET .../dicom` answers with, from `Accept` (PS3.18's convention first).
fn dicom_flavour(headers: &HeaderMap) -> Result<bool, Problem> {
    let Some(accept) = headers.get(header::ACCEPT).and_then(|v| v.to_str().ok()) else {
        return Ok(false);
    };
    for range in accept.split(',') {
        let mut params = range.split(';');
        let media = params.next().unwrap_or("").trim().to_ascii_lowercase();
        let refused = params.any(|p| {
            let p = p.trim().replace(' ', "");
            p == "q=0" || p == "q=0.0" || p == "q=0.00" || p == "q=0.000"
        });
        if refused {
            continue;
        }
        match media.as_str() {
            "multipart/related" | "multipart/*" | "*/*" => return Ok(false),
            "application/zip" | "application/*" => return Ok(true),
            _ => {}
        }
    }
    Err(Problem::new(
        StatusCode::NOT_ACCEPTABLE,
        "not-acceptable",
        "Not acceptable",
        "the DICOM export is served as `multipart/related; type=\"application/dicom\"` or `application/zip`; ask for one of them in `Accept`",
    ))
}

/// `GET /v1/jobs/{id}/solutions/{rank}/dicom`: the solution as DICOM Encapsulated STL
/// instances, one per fragment in its reduced pose, in a new series of the case's study.
pub async fn dicom(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let zip = dicom_flavour(&headers)?;
    let job = finished_job(&st, &caller.tenant, &id).await?;
    let series = dicom_series(&st, &job, &rank).await?;
    let (content_type, body) = if zip {
        let body = crate::export::dicom::zip(&series).map_err(|e| {
            tracing::error!(error = %e, "writing the DICOM zip failed");
            Problem::internal()
        })?;
        ("application/zip".to_string(), body)
    } else {
        crate::export::dicom::multipart_related(&series)
    };
    tracing::info!(target: "audit", action = "dicom.read", job_id = %id, tenant = %caller.tenant, rank = %rank, instances = series.instances.len(), "DICOM export read");
    let sha = sha256_hex(&body);
    let mut res = immutable(&headers, &sha, "application/octet-stream", body);
    res.headers_mut().insert(
        header::CONTENT_TYPE,
        HeaderValue::from_str(&content_type).map_err(|_| Problem::internal())?,
    );
    res.headers_mut()
        .insert(header::VARY, HeaderValue::from_static("accept"));
    Ok(res)
}

/// The series of a succeeded job's solution, with the API's problems.
pub async fn dicom_series(
    st: &AppState,
    job: &JobRecord,
    rank: &str,
) -> Result<crate::export::dicom::DicomSeries, Problem> {
    use crate::export::dicom::{load_series, LoadError};
    match load_series(st.rt.store.as_ref(), &st.cfg.limits, job, rank).await {
        Ok(s) => Ok(s),
        Err(LoadError::NoSuchRank(rank, n)) => Err(Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            "Not found",
            format!(
                "job `{}` has no solution of rank `{rank}`; ranks are 1..={n}",
                job.id
            ),
        )),
        Err(LoadError::CaseGone) => Err(Problem::not_found("case", &job.case_id)),
        Err(LoadError::Store(e)) => Err(e.into()),
        Err(LoadError::Internal(e)) => {
            tracing::error!(error = %e, job_id = %job.id, "DICOM export failed");
            Err(Problem::internal())
        }
    }
}

/// A mesh as a streamed body in `format`, with its exact `Content-Length`.
fn streamed(mesh: Mesh, format: ModelFormat) -> Response {
    let length = format.content_length(&mesh);
    let mut res = Response::new(Body::from_stream(stream(mesh, format)));
    if let Some(n) = length {
        res.headers_mut()
            .insert(header::CONTENT_LENGTH, HeaderValue::from(n));
    }
    res
}

/// `GET /v1/cases/{id}/fracture-lines`: every fragment's lines, given or found on its mesh
/// (marked `source`, found ones with a confidence), in the uploaded coordinates, for a viewer
/// to draw and a client to correct. Found again on each request (deterministic, a fraction of
/// a reconstruction's time), so it always shows what a job of this case would use.
pub async fn case_fracture_lines(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Response, Problem> {
    let case = st
        .rt
        .store
        .get_case(&caller.tenant, &id)
        .await?
        .ok_or_else(|| Problem::not_found("case", &id))?;
    let body = with_case(&st, &case, |case| {
        let doc = boneset_engine::fracture_surface::lines_document(&case);
        serde_json::to_vec(&doc).map_err(|_| Problem::internal())
    })
    .await?;
    let sha = sha256_hex(&body);
    // Revalidated, not immutable: another engine version may find other lines.
    Ok(cached(&headers, &sha, "application/json", body, REVALIDATE))
}
