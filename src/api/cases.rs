//! `POST /v1/cases` (multipart upload, validated completely before anything is stored),
//! `GET` and `DELETE /v1/cases/{id}`. Validation itself is [`crate::cases`], which the jobs
//! use too.

use super::auth::Caller;
use super::extract::ApiPath;
use super::AppState;
use crate::cases::{build, MANIFEST_PART};
use crate::problem::Problem;
use crate::store::{CaseBytes, CaseFile, CaseRecord, Deleted, Labels};
use crate::util::{new_id, now_ms, rfc3339, sha256_hex};
use axum::extract::multipart::MultipartError;
use axum::extract::{FromRequest, Multipart, Request, State};
use axum::http::{header, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use serde_json::{json, Value};
use std::collections::BTreeMap;

/// The optional multipart part that carries the case's labels (a JSON object of strings).
/// A part rather than a member of `case.json`: the manifest describes the bone (the CLI and
/// the evaluation read it too, and it refuses unknown members), the labels are the client's
/// bookkeeping of one upload, and a front end adds them as one more form field.
pub const LABELS_PART: &str = "labels";
fn upload_problem(fault: &str, part: Option<&str>, detail: String) -> Problem {
    let mut p = Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid-case",
        "The case is not valid",
        detail,
    )
    .with("fault", fault);
    if let Some(part) = part {
        p = p.with("part", part);
    }
    p
}

fn multipart_problem(e: MultipartError, limit: usize) -> Problem {
    if e.status() == StatusCode::PAYLOAD_TOO_LARGE {
        Problem::too_large(limit)
    } else {
        Problem::bad_request(format!(
            "the multipart body could not be read: {}",
            e.body_text()
        ))
    }
}

/// Bytes of an oversized body read and discarded before answering `413`.
const DRAIN_MAX: u64 = 64 * 1024 * 1024;

async fn drain(body: axum::body::Body) {
    use futures_util::StreamExt;
    let mut stream = body.into_data_stream();
    let _ = tokio::time::timeout(std::time::Duration::from_secs(10), async {
        while let Some(Ok(_)) = stream.next().await {}
    })
    .await;
}

/// Read every part into memory (bounded by the body limit), refusing malformed uploads; the
/// case's bytes and the `labels` part, if sent.
async fn read_parts(req: Request, st: &AppState) -> Result<(CaseBytes, Option<Vec<u8>>), Problem> {
    let limit = st.cfg.args.max_body_bytes;
    if let Some(len) = req
        .headers()
        .get(header::CONTENT_LENGTH)
        .and_then(|v| v.to_str().ok())
        .and_then(|v| v.parse::<u64>().ok())
    {
        if len > limit as u64 {
            // Read (and drop) a moderately oversized body so the client sees the 413 rather
            // than a reset connection; a huge one is cut off.
            if len <= limit as u64 + DRAIN_MAX {
                drain(req.into_body()).await;
            }
            return Err(Problem::too_large(limit));
        }
    }
    let mut mp = Multipart::from_request(req, st).await.map_err(|rej| {
        if rej.status() == StatusCode::UNSUPPORTED_MEDIA_TYPE || rej.status() == StatusCode::BAD_REQUEST {
            Problem::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
                "upload a case as multipart/form-data: a part `manifest` (case.json) and one part per mesh, named by its file name",
            )
        } else {
            Problem::bad_request(rej.body_text())
        }
    })?;
    let mut manifest = None;
    let mut labels = None;
    let mut files = BTreeMap::new();
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| multipart_problem(e, limit))?
    {
        let Some(name) = field.name().map(str::to_string).filter(|n| !n.is_empty()) else {
            return Err(upload_problem(
                "unnamed_part",
                None,
                "every part needs a name: `manifest` or the mesh's file name".into(),
            ));
        };
        let data = field
            .bytes()
            .await
            .map_err(|e| multipart_problem(e, limit))?;
        if name == MANIFEST_PART {
            if manifest.replace(data.to_vec()).is_some() {
                return Err(upload_problem(
                    "duplicate_part",
                    Some(&name),
                    "the part `manifest` was sent twice".into(),
                ));
            }
            continue;
        }
        if name == LABELS_PART {
            if labels.replace(data.to_vec()).is_some() {
                return Err(upload_problem(
                    "duplicate_part",
                    Some(&name),
                    "the part `labels` was sent twice".into(),
                ));
            }
            continue;
        }
        if let Err(why) = boneset_io::check_mesh_name(&name) {
            return Err(upload_problem(
                "bad_part_name",
                Some(&name),
                format!("part `{}`: {why}", name.escape_debug()),
            ));
        }
        if files.insert(name.clone(), data.to_vec()).is_some() {
            return Err(upload_problem(
                "duplicate_part",
                Some(&name),
                format!("the part `{name}` was sent twice"),
            ));
        }
    }
    let manifest = manifest.ok_or_else(|| {
        upload_problem(
            "missing_manifest",
            Some(MANIFEST_PART),
            "no part `manifest`: send case.json in a part named `manifest`".into(),
        )
    })?;
    Ok((CaseBytes { manifest, files }, labels))
}

/// The labels of an upload: the part `labels`, a JSON object of strings.
fn upload_labels(part: Option<&[u8]>) -> Result<Labels, Problem> {
    let Some(bytes) = part else {
        return Ok(Labels::new());
    };
    let value: Value = serde_json::from_slice(bytes).map_err(|e| {
        Problem::invalid(
            LABELS_PART,
            format!("the part `labels` must be a JSON object of strings, such as {{\"patient\": \"p-17\"}}: {e}"),
        )
        .with("part", LABELS_PART)
    })?;
    super::labels::parse(&value, LABELS_PART).map_err(|p| p.with("part", LABELS_PART))
}

fn case_document(c: &CaseRecord) -> Value {
    json!({
        "id": c.id,
        "created_at": rfc3339(c.created_at),
        "fragments": c.fragments,
        "parameters": c.parameters,
        "files": c.files.iter().map(|f| json!({"name": f.name, "size": f.size, "sha256": f.sha256})).collect::<Vec<_>>(),
        "labels": c.labels,
        "links": { "self": format!("/v1/cases/{}", c.id), "jobs": "/v1/jobs" },
    })
}

/// `POST /v1/cases`: validate the whole case, then store it; `201` with the case.
pub async fn upload(
    State(st): State<AppState>,
    caller: Caller,
    req: Request,
) -> Result<Response, Problem> {
    let Ok(_slot) = st.uploads.clone().try_acquire_owned() else {
        return Err(Problem::unavailable(
            "uploads-busy",
            format!(
                "{} uploads are being received already, the most allowed; retry shortly",
                st.cfg.args.max_concurrent_uploads
            ),
            5,
        ));
    };
    let read = read_parts(req, &st)
        .await
        .and_then(|(bytes, labels)| Ok((bytes, upload_labels(labels.as_deref())?)));
    let (bytes, labels) = match read {
        Ok(b) => b,
        Err(p) => {
            // The rest of the body may be unread and hyper then closes the connection; say
            // so, or a client reusing it races the close and its next request fails.
            let mut res = p.into_response();
            res.headers_mut().insert(
                header::CONNECTION,
                axum::http::HeaderValue::from_static("close"),
            );
            return Ok(res);
        }
    };
    let limits = st.cfg.limits;
    let (bytes, built) = tokio::task::spawn_blocking(move || {
        let r = build(&bytes, &limits);
        (bytes, r)
    })
    .await
    .map_err(|e| {
        tracing::error!(error = %e, "case validation task failed");
        Problem::internal()
    })?;
    let loaded = built.inspect_err(|p| {
        let fault = p.extensions.get("fault").and_then(|v| v.as_str());
        tracing::info!(fault = fault.unwrap_or(""), "case rejected");
    })?;
    let file = |name: &str, b: &[u8]| CaseFile {
        name: name.to_string(),
        sha256: sha256_hex(b),
        size: b.len() as u64,
    };
    let record = CaseRecord {
        id: new_id("case"),
        tenant: caller.tenant.clone(),
        created_at: now_ms(),
        fragments: loaded.case.fragments.iter().map(|f| f.id.clone()).collect(),
        parameters: loaded.parameters,
        manifest: file(MANIFEST_PART, &bytes.manifest),
        files: bytes.files.iter().map(|(n, b)| file(n, b)).collect(),
        labels,
    };
    st.rt.store.put_case(record.clone(), bytes).await?;
    tracing::info!(target: "audit", action = "case.create", case_id = %record.id, tenant = %caller.tenant, fragments = record.fragments.len(), "case stored");
    let loc = format!("/v1/cases/{}", record.id);
    Ok((
        StatusCode::CREATED,
        [(header::LOCATION, loc)],
        Json(case_document(&record)),
    )
        .into_response())
}

/// `GET /v1/cases/{id}`.
pub async fn get(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Json<Value>, Problem> {
    let c = st
        .rt
        .store
        .get_case(&caller.tenant, &id)
        .await?
        .ok_or_else(|| Problem::not_found("case", &id))?;
    Ok(Json(case_document(&c)))
}

/// `DELETE /v1/cases/{id}`: the case, its files and its finished jobs; `409` while a job of
/// it is queued or running.
pub async fn delete(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<StatusCode, Problem> {
    match st.rt.store.delete_case(&caller.tenant, &id).await? {
        Deleted::Yes => {
            st.adjust_sessions.forget_case(&id);
            tracing::info!(target: "audit", action = "case.delete", case_id = %id, tenant = %caller.tenant, "case deleted");
            Ok(StatusCode::NO_CONTENT)
        }
        Deleted::NotFound => Err(Problem::not_found("case", &id)),
        Deleted::InUse => Err(Problem::new(
            StatusCode::CONFLICT,
            "case-in-use",
            "The case is in use",
            format!("case `{id}` has queued or running jobs; cancel them first"),
        )),
    }
}
