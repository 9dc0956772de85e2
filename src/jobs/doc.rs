//! The job document served by the API and sent in webhooks.

use crate::store::JobRecord;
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
        "links": links,
    });
    if let Some(w) = &j.webhook {
        doc["webhook"] = json!({ "url": w.url });
    }
    doc
}
