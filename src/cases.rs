//! Case assembly from stored or uploaded bytes, shared by the upload route, the artifact
//! routes and the job worker (so the job layer does not depend on the HTTP layer): the
//! validated case, or the `invalid-case` problem document naming the fault.

use crate::problem::Problem;
use crate::store::CaseBytes;
use boneset_io::{CaseError, LimitName, LoadedCase};
use http::StatusCode;
use serde_json::json;

/// The multipart part that carries `case.json`.
pub const MANIFEST_PART: &str = "manifest";

/// The problem document of a rejected case: `invalid-case` naming the fault (the stable
/// code of `boneset-io`), and the fragment, the part and the manifest path when known.
pub fn case_problem(e: &CaseError) -> Problem {
    if e.is_server_fault() {
        tracing::error!(error = %e, "case limits are misconfigured");
        return Problem::internal();
    }
    let status = match e.limit() {
        Some((LimitName::MaxMeshBytes | LimitName::MaxManifestBytes, _)) => {
            StatusCode::PAYLOAD_TOO_LARGE
        }
        _ => StatusCode::UNPROCESSABLE_ENTITY,
    };
    let mut p = Problem::new(
        status,
        "invalid-case",
        "The case is not valid",
        e.to_string(),
    )
    .with("fault", e.kind());
    if let Some(f) = e.fragment() {
        p = p.with("fragment", f);
    }
    if let Some(part) = e.part() {
        p = p.with("part", part);
    } else if e.path().is_some() {
        p = p.with("part", MANIFEST_PART);
    }
    if let Some(path) = e.path().filter(|p| !p.is_empty()) {
        p = p.with("path", path);
    }
    if let Some(m) = e.mesh_error() {
        p = p.with("mesh_fault", m.kind.code());
    }
    if let Some(v) = e.volume_error() {
        p = p.with("volume_fault", v.kind.code());
    }
    if let Some(l) = e.label() {
        p = p.with("label", l);
    }
    if let Some((limit, max)) = e.limit() {
        p = p.with("limit", json!({ "name": limit.as_str(), "max": max }));
    }
    p
}

/// Parse and validate a case's bytes (CPU work: call it off the async threads): the
/// engine's case, the manifest and its parameter overrides, or the problem to answer.
pub fn build(bytes: &CaseBytes, limits: &boneset_io::Limits) -> Result<LoadedCase, Problem> {
    boneset_io::build_case(&bytes.manifest, &bytes.files, limits).map_err(|e| case_problem(&e))
}
