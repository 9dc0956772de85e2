//! Retrieval of a series from the tenant's archive by DICOMweb WADO-RS (PS3.18 10.4):
//! `GET {studies}/{study}/series/{series}` with `Accept: multipart/related;
//! type="application/dicom"`, the instances read out of the multipart answer. The archive is
//! the one the STOW-RS push goes to (the same endpoints file and credentials); its studies
//! resource is the endpoint's `wado_url`, else its `stow_url`, which PS3.18 makes the same
//! resource. The same SSRF rules as the push apply (checked on the address connected to, no
//! redirects), the answer is read up to a byte limit, and nothing of it is logged.

use super::dicomweb::{Credentials, DicomwebConfig, Endpoint};
use super::webhook::{resolve, Failure};

/// Why a series could not be retrieved.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum RetrieveError {
    /// No archive is configured for the tenant.
    NoArchive,
    /// The archive has no such series (404).
    NotFound,
    /// The archive could not be reached or failed (connection, timeout, 5xx); worth retrying.
    Unavailable(String),
    /// The archive refused the request (401, 403, other 4xx) or answered something that is
    /// not a multipart of DICOM instances.
    Refused(String),
    /// The answer is larger than the limit.
    TooLarge(u64),
}

impl std::fmt::Display for RetrieveError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            RetrieveError::NoArchive => f.write_str(
                "no DICOMweb archive is configured for this tenant (BONESET_DICOMWEB_FILE)",
            ),
            RetrieveError::NotFound => f.write_str("the archive has no such series"),
            RetrieveError::Unavailable(why) => write!(f, "the archive is unavailable: {why}"),
            RetrieveError::Refused(why) => write!(f, "the archive refused the retrieval: {why}"),
            RetrieveError::TooLarge(max) => {
                write!(
                    f,
                    "the series is larger than {max} bytes (BONESET_MAX_BODY_BYTES)"
                )
            }
        }
    }
}

/// The instances (PS3.10 files) of one series of the tenant's archive, in the order the
/// archive sent them; at most `max_bytes` of answer are read.
pub async fn retrieve_series(
    cfg: &DicomwebConfig,
    tenant: &str,
    study_uid: &str,
    series_uid: &str,
    max_bytes: u64,
) -> Result<Vec<Vec<u8>>, RetrieveError> {
    let ep = cfg.endpoints.get(tenant).ok_or(RetrieveError::NoArchive)?;
    // The UIDs were checked (digits and dots), so they are safe in a path.
    let url = format!(
        "{}/{study_uid}/series/{series_uid}",
        ep.retrieve_url.trim_end_matches('/')
    );
    let mut resp = send_retrieve(cfg, ep, &url).await?;
    check_status(resp.status())?;
    let boundary = answer_boundary(&resp)?;
    let body = read_answer(&mut resp, max_bytes).await?;
    let parts = multipart_parts(&body, &boundary).map_err(RetrieveError::Refused)?;
    if parts.is_empty() {
        return Err(RetrieveError::NotFound);
    }
    Ok(parts)
}

/// Sends the WADO-RS request under the push's SSRF rules: to the address checked (pinned, so
/// a second lookup cannot swap it), no redirects, with the endpoint's credentials.
async fn send_retrieve(
    cfg: &DicomwebConfig,
    ep: &Endpoint,
    url: &str,
) -> Result<reqwest::Response, RetrieveError> {
    let url = reqwest::Url::parse(url).map_err(|e| RetrieveError::Refused(e.to_string()))?;
    let addr = resolve(&url, cfg.allow_private, "BONESET_DICOMWEB_ALLOW_PRIVATE")
        .await
        .map_err(|f| match f {
            Failure::Retry(why) => RetrieveError::Unavailable(why),
            Failure::Permanent(why) => RetrieveError::Refused(why),
        })?;
    let client = reqwest::Client::builder()
        .timeout(cfg.timeout)
        .redirect(reqwest::redirect::Policy::none())
        .resolve(url.host_str().unwrap_or_default(), addr)
        .build()
        .map_err(|e| RetrieveError::Unavailable(e.to_string()))?;
    let mut req = client
        .get(url)
        // The instances as stored; a SEG is small and the reader wants native pixel data,
        // which PS3.18 makes the default (Explicit VR Little Endian) when none is asked for.
        .header("Accept", "multipart/related; type=\"application/dicom\"")
        .header("User-Agent", concat!("boneset/", env!("CARGO_PKG_VERSION")));
    req = match &ep.credentials {
        Some(Credentials::Bearer(t)) => req.bearer_auth(t),
        Some(Credentials::Basic { username, password }) => req.basic_auth(username, Some(password)),
        None => req,
    };
    req.send().await.map_err(|e| {
        RetrieveError::Unavailable(if e.is_timeout() {
            format!("no answer within {} s", cfg.timeout.as_secs())
        } else if e.is_connect() {
            "the archive refused the connection or is unreachable".into()
        } else {
            format!("request failed: {e}")
        })
    })
}

/// Sorts the archive's status into no such series, worth retrying, or refused.
fn check_status(status: reqwest::StatusCode) -> Result<(), RetrieveError> {
    if status == reqwest::StatusCode::NOT_FOUND {
        return Err(RetrieveError::NotFound);
    }
    if status.is_server_error()
        || status == reqwest::StatusCode::REQUEST_TIMEOUT
        || status == reqwest::StatusCode::TOO_MANY_REQUESTS
    {
        return Err(RetrieveError::Unavailable(format!("HTTP {status}")));
    }
    if !status.is_success() {
        return Err(RetrieveError::Refused(format!("HTTP {status}")));
    }
    Ok(())
}

/// The answer's multipart boundary, checked before its body is read: an archive that answers
/// something else (an HTML login page, say) is refused without reading it.
fn answer_boundary(resp: &reqwest::Response) -> Result<String, RetrieveError> {
    let content_type = resp
        .headers()
        .get(reqwest::header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .unwrap_or_default()
        .to_string();
    boundary(&content_type).ok_or_else(|| {
        RetrieveError::Refused(format!(
            "the answer is not multipart/related with a boundary (Content-Type {:?})",
            content_type.chars().take(100).collect::<String>()
        ))
    })
}

/// The whole answer, stopped as soon as it passes the limit so a huge series is not held in
/// memory.
async fn read_answer(
    resp: &mut reqwest::Response,
    max_bytes: u64,
) -> Result<Vec<u8>, RetrieveError> {
    let mut body = Vec::new();
    loop {
        match resp.chunk().await {
            Ok(Some(c)) => {
                if body.len() as u64 + c.len() as u64 > max_bytes {
                    return Err(RetrieveError::TooLarge(max_bytes));
                }
                body.extend_from_slice(&c);
            }
            Ok(None) => return Ok(body),
            Err(e) => {
                return Err(RetrieveError::Unavailable(format!(
                    "the answer was cut off: {e}"
                )))
            }
        }
    }
}

/// The `boundary` parameter of a `multipart/related` content type.
fn boundary(content_type: &str) -> Option<String> {
    let mut params = content_type.split(';');
    let kind = params.next()?.trim();
    if !kind.eq_ignore_ascii_case("multipart/related") {
        return None;
    }
    params.find_map(|p| {
        let (k, v) = p.split_once('=')?;
        if k.trim().eq_ignore_ascii_case("boundary") {
            let v = v.trim().trim_matches('"');
            (!v.is_empty() && v.len() <= 200).then(|| v.to_string())
        } else {
            None
        }
    })
}

/// The bodies of a multipart answer (RFC 2046): each part between `--boundary` lines, after
/// its headers; parts whose Content-Type is not application/dicom are refused.
fn multipart_parts(body: &[u8], boundary: &str) -> Result<Vec<Vec<u8>>, String> {
    let delim = format!("--{boundary}");
    let d = delim.as_bytes();
    let find = |from: usize| -> Option<usize> {
        body.get(from..)?
            .windows(d.len())
            .position(|w| w == d)
            .map(|p| p + from)
    };
    let mut out = Vec::new();
    let Some(mut at) = find(0) else {
        return Err("the multipart answer has no boundary line".into());
    };
    loop {
        let after = at + d.len();
        if body.get(after..after + 2) == Some(b"--") {
            return Ok(out);
        }
        // The rest of the boundary line.
        let line_end = body[after..]
            .windows(2)
            .position(|w| w == b"\r\n")
            .map(|p| after + p + 2)
            .ok_or("a multipart boundary line does not end")?;
        let header_end = body[line_end..]
            .windows(4)
            .position(|w| w == b"\r\n\r\n")
            .map(|p| line_end + p)
            .ok_or("a multipart part has no end of headers")?;
        let headers = String::from_utf8_lossy(&body[line_end..header_end]).to_ascii_lowercase();
        let content_type = headers
            .lines()
            .find_map(|l| l.strip_prefix("content-type:"))
            .map(str::trim)
            .unwrap_or("application/dicom");
        if !content_type.starts_with("application/dicom") {
            return Err(format!(
                "a part is {:?}, not application/dicom",
                content_type.chars().take(80).collect::<String>()
            ));
        }
        let start = header_end + 4;
        let next =
            find(start).ok_or("the multipart answer ends inside a part (no closing boundary)")?;
        // The CRLF before the delimiter belongs to it.
        let end = if next >= 2 && &body[next - 2..next] == b"\r\n" {
            next - 2
        } else {
            next
        };
        out.push(body[start..end.max(start)].to_vec());
        at = next;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn multipart_answers_are_split() {
        assert_eq!(
            boundary("multipart/related; type=\"application/dicom\"; boundary=\"abc\"").as_deref(),
            Some("abc")
        );
        assert_eq!(boundary("application/json"), None);
        let body = b"preamble\r\n--abc\r\nContent-Type: application/dicom\r\n\r\nONE\r\n--abc\r\nContent-Type: application/dicom\r\n\r\nTWO\r\n--abc--\r\n";
        assert_eq!(
            multipart_parts(body, "abc").unwrap(),
            vec![b"ONE".to_vec(), b"TWO".to_vec()]
        );
        let html = b"--abc\r\nContent-Type: text/html\r\n\r\n<html>\r\n--abc--";
        assert!(multipart_parts(html, "abc").is_err());
        let cut = b"--abc\r\nContent-Type: application/dicom\r\n\r\nONE";
        assert!(multipart_parts(cut, "abc").is_err());
    }
}
