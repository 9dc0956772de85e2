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
use serde::Deserialize;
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
    let req = refuse_oversized(req, limit).await?;
    let mp = open_multipart(req, st).await?;
    let parts = collect_parts(mp, limit).await?;
    let manifest = manifest_or_volume(parts.manifest, &parts.files)?;
    Ok((
        CaseBytes {
            manifest,
            files: parts.files,
        },
        parts.labels,
    ))
}

/// Answers `413` before reading a body its `Content-Length` already says is too large.
async fn refuse_oversized(req: Request, limit: usize) -> Result<Request, Problem> {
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
    Ok(req)
}

/// The body as multipart, or a `415` that says what an upload looks like (a body that is
/// not multipart/form-data is the likeliest client mistake).
async fn open_multipart(req: Request, st: &AppState) -> Result<Multipart, Problem> {
    Multipart::from_request(req, st).await.map_err(|rej| {
        if rej.status() == StatusCode::UNSUPPORTED_MEDIA_TYPE || rej.status() == StatusCode::BAD_REQUEST {
            Problem::new(
                StatusCode::UNSUPPORTED_MEDIA_TYPE,
                "unsupported-media-type",
                "Unsupported media type",
                "upload a case as multipart/form-data: a part `manifest` (case.json) and one part per mesh (or the labelled volume), named by its file name; or send application/json naming a SEG series in the archive ({\"dicomweb\": {\"study_instance_uid\": ..., \"series_instance_uid\": ...}})",
            )
        } else {
            Problem::bad_request(rej.body_text())
        }
    })
}

/// The parts of an upload, sorted by their role.
struct Parts {
    manifest: Option<Vec<u8>>,
    labels: Option<Vec<u8>>,
    files: BTreeMap<String, Vec<u8>>,
}

/// Reads the parts one by one, refusing an unnamed, badly named or repeated part as soon as
/// it arrives.
async fn collect_parts(mut mp: Multipart, limit: usize) -> Result<Parts, Problem> {
    let mut parts = Parts {
        manifest: None,
        labels: None,
        files: BTreeMap::new(),
    };
    while let Some(field) = mp
        .next_field()
        .await
        .map_err(|e| multipart_problem(e, limit))?
    {
        let Some(name) = field.name().map(str::to_string).filter(|n| !n.is_empty()) else {
            return Err(upload_problem(
                "unnamed_part",
                None,
                "every part needs a name: `manifest`, or the mesh's or volume's file name".into(),
            ));
        };
        let data = field
            .bytes()
            .await
            .map_err(|e| multipart_problem(e, limit))?;
        let slot = match name.as_str() {
            MANIFEST_PART => &mut parts.manifest,
            LABELS_PART => &mut parts.labels,
            _ => {
                add_file(&mut parts.files, name, data.to_vec())?;
                continue;
            }
        };
        if slot.replace(data.to_vec()).is_some() {
            return Err(upload_problem(
                "duplicate_part",
                Some(&name),
                format!("the part `{name}` was sent twice"),
            ));
        }
    }
    Ok(parts)
}

/// Adds a mesh or volume part, whose name becomes a file name of the stored case.
fn add_file(
    files: &mut BTreeMap<String, Vec<u8>>,
    name: String,
    data: Vec<u8>,
) -> Result<(), Problem> {
    if let Err(why) = boneset_io::check_part_name(&name) {
        return Err(upload_problem(
            "bad_part_name",
            Some(&name),
            format!("part `{}`: {why}", name.escape_debug()),
        ));
    }
    if files.insert(name.clone(), data).is_some() {
        return Err(upload_problem(
            "duplicate_part",
            Some(&name),
            format!("the part `{name}` was sent twice"),
        ));
    }
    Ok(())
}

/// The manifest sent, or the one written for a labelled volume sent alone.
fn manifest_or_volume(
    manifest: Option<Vec<u8>>,
    files: &BTreeMap<String, Vec<u8>>,
) -> Result<Vec<u8>, Problem> {
    match manifest {
        Some(m) => Ok(m),
        // A labelled volume alone (a DICOM SEG as the PACS has it) is a case: every label a
        // fragment, named by its segment. The manifest written for it is stored like an
        // uploaded one, so the case reads back the same.
        None if files.len() == 1 && files.keys().all(|n| boneset_io::is_volume_name(n)) => {
            Ok(boneset_io::volume_manifest(files.keys().next().map(String::as_str).unwrap_or_default()))
        }
        None => Err(upload_problem(
            "missing_manifest",
            Some(MANIFEST_PART),
            "no part `manifest`: send case.json in a part named `manifest` (only a labelled volume sent alone needs none)".into(),
        )),
    }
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

/// `POST /v1/cases`: validate the whole case, then store it; `201` with the case. A
/// multipart upload of the case's files, or (`application/json`) the UIDs of a DICOM SEG
/// series to retrieve from the tenant's archive (by WADO-RS, see `from_archive`).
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
    let json = req
        .headers()
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            v.split(';')
                .next()
                .is_some_and(|m| m.trim().eq_ignore_ascii_case("application/json"))
        });
    if json {
        let (bytes, labels) = from_archive(req, &st, &caller).await?;
        return store_case(&st, &caller, bytes, labels).await;
    }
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
    store_case(&st, &caller, bytes, labels).await
}

/// Validate a case's bytes off the async threads, then store it; `201` with the case.
async fn store_case(
    st: &AppState,
    caller: &Caller,
    bytes: CaseBytes,
    labels: Labels,
) -> Result<Response, Problem> {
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

/// The JSON body of `POST /v1/cases` that names a series in the archive.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArchiveCase {
    dicomweb: ArchiveSeries,
    #[serde(default)]
    labels: Option<Value>,
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct ArchiveSeries {
    study_instance_uid: String,
    series_instance_uid: String,
}

/// Largest JSON body naming a series (two UIDs and labels).
const ARCHIVE_REQUEST_MAX: usize = 64 * 1024;

/// The file name the retrieved SEG is stored under (the case's only part).
pub const RETRIEVED_SEG: &str = "segmentation.dcm";

/// `POST /v1/cases` with `{"dicomweb": {"study_instance_uid", "series_instance_uid"}}`: the
/// series retrieved by WADO-RS from the tenant's archive (the push's endpoint), its one SEG
/// instance made the case's only file, with the manifest of a volume alone. Nothing is stored
/// before the whole series is in and the case is valid, so a retrieval cut off (by the
/// archive, the network or a restart of this service) leaves no case: the request fails and
/// is repeated, never half a case.
async fn from_archive(
    req: Request,
    st: &AppState,
    caller: &Caller,
) -> Result<(CaseBytes, Labels), Problem> {
    let (ask, labels) = archive_request(req).await?;
    let (study, series) = (&ask.study_instance_uid, &ask.series_instance_uid);
    let started = std::time::Instant::now();
    let instances = crate::jobs::wado::retrieve_series(
        &st.rt.cfg.dicomweb,
        &caller.tenant,
        study,
        series,
        st.cfg.args.max_body_bytes as u64,
    )
    .await
    .map_err(|e| archive_problem(&e, study, series))?;
    let (segs, others): (Vec<Vec<u8>>, Vec<Vec<u8>>) = instances
        .into_iter()
        .partition(|b| boneset_io::is_segmentation(b));
    tracing::info!(
        instances = segs.len() + others.len(),
        segmentations = segs.len(),
        ms = started.elapsed().as_millis() as u64,
        "series retrieved from the archive"
    );
    let seg = only_segmentation(segs, others.len(), series)?;
    let bytes = CaseBytes {
        manifest: boneset_io::volume_manifest(RETRIEVED_SEG),
        files: BTreeMap::from([(RETRIEVED_SEG.to_string(), seg)]),
    };
    Ok((bytes, labels))
}

/// The series named and the labels of a JSON upload, checked before the archive is asked
/// anything.
async fn archive_request(req: Request) -> Result<(ArchiveSeries, Labels), Problem> {
    let body = axum::body::to_bytes(req.into_body(), ARCHIVE_REQUEST_MAX)
        .await
        .map_err(|_| {
            Problem::bad_request(format!(
                "the JSON body could not be read (at most {ARCHIVE_REQUEST_MAX} bytes)"
            ))
        })?;
    let ask: ArchiveCase = serde_json::from_slice(&body).map_err(|e| {
        Problem::invalid(
            "dicomweb",
            format!("expected {{\"dicomweb\": {{\"study_instance_uid\": \"...\", \"series_instance_uid\": \"...\"}}, \"labels\": {{...}}}}: {e}"),
        )
    })?;
    for (field, uid) in [
        (
            "dicomweb.study_instance_uid",
            &ask.dicomweb.study_instance_uid,
        ),
        (
            "dicomweb.series_instance_uid",
            &ask.dicomweb.series_instance_uid,
        ),
    ] {
        boneset_io::check_uid(uid).map_err(|why| {
            Problem::invalid(field, format!("`{field}` is not a DICOM UID: {why}"))
        })?;
    }
    let labels = match &ask.labels {
        Some(v) => super::labels::parse(v, LABELS_PART)?,
        None => Labels::new(),
    };
    Ok((ask.dicomweb, labels))
}

/// The series' one Segmentation instance: a case is one SEG, so a series with none (the CT's,
/// named by mistake) or several is refused.
fn only_segmentation(segs: Vec<Vec<u8>>, others: usize, series: &str) -> Result<Vec<u8>, Problem> {
    match <[Vec<u8>; 1]>::try_from(segs) {
        Ok([seg]) => Ok(seg),
        Err(segs) => Err(Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "invalid-case",
            "The case is not valid",
            if segs.is_empty() {
                format!(
                    "series {series} holds {others} instances and no Segmentation (SEG, SOP class {}); name the SEG's series, not the CT's",
                    boneset_io::SEGMENTATION_STORAGE
                )
            } else {
                format!(
                    "series {series} holds {} Segmentation instances; a case is one SEG: store each in its own series",
                    segs.len()
                )
            },
        )
        .with("fault", if segs.is_empty() { "no_segmentation" } else { "several_segmentations" })),
    }
}

fn archive_problem(e: &crate::jobs::wado::RetrieveError, study: &str, series: &str) -> Problem {
    use crate::jobs::wado::RetrieveError as E;
    let what = format!("series {series} of study {study}");
    match e {
        E::NoArchive => Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "no-archive",
            "No archive is configured",
            format!("{e}: ask the operator to give this tenant a DICOMweb endpoint, or upload the SEG as a file"),
        )
        .with("fault", "no_archive"),
        E::NotFound => Problem::new(
            StatusCode::NOT_FOUND,
            "not-found",
            "Not found",
            format!("the archive has no {what}"),
        ),
        E::TooLarge(max) => Problem::too_large(*max as usize),
        E::Unavailable(_) => Problem::new(
            StatusCode::BAD_GATEWAY,
            "archive-unavailable",
            "The archive is unavailable",
            format!("retrieving {what}: {e}; nothing was stored, retry later"),
        )
        .retry_after(30),
        E::Refused(_) => Problem::new(
            StatusCode::BAD_GATEWAY,
            "archive-refused",
            "The archive refused the retrieval",
            format!("retrieving {what}: {e}; nothing was stored"),
        ),
    }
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
