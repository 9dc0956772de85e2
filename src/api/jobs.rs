//! `POST /v1/jobs`, `GET`/`DELETE /v1/jobs/{id}`, `POST /v1/jobs/{id}/cancel`,
//! `POST /v1/jobs/{id}/dicom-push`.

use super::auth::Caller;
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::jobs::doc::{add_dicom_delivery, dicom_delivery_document, job_document};
use crate::jobs::hub::StopReason;
use crate::jobs::webhook::check_url;
use crate::problem::Problem;
use crate::store::{
    CancelOutcome, CreateJob, Deleted, DicomDelivery, DicomDeliveryState, JobRecord, Labels,
    NewJob, QueueLimits, WebhookSpec,
};
use crate::util::{is_id, new_id, sha256_hex};
use axum::extract::State;
use axum::http::{header, HeaderMap, HeaderValue, StatusCode};
use axum::response::{IntoResponse, Response};
use axum::Json;
use boneset_engine::Params;
use serde::Deserialize;
use serde_json::Value;

/// The body of `POST /v1/jobs`.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CreateJobBody {
    /// The case to reconstruct.
    pub case_id: String,
    /// Parameter overrides on top of the manifest's.
    #[serde(default, deserialize_with = "present")]
    pub parameters: Option<Value>,
    /// Optional completion webhook.
    #[serde(default, deserialize_with = "present")]
    pub webhook: Option<WebhookBody>,
    /// Store the best solution in the tenant's DICOMweb archive when the job succeeds
    /// (default: yes when the tenant has one; `false` opts out).
    #[serde(default, deserialize_with = "present")]
    pub dicom_push: Option<bool>,
    /// Client labels (see `api::labels`).
    #[serde(default, deserialize_with = "present")]
    pub labels: Option<Value>,
}

/// An optional field that, when present, must hold its type: `null` is refused like any
/// other wrong type (serde's default maps `null` to `None`, the same as absent), so a body
/// the contract calls invalid is not silently accepted.
fn present<'de, D: serde::Deserializer<'de>, T: Deserialize<'de>>(
    d: D,
) -> Result<Option<T>, D::Error> {
    T::deserialize(d).map(Some)
}

/// A webhook as requested.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct WebhookBody {
    /// http(s) URL to POST to.
    pub url: String,
    /// HMAC-SHA256 key, 16-256 characters.
    pub secret: String,
}

/// Seconds a poller should wait before asking again about an unfinished job.
pub const POLL_AFTER_S: u64 = 1;

fn job_response(
    status: StatusCode,
    job: &JobRecord,
    dicom: Option<&DicomDelivery>,
    location: bool,
) -> Response {
    let mut doc = job_document(job);
    add_dicom_delivery(&mut doc, job, dicom);
    let mut res = (status, Json(doc)).into_response();
    let h = res.headers_mut();
    if location {
        h.insert(
            header::LOCATION,
            HeaderValue::from_str(&format!("/v1/jobs/{}", job.id)).expect("ids are ASCII"),
        );
    }
    if !job.status.is_terminal() {
        h.insert(header::RETRY_AFTER, HeaderValue::from(POLL_AFTER_S));
    }
    res
}

fn idempotency_key(headers: &HeaderMap) -> Result<Option<String>, Problem> {
    let Some(v) = headers.get("idempotency-key") else {
        return Ok(None);
    };
    let k = v.to_str().ok().map(str::trim).unwrap_or("");
    if k.is_empty() || k.len() > 255 || !k.bytes().all(|b| (0x21..0x7f).contains(&b)) {
        return Err(Problem::bad_request(
            "`Idempotency-Key` must be 1-255 visible ASCII characters",
        ));
    }
    Ok(Some(k.to_string()))
}

/// The checks of a job request that need no store: the parameters an object, the webhook's
/// URL and secret, the labels, and whether the result is pushed to the tenant's archive
/// (`dicom_push` true only where one is configured). Its parameters, labels and that.
fn checked_body(
    st: &AppState,
    caller: &Caller,
    req: &CreateJobBody,
) -> Result<(Value, Labels, bool), Problem> {
    let parameters = req
        .parameters
        .clone()
        .unwrap_or_else(|| serde_json::json!({}));
    if !parameters.is_object() {
        return Err(Problem::invalid(
            "parameters",
            "`parameters` must be a JSON object",
        ));
    }
    if let Some(w) = &req.webhook {
        check_url(&w.url, st.cfg.args.webhook_allow_private)
            .map_err(|why| Problem::invalid("webhook.url", format!("webhook url {why}")))?;
        if !(16..=256).contains(&w.secret.chars().count()) {
            return Err(Problem::invalid(
                "webhook.secret",
                "webhook secret must be 16-256 characters",
            ));
        }
    }
    let labels = match &req.labels {
        Some(v) => super::labels::parse(v, "labels")?,
        None => Default::default(),
    };
    let push = st.cfg.dicomweb.contains_key(&caller.tenant) && req.dicom_push != Some(false);
    if req.dicom_push == Some(true) && !push {
        return Err(Problem::invalid(
            "dicom_push",
            "`dicom_push` is true but no DICOMweb archive is configured for your tenant; ask the operator to add one (BONESET_DICOMWEB_FILE) or leave `dicom_push` out",
        ));
    }
    Ok((parameters, labels, push))
}

/// The problem of a job the store did not queue (`create` answers the queued ones itself).
/// A well-formed `case_id` of no case of the caller's (or of another tenant's): `404`, as
/// `GET /v1/cases/{id}` of it.
fn unknown_case(case_id: &str) -> Problem {
    Problem::new(
        StatusCode::NOT_FOUND,
        "not-found",
        "Not found",
        format!("no case with id `{case_id}`; upload it first with POST /v1/cases"),
    )
    .with("field", "case_id")
}

fn refusal(outcome: CreateJob, st: &AppState, case_id: &str) -> Problem {
    match outcome {
        CreateJob::Created(_) | CreateJob::Replayed(_) => {
            unreachable!("a queued job is answered by `create`, not refused")
        }
        CreateJob::KeyReused => Problem::new(
            StatusCode::UNPROCESSABLE_ENTITY,
            "idempotency-key-reused",
            "Idempotency key reused",
            "this Idempotency-Key was used with a different request body; use a new key for a new request",
        ),
        // Deleted since it was read: as if it had never been there.
        CreateJob::CaseNotFound => unknown_case(case_id),
        CreateJob::QueueFull => Problem::unavailable(
            "queue-full",
            format!(
                "the job queue is full ({} queued jobs); retry later",
                st.cfg.args.max_queued
            ),
            10,
        ),
        CreateJob::TenantQueueFull => Problem::new(
            StatusCode::TOO_MANY_REQUESTS,
            "tenant-queue-full",
            "Too many queued jobs",
            format!(
                "you have {} queued jobs, the most allowed; wait for some to finish",
                st.cfg.args.max_queued_per_tenant
            ),
        )
        .retry_after(10),
    }
}

/// `POST /v1/jobs`: `202` with `Location`; the same `Idempotency-Key` and body replays it.
pub async fn create(
    State(st): State<AppState>,
    caller: Caller,
    headers: HeaderMap,
    ApiJson(body): ApiJson<Value>,
) -> Result<Response, Problem> {
    let key = idempotency_key(&headers)?;
    // Hash of the parsed body: the same JSON with other whitespace or key order is the same
    // request (serde_json's map is ordered).
    let request_hash = sha256_hex(body.to_string().as_bytes());
    let req: CreateJobBody =
        serde_json::from_value(body).map_err(|e| Problem::invalid("body", e.to_string()))?;
    if !is_id(&req.case_id, "case") {
        return Err(Problem::invalid(
            "case_id",
            format!(
                "`{}` is not a case id (`case_` and 32 hex digits, as POST /v1/cases answers)",
                req.case_id
            ),
        ));
    }
    let (parameters, labels, push) = checked_body(&st, &caller, &req)?;
    let case = st
        .rt
        .store
        .get_case(&caller.tenant, &req.case_id)
        .await?
        .ok_or_else(|| unknown_case(&req.case_id))?;
    Params::default()
        .with_overrides(&case.parameters)
        .and_then(|p| p.with_overrides(&parameters))
        .map_err(|e| Problem::invalid("parameters", e))?;
    let job = NewJob {
        id: new_id("job"),
        tenant: caller.tenant.clone(),
        case_id: req.case_id.clone(),
        parameters,
        webhook: req.webhook.map(|w| WebhookSpec {
            url: w.url,
            secret: w.secret,
        }),
        idempotency: key.map(|k| (k, request_hash)),
        labels,
    };
    let limits = QueueLimits {
        max_queued: st.cfg.args.max_queued,
        max_queued_per_tenant: st.cfg.args.max_queued_per_tenant,
    };
    // The push is made after the job's insert; a crash in between loses it only for a
    // request whose client saw no answer, and its retry (same Idempotency-Key) makes it.
    let store = &st.rt.store;
    let dicom = |j: JobRecord| async move {
        if !push {
            return Ok::<_, Problem>((j, None));
        }
        store.add_dicom_delivery(&j.id).await?;
        let d = store.get_dicom_delivery(&j.tenant, &j.id).await?;
        Ok((j, d))
    };
    match st.rt.store.create_job(job, limits).await? {
        CreateJob::Created(j) => {
            let (j, d) = dicom(j).await?;
            tracing::info!(target: "audit", action = "job.create", job_id = %j.id, case_id = %j.case_id, tenant = %caller.tenant, dicom_push = push, "job queued");
            st.rt.wake();
            Ok(job_response(StatusCode::ACCEPTED, &j, d.as_ref(), true))
        }
        CreateJob::Replayed(j) => {
            let (j, d) = dicom(j).await?;
            let mut res = job_response(StatusCode::ACCEPTED, &j, d.as_ref(), true);
            res.headers_mut()
                .insert("idempotent-replayed", HeaderValue::from_static("true"));
            Ok(res)
        }
        refused => Err(refusal(refused, &st, &req.case_id)),
    }
}

/// `GET /v1/jobs/{id}`, with `Retry-After` while the job is not finished.
pub async fn get(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, Problem> {
    let mut job = st
        .rt
        .store
        .get_job(&caller.tenant, &id)
        .await?
        .ok_or_else(|| Problem::not_found("job", &id))?;
    // Fresher progress than the last heartbeat when the job runs here.
    if let (false, Some(step)) = (
        job.status.is_terminal(),
        st.rt.hub.get(&id).and_then(|c| c.last_step()),
    ) {
        if step.progress > job.progress {
            job.progress = step.progress;
            job.stage = Some(step.stage.to_string());
        }
    }
    let dicom = st.rt.store.get_dicom_delivery(&caller.tenant, &id).await?;
    Ok(job_response(StatusCode::OK, &job, dicom.as_ref(), false))
}

/// `POST /v1/jobs/{id}/cancel`: a queued job is canceled at once, a running one at the
/// engine's next checkpoint; `202` with the job.
pub async fn cancel(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, Problem> {
    let out = st.rt.store.request_cancel(&caller.tenant, &id).await?;
    let job = match out {
        CancelOutcome::NotFound => return Err(Problem::not_found("job", &id)),
        CancelOutcome::AlreadyFinished(j) => {
            return Err(Problem::new(
                StatusCode::CONFLICT,
                "job-finished",
                "The job has already finished",
                format!(
                    "job `{id}` is {}; there is nothing to cancel",
                    j.status.as_str()
                ),
            ))
        }
        CancelOutcome::Canceled(j) => j,
        CancelOutcome::Requested(j) => {
            if let Some(ch) = st.rt.hub.get(&id) {
                ch.stop(StopReason::Client);
            }
            j
        }
    };
    tracing::info!(target: "audit", action = "job.cancel", job_id = %id, tenant = %caller.tenant, "job cancel requested");
    let dicom = st.rt.store.get_dicom_delivery(&caller.tenant, &id).await?;
    Ok(job_response(
        StatusCode::ACCEPTED,
        &job,
        dicom.as_ref(),
        true,
    ))
}

/// `DELETE /v1/jobs/{id}`: a finished job and its result; `409` while queued or running.
pub async fn delete(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<StatusCode, Problem> {
    match st.rt.store.delete_job(&caller.tenant, &id).await? {
        Deleted::Yes => {
            tracing::info!(target: "audit", action = "job.delete", job_id = %id, tenant = %caller.tenant, "job deleted");
            Ok(StatusCode::NO_CONTENT)
        }
        Deleted::NotFound => Err(Problem::not_found("job", &id)),
        Deleted::InUse => Err(Problem::new(
            StatusCode::CONFLICT,
            "job-not-finished",
            "The job has not finished",
            format!("job `{id}` is still queued or running; cancel it first"),
        )),
    }
}

/// `POST /v1/jobs/{id}/dicom-push`: send a succeeded job's best solution to the tenant's
/// archive again. A `failed` push is reset (no attempts, due now) and the sender woken, `202`;
/// a push still `pending` is left as it is, `202`; a `delivered` one is not sent again, `200`;
/// a job without a push gets one when the tenant has an archive, `202`. The body is the push's
/// state as the job document shows it. `409` unless the job succeeded, `422` when a push
/// would be queued but the tenant has no archive configured.
pub async fn dicom_push(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
) -> Result<Response, Problem> {
    let job = super::artifacts::finished_job(&st, &caller.tenant, &id).await?;
    let store = &st.rt.store;
    // Checked only where something would be queued: a delivered push needs no archive to be
    // reported, and a pending one is already queued.
    let archive = || {
        if st.cfg.dicomweb.contains_key(&caller.tenant) {
            Ok(())
        } else {
            Err(Problem::new(
                StatusCode::UNPROCESSABLE_ENTITY,
                "dicomweb-not-configured",
                "No DICOMweb archive is configured",
                "your tenant has no DICOMweb archive to push to; ask the operator to add its STOW-RS endpoint to the endpoints file (BONESET_DICOMWEB_FILE, read at start)",
            ))
        }
    };
    // The job may be deleted between the steps below: then it is not found.
    let reread = || async {
        store
            .get_dicom_delivery(&caller.tenant, &id)
            .await?
            .ok_or_else(|| Problem::not_found("job", &id))
    };
    let (d, outcome) = match store.get_dicom_delivery(&caller.tenant, &id).await? {
        Some(d) if d.state == DicomDeliveryState::Failed => {
            archive()?;
            match store.requeue_dicom_delivery(&caller.tenant, &id).await? {
                Some(d) => (d, "requeued"),
                // A concurrent call (here or on another replica) reset it first: the push is
                // on its way once, and this answer says where it stands.
                None => (reread().await?, "requeued_by_another_call"),
            }
        }
        Some(d) if d.state == DicomDeliveryState::Delivered => (d, "already_delivered"),
        Some(d) => (d, "already_pending"),
        None => {
            archive()?;
            // Idempotent insert: concurrent calls make one push.
            store.add_dicom_delivery(&id).await?;
            (reread().await?, "created")
        }
    };
    if matches!(outcome, "requeued" | "created") {
        st.rt.wake_dicom_sender();
    }
    tracing::info!(target: "audit", action = "dicom.push", job_id = %id, tenant = %caller.tenant, outcome, "DICOM push asked for");
    let body = Json(dicom_delivery_document(&job, &d));
    if d.state == DicomDeliveryState::Delivered {
        return Ok((StatusCode::OK, body).into_response());
    }
    let mut res = (StatusCode::ACCEPTED, body).into_response();
    let h = res.headers_mut();
    // Where the push's progress shows: the job's `dicom_delivery`.
    h.insert(
        header::LOCATION,
        HeaderValue::from_str(&format!("/v1/jobs/{}", job.id)).expect("ids are ASCII"),
    );
    h.insert(header::RETRY_AFTER, HeaderValue::from(POLL_AFTER_S));
    Ok(res)
}
