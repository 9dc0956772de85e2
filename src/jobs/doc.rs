//! The job document served by the API and sent in webhooks.

use crate::store::{DicomDelivery, DicomDeliveryState, JobRecord, JobStatus};
use crate::util::rfc3339;
use serde_json::{json, Value};

/// The public JSON of a job. The webhook secret is never part of it.
pub fn job_document(j: &JobRecord) -> Value {
    let base = format!("/v1/jobs/{}", j.id);
    let mut links = json!({
        "self": base,
        "events": format!("{base}/events"),
        "cancel": format!("{base}/cancel"),
        "case": format!("/v1/cases/{}", j.case_id),
    });
    if j.status == crate::store::JobStatus::Succeeded {
        links["result"] = json!(format!("{base}/result"));
    }
    let mut doc = json!({
        "id": j.id,
        "case_id": j.case_id,
        "status": j.status,
        "progress": j.progress,
        "stage": j.stage,
        "attempt": j.attempt,
        "cancel_requested": j.cancel_requested,
        "parameters": j.parameters,
        "created_at": rfc3339(j.created_at),
        "started_at": j.started_at.map(rfc3339),
        "finished_at": j.finished_at.map(rfc3339),
        "error": j.error,
        "labels": j.labels,
        "links": links,
    });
    if let Some(w) = &j.webhook {
        doc["webhook"] = json!({ "url": w.url });
    }
    doc
}

/// Add the job's DICOMweb push (`dicom_delivery`) to its document, when it has one.
pub fn add_dicom_delivery(doc: &mut Value, j: &JobRecord, d: Option<&DicomDelivery>) {
    if let Some(d) = d {
        doc["dicom_delivery"] = dicom_delivery_document(j, d);
    }
}

/// The public JSON of a job's DICOMweb push: the job document's `dicom_delivery`, and the
/// body of `POST /v1/jobs/{id}/dicom-push`.
pub fn dicom_delivery_document(j: &JobRecord, d: &DicomDelivery) -> Value {
    if j.status.is_terminal() && j.status != JobStatus::Succeeded {
        return json!({
            "state": "skipped",
            "attempts": d.attempts,
            "answer": format!("the job {}: there is no solution to store", j.status.as_str()),
        });
    }
    let mut out = json!({ "state": d.state, "attempts": d.attempts });
    if let Some(s) = &d.stored {
        out["study_instance_uid"] = json!(s.study_instance_uid);
        out["series_instance_uid"] = json!(s.series_instance_uid);
        out["sop_instance_uids"] = json!(s.sop_instance_uids);
    }
    if let Some(a) = &d.answer {
        out["answer"] = json!(a);
    }
    if let Some(t) = d.attempted_at {
        out["last_attempt_at"] = json!(rfc3339(t));
    }
    if let (DicomDeliveryState::Pending, Some(t), true) = (d.state, d.next_at, d.attempts > 0) {
        out["next_attempt_at"] = json!(rfc3339(t));
    }
    out
}
