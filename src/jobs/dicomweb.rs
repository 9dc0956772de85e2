//! The push of a succeeded job's best solution into the tenant's archive by DICOMweb STOW-RS
//! (PS3.18 10.5): the same `multipart/related; type="application/dicom"` body that
//! `GET /v1/jobs/{id}/solutions/1/dicom` serves, POSTed to the tenant's configured URL.
//!
//! Deliveries are rows in the store (one per job, made when the job is created, due once it
//! succeeds), so they survive restarts; they are retried with exponential backoff like the
//! webhooks. The instance UIDs are derived from the job, so a retry after a lost answer
//! stores the same instances again, never duplicates. Targets follow the webhooks' SSRF rules
//! (loopback and private addresses only with `--dicomweb-allow-private`, checked on the
//! address connected to). Credentials come from the endpoints file (a mounted secret) and are
//! never logged, and neither is anything of the archive's answer beyond its status.

use super::webhook::{check_url, resolve, Failure};
use super::Runtime;
use crate::export::dicom::DicomSeries;
use crate::store::{DicomAttempt, DueDicomDelivery, StoredSeries};
use serde::Deserialize;
use std::collections::HashMap;
use std::sync::Arc;
use std::time::Duration;
use tracing::{info, warn};

/// How the service authenticates to an archive.
#[derive(Clone, PartialEq, Eq)]
pub enum Credentials {
    /// `Authorization: Bearer <token>`.
    Bearer(String),
    /// HTTP basic authentication.
    Basic {
        /// User name.
        username: String,
        /// Password.
        password: String,
    },
}

impl std::fmt::Debug for Credentials {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        // Never print the secret, whatever logs a Debug of the configuration.
        match self {
            Credentials::Bearer(_) => f.write_str("Bearer(<redacted>)"),
            Credentials::Basic { username, .. } => {
                write!(
                    f,
                    "Basic {{ username: {username:?}, password: <redacted> }}"
                )
            }
        }
    }
}

/// A tenant's archive.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Endpoint {
    /// The STOW-RS URL (e.g. `https://pacs.example.org/dicom-web/studies`).
    pub url: String,
    /// The studies resource that series are retrieved from by WADO-RS (`POST /v1/cases`
    /// with `dicomweb`): the entry's `wado_url`, else its `stow_url` (the same resource in
    /// PS3.18).
    pub retrieve_url: String,
    /// Credentials, if the archive needs them.
    pub credentials: Option<Credentials>,
}

/// Settings of the DICOMweb push.
#[derive(Debug, Clone, Default)]
pub struct DicomwebConfig {
    /// Endpoint per tenant; a tenant without one gets no push.
    pub endpoints: HashMap<String, Endpoint>,
    /// Allow loopback and private targets.
    pub allow_private: bool,
    /// Attempts before giving up.
    pub max_attempts: i64,
    /// First retry delay; doubles per attempt, capped at one hour.
    pub backoff: Duration,
    /// Time allowed for one STOW-RS request.
    pub timeout: Duration,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EndpointsFile {
    endpoints: Vec<EndpointEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct EndpointEntry {
    tenant: String,
    stow_url: String,
    #[serde(default)]
    wado_url: Option<String>,
    #[serde(default)]
    bearer_token: Option<String>,
    #[serde(default)]
    basic: Option<BasicEntry>,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct BasicEntry {
    username: String,
    password: String,
}

/// Read the endpoints file: `{"endpoints": [{"tenant": "...", "stow_url": "https://...",
/// "wado_url": "https://..." (optional), "bearer_token": "..." | "basic": {"username":
/// "...", "password": "..."}}]}`. Errors never repeat a credential.
pub fn load_endpoints(
    path: &std::path::Path,
    allow_private: bool,
) -> Result<HashMap<String, Endpoint>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("DICOMweb endpoints file {}: {e}", path.display()))?;
    // serde_json's messages quote no values for these shapes, only positions and names.
    let file: EndpointsFile = serde_json::from_str(&text)
        .map_err(|e| format!("DICOMweb endpoints file {}: {e}", path.display()))?;
    let mut out = HashMap::new();
    for e in file.endpoints {
        let who = format!("DICOMweb endpoint of tenant `{}`", e.tenant);
        check_url(&e.stow_url, allow_private).map_err(|why| {
            format!("{who}: stow_url {why} (set BONESET_DICOMWEB_ALLOW_PRIVATE for an archive on a private network)")
        })?;
        if let Some(w) = &e.wado_url {
            check_url(w, allow_private).map_err(|why| {
                format!("{who}: wado_url {why} (set BONESET_DICOMWEB_ALLOW_PRIVATE for an archive on a private network)")
            })?;
        }
        let credentials = match (e.bearer_token, e.basic) {
            (Some(_), Some(_)) => {
                return Err(format!("{who}: give `bearer_token` or `basic`, not both"))
            }
            (Some(t), None) if t.trim().is_empty() => {
                return Err(format!("{who}: `bearer_token` is empty"))
            }
            (Some(t), None) => Some(Credentials::Bearer(t.trim().to_string())),
            (None, Some(b)) if b.username.is_empty() || b.username.contains(':') => {
                return Err(format!(
                    "{who}: the basic user name must be non-empty and without `:`"
                ))
            }
            (None, Some(b)) => Some(Credentials::Basic {
                username: b.username,
                password: b.password,
            }),
            (None, None) => None,
        };
        if out
            .insert(
                e.tenant.clone(),
                Endpoint {
                    retrieve_url: e.wado_url.unwrap_or_else(|| e.stow_url.clone()),
                    url: e.stow_url,
                    credentials,
                },
            )
            .is_some()
        {
            return Err(format!("{who} is configured twice"));
        }
    }
    Ok(out)
}

/// What an archive's answer says about the instances sent.
fn stored_instances(body: &[u8]) -> Result<(Vec<String>, Vec<String>), String> {
    let v: serde_json::Value =
        serde_json::from_slice(body).map_err(|e| format!("the answer is not DICOM JSON ({e})"))?;
    let uids = |seq: &str| -> Vec<String> {
        v[seq]["Value"]
            .as_array()
            .map(|items| {
                items
                    .iter()
                    .filter_map(|it| it["00081155"]["Value"][0].as_str().map(str::to_string))
                    .collect()
            })
            .unwrap_or_default()
    };
    // ReferencedSOPSequence, FailedSOPSequence.
    Ok((uids("00081199"), uids("00081198")))
}

/// The start of an answer's body for the delivery state (bounded; the archive's own words).
fn answer_excerpt(status: reqwest::StatusCode, body: &[u8]) -> String {
    let text = String::from_utf8_lossy(&body[..body.len().min(400)]);
    let text: String = text.chars().filter(|c| !c.is_control()).collect();
    if text.trim().is_empty() {
        format!("HTTP {status}")
    } else {
        format!("HTTP {status}: {}", text.trim())
    }
}

/// One STOW-RS push of a delivery's series (its first solution); the series the archive now
/// holds and its answer's status, or why not and whether trying again can help.
async fn push(rt: &Runtime, d: &DueDicomDelivery) -> Result<(StoredSeries, String), Failure> {
    let cfg = &rt.cfg.dicomweb;
    let ep = cfg.endpoints.get(&d.job.tenant).ok_or_else(|| {
        Failure::Permanent(
            "no DICOMweb endpoint is configured for this tenant any more (BONESET_DICOMWEB_FILE)"
                .into(),
        )
    })?;
    let series = series_to_push(rt, d).await?;
    let expected: Vec<String> = series
        .instances
        .iter()
        .map(|i| i.sop_instance_uid.clone())
        .collect();
    let (content_type, body) = crate::export::dicom::multipart_related(&series);
    let (status, answer) = stow(cfg, ep, content_type, body).await?;
    judge_answer(status, &answer, series, expected)
}

/// The series of the job's first solution; a store failure is worth retrying, a deleted case
/// or an unwritable series is not.
async fn series_to_push(rt: &Runtime, d: &DueDicomDelivery) -> Result<DicomSeries, Failure> {
    crate::export::dicom::load_series(rt.store.as_ref(), &rt.cfg.limits, &d.job, "1")
        .await
        .map_err(|e| match e {
            crate::export::dicom::LoadError::Store(e) => {
                Failure::Retry(format!("reading the result: {e}"))
            }
            crate::export::dicom::LoadError::CaseGone => {
                Failure::Permanent("the case was deleted before the push".into())
            }
            other => {
                Failure::Permanent(format!("the DICOM series could not be written: {other:?}"))
            }
        })
}

/// Sends the STOW-RS request under the SSRF rules (to the address checked, no redirects),
/// with the endpoint's credentials; the answer's status and body.
async fn stow(
    cfg: &DicomwebConfig,
    ep: &Endpoint,
    content_type: String,
    body: Vec<u8>,
) -> Result<(reqwest::StatusCode, Vec<u8>), Failure> {
    let url = reqwest::Url::parse(&ep.url).map_err(|e| Failure::Permanent(e.to_string()))?;
    let addr = resolve(&url, cfg.allow_private, "BONESET_DICOMWEB_ALLOW_PRIVATE").await?;
    let client = reqwest::Client::builder()
        .timeout(cfg.timeout)
        .redirect(reqwest::redirect::Policy::none())
        .resolve(url.host_str().unwrap_or_default(), addr)
        .build()
        .map_err(|e| Failure::Retry(e.to_string()))?;
    let mut req = client
        .post(url)
        .header("Content-Type", content_type)
        .header("Accept", "application/dicom+json")
        .header("User-Agent", concat!("boneset/", env!("CARGO_PKG_VERSION")))
        .body(body);
    req = match &ep.credentials {
        Some(Credentials::Bearer(t)) => req.bearer_auth(t),
        Some(Credentials::Basic { username, password }) => req.basic_auth(username, Some(password)),
        None => req,
    };
    let resp = req.send().await.map_err(|e| {
        Failure::Retry(if e.is_timeout() {
            format!("no answer within {} s", cfg.timeout.as_secs())
        } else if e.is_connect() {
            "the archive refused the connection or is unreachable".to_string()
        } else {
            format!("request failed: {e}")
        })
    })?;
    let status = resp.status();
    let answer = resp
        .bytes()
        .await
        .map_err(|e| Failure::Retry(format!("reading the answer: {e}")))?;
    Ok((status, answer.to_vec()))
}

/// Whether the archive stored every instance sent: only then is the delivery done; a partial
/// store, bad credentials or a wrong URL will not get better by retrying, an overloaded or
/// failing archive may.
fn judge_answer(
    status: reqwest::StatusCode,
    answer: &[u8],
    series: DicomSeries,
    expected: Vec<String>,
) -> Result<(StoredSeries, String), Failure> {
    let excerpt = answer_excerpt(status, answer);
    if status.is_success() || status == reqwest::StatusCode::CONFLICT {
        // 200: all stored; 202: some stored with warnings or failures; 409: none stored.
        let (stored, failed) =
            stored_instances(answer).map_err(|why| Failure::Retry(format!("{why}; {excerpt}")))?;
        let missing: Vec<&String> = expected.iter().filter(|u| !stored.contains(u)).collect();
        if missing.is_empty() {
            let stored = StoredSeries {
                study_instance_uid: series.study_instance_uid,
                series_instance_uid: series.series_instance_uid,
                sop_instance_uids: expected,
            };
            return Ok((stored, format!("HTTP {status}")));
        }
        return Err(Failure::Permanent(format!(
            "the archive stored {} of {} instances ({} refused); {excerpt}",
            expected.len() - missing.len(),
            expected.len(),
            failed.len()
        )));
    }
    if status.is_server_error()
        || status == reqwest::StatusCode::REQUEST_TIMEOUT
        || status == reqwest::StatusCode::TOO_MANY_REQUESTS
    {
        Err(Failure::Retry(excerpt))
    } else {
        // Other 4xx (bad credentials, wrong URL): retrying the same request will not help.
        Err(Failure::Permanent(excerpt))
    }
}

/// Push due deliveries until shutdown.
pub async fn sender(rt: Arc<Runtime>) {
    const BATCH: i64 = 4;
    loop {
        let claim = rt.cfg.dicomweb.timeout * BATCH as u32 + Duration::from_secs(30);
        let due = match rt.store.due_dicom_deliveries(BATCH, claim).await {
            Ok(d) => d,
            Err(e) => {
                warn!(error = %e, "reading DICOMweb deliveries failed");
                Vec::new()
            }
        };
        for d in &due {
            let cfg = &rt.cfg.dicomweb;
            let span = tracing::info_span!("dicomweb", job_id = %d.job.id, tenant = %d.job.tenant, attempt = d.attempts + 1);
            let _e = span.enter();
            let attempt = match push(&rt, d).await {
                Ok((stored, answer)) => {
                    info!(
                        instances = stored.sop_instance_uids.len(),
                        "DICOM series stored in the archive"
                    );
                    DicomAttempt::Delivered { stored, answer }
                }
                Err(Failure::Permanent(why)) => {
                    warn!("DICOMweb push refused; giving up");
                    DicomAttempt::Failed { answer: why }
                }
                Err(Failure::Retry(why)) if d.attempts + 1 >= cfg.max_attempts => {
                    warn!("DICOMweb push failed; giving up after the last attempt");
                    DicomAttempt::Failed {
                        answer: format!("{why} (after {} attempts)", d.attempts + 1),
                    }
                }
                Err(Failure::Retry(why)) => {
                    let shift = d.attempts.clamp(0, 20) as u32;
                    let delay = cfg
                        .backoff
                        .saturating_mul(1 << shift)
                        .min(Duration::from_secs(3600));
                    warn!(
                        retry_in_ms = delay.as_millis() as u64,
                        "DICOMweb push failed; will retry"
                    );
                    DicomAttempt::Retry {
                        at_ms: crate::util::now_ms() + delay.as_millis() as i64,
                        answer: why,
                    }
                }
            };
            if let Err(e) = rt.store.dicom_delivery_attempted(&d.job.id, attempt).await {
                warn!(error = %e, "recording the DICOMweb attempt failed");
            }
        }
        if due.len() as i64 == BATCH {
            continue;
        }
        tokio::select! {
            _ = rt.dicom_wake.notified() => {}
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
            _ = rt.stopped() => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn credentials_never_print() {
        let b = Credentials::Bearer("tok-secret".into());
        let p = Credentials::Basic {
            username: "u".into(),
            password: "pw-secret".into(),
        };
        assert!(!format!("{b:?} {p:?}").contains("secret"));
    }

    #[test]
    fn endpoints_file_is_checked() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("e.json");
        std::fs::write(&f, r#"{"endpoints": [{"tenant": "r", "stow_url": "https://pacs.example.org/dicom-web/studies", "basic": {"username": "u", "password": "pw-secret"}}]}"#).unwrap();
        let e = load_endpoints(&f, false).unwrap();
        assert!(matches!(
            e["r"].credentials,
            Some(Credentials::Basic { .. })
        ));
        std::fs::write(&f, r#"{"endpoints": [{"tenant": "r", "stow_url": "http://127.0.0.1:8042/dicom-web/studies", "bearer_token": "tok-secret"}]}"#).unwrap();
        let err = load_endpoints(&f, false).unwrap_err();
        assert!(
            err.contains("loopback") && !err.contains("tok-secret"),
            "{err}"
        );
        assert!(load_endpoints(&f, true).is_ok());
        // Retrieval: from the STOW-RS studies resource unless wado_url says otherwise, which
        // follows the same rules.
        let e = load_endpoints(&f, true).unwrap();
        assert_eq!(
            e["r"].retrieve_url,
            "http://127.0.0.1:8042/dicom-web/studies"
        );
        std::fs::write(&f, r#"{"endpoints": [{"tenant": "r", "stow_url": "https://pacs.example.org/stow/studies", "wado_url": "https://pacs.example.org/wado/studies"}]}"#).unwrap();
        let e = load_endpoints(&f, false).unwrap();
        assert_eq!(e["r"].retrieve_url, "https://pacs.example.org/wado/studies");
        std::fs::write(&f, r#"{"endpoints": [{"tenant": "r", "stow_url": "https://pacs.example.org/stow/studies", "wado_url": "http://10.0.0.5/wado/studies"}]}"#).unwrap();
        let err = load_endpoints(&f, false).unwrap_err();
        assert!(err.contains("wado_url"), "{err}");
    }

    #[test]
    fn stow_answers_are_read() {
        let body = br#"{"00081190": {"vr": "UR", "Value": ["http://x/studies/1"]},
            "00081199": {"vr": "SQ", "Value": [{"00081150": {"vr": "UI", "Value": ["1.2.840.10008.5.1.4.1.1.104.3"]}, "00081155": {"vr": "UI", "Value": ["2.25.1"]}}]},
            "00081198": {"vr": "SQ", "Value": [{"00081155": {"vr": "UI", "Value": ["2.25.2"]}}]}}"#;
        let (ok, failed) = stored_instances(body).unwrap();
        assert_eq!(
            (ok, failed),
            (vec!["2.25.1".to_string()], vec!["2.25.2".to_string()])
        );
        assert!(stored_instances(b"<html>").is_err());
    }
}
