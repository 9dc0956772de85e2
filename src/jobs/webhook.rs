//! Completion webhooks: a POST of `{"event": "job.finished", "delivery_id", "job"}` signed
//! with HMAC-SHA256 of the exact body (`Boneset-Signature: sha256=<hex>`), retried with
//! exponential backoff. Deliveries are rows in the store, so they survive restarts.
//! Loopback, private and link-local targets are refused unless allowed, and the address
//! checked is the one connected to (no DNS rebinding between check and use).

use super::Runtime;
use crate::store::Delivery;
use futures_util::StreamExt;
use hmac::{Hmac, Mac};
use sha2::Sha256;
use std::net::{IpAddr, SocketAddr};
use std::sync::Arc;
use std::time::Duration;
use tracing::{info, warn, Instrument};

/// Webhook settings.
#[derive(Debug, Clone)]
pub struct WebhookConfig {
    /// Allow loopback and private targets.
    pub allow_private: bool,
    /// Attempts before giving up.
    pub max_attempts: i64,
    /// First retry delay; doubles per attempt, capped at one hour.
    pub backoff: Duration,
}

/// Header carrying the signature.
pub const SIGNATURE_HEADER: &str = "Boneset-Signature";

/// `sha256=<hex of HMAC-SHA256(secret, body)>`.
pub fn signature(secret: &str, body: &[u8]) -> String {
    let mut mac =
        Hmac::<Sha256>::new_from_slice(secret.as_bytes()).expect("HMAC takes any key length");
    mac.update(body);
    format!("sha256={}", hex::encode(mac.finalize().into_bytes()))
}

/// Whether an address is one a webhook may reach without `allow_private`.
pub fn is_public(ip: IpAddr) -> bool {
    match ip {
        IpAddr::V4(v4) => {
            let o = v4.octets();
            !(v4.is_loopback()
                || v4.is_private()
                || v4.is_link_local()
                || v4.is_unspecified()
                || v4.is_broadcast()
                || v4.is_multicast()
                || v4.is_documentation()
                || o[0] == 0
                || (o[0] == 100 && (64..128).contains(&o[1]))
                // IETF protocol assignments (192.0.0.0/24: DS-Lite, NAT64 discovery, ...).
                || (o[0] == 192 && o[1] == 0 && o[2] == 0)
                || (o[0] == 198 && (o[1] == 18 || o[1] == 19))
                || o[0] >= 240)
        }
        IpAddr::V6(v6) => {
            if let Some(v4) = v6.to_ipv4_mapped() {
                return is_public(IpAddr::V4(v4));
            }
            let s = v6.segments();
            !(v6.is_loopback()
                || v6.is_unspecified()
                || v6.is_multicast()
                || (s[0] & 0xfe00) == 0xfc00
                || (s[0] & 0xffc0) == 0xfe80
                || (s[0] == 0x2001 && s[1] == 0x0db8)
                // NAT64 (64:ff9b::/96 and the local-use 64:ff9b:1::/48) and 6to4 (2002::/16)
                // carry an IPv4 address a gateway would reach, private ones included.
                || (s[0] == 0x0064 && s[1] == 0xff9b && s[2..6] == [0, 0, 0, 0])
                || (s[0] == 0x0064 && s[1] == 0xff9b && s[2] == 1)
                || s[0] == 0x2002)
        }
    }
}

/// Check a webhook URL when a job is created: absolute http(s), no credentials, and (unless
/// allowed) no literal private address. Host names are checked again at delivery.
pub fn check_url(url: &str, allow_private: bool) -> Result<(), String> {
    let u = reqwest::Url::parse(url).map_err(|e| format!("not an absolute URL: {e}"))?;
    if !matches!(u.scheme(), "http" | "https") {
        return Err("must be an http or https URL".into());
    }
    if !u.username().is_empty() || u.password().is_some() {
        return Err("must not carry credentials; use the signing secret".into());
    }
    let host = u.host_str().ok_or("must have a host")?;
    if !allow_private {
        let bare = host.trim_start_matches('[').trim_end_matches(']');
        if bare.eq_ignore_ascii_case("localhost")
            || bare.to_ascii_lowercase().ends_with(".localhost")
        {
            return Err("must not point to loopback".into());
        }
        if let Ok(ip) = bare.parse::<IpAddr>() {
            if !is_public(ip) {
                return Err(format!(
                    "must not point to a loopback, private or link-local address ({ip})"
                ));
            }
        }
    }
    Ok(())
}

/// Why an outbound delivery (webhook or DICOMweb push) failed.
pub(crate) enum Failure {
    /// Worth retrying later.
    Retry(String),
    /// Retrying the same request will not help.
    Permanent(String),
}

/// Resolve the target once and check every address against the SSRF rules; the request then
/// connects to the address checked. `switch` names the setting that allows private targets.
pub(crate) async fn resolve(
    u: &reqwest::Url,
    allow_private: bool,
    switch: &str,
) -> Result<SocketAddr, Failure> {
    let host = u
        .host_str()
        .ok_or_else(|| Failure::Permanent("no host".into()))?;
    let host = host.trim_start_matches('[').trim_end_matches(']');
    let port = u.port_or_known_default().unwrap_or(80);
    let addrs: Vec<SocketAddr> = tokio::net::lookup_host((host, port))
        .await
        .map_err(|e| Failure::Retry(format!("DNS: {e}")))?
        .collect();
    let addr = *addrs
        .first()
        .ok_or_else(|| Failure::Retry("DNS: no address".into()))?;
    if !allow_private && addrs.iter().any(|a| !is_public(a.ip())) {
        return Err(Failure::Permanent(format!(
            "target resolves to a non-public address ({}); allowed only with {switch}",
            addr.ip()
        )));
    }
    Ok(addr)
}

async fn deliver(d: &Delivery, allow_private: bool) -> Result<(), Failure> {
    let body = serde_json::to_vec(&serde_json::json!({
        "event": "job.finished",
        "delivery_id": d.id,
        "job": super::doc::job_document(&d.job),
    }))
    .expect("JSON serialises");
    let url = reqwest::Url::parse(&d.url).map_err(|e| Failure::Permanent(e.to_string()))?;
    let addr = resolve(&url, allow_private, "BONESET_WEBHOOK_ALLOW_PRIVATE").await?;
    let client = reqwest::Client::builder()
        .timeout(Duration::from_secs(10))
        .redirect(reqwest::redirect::Policy::none())
        .resolve(url.host_str().unwrap_or_default(), addr)
        .build()
        .map_err(|e| Failure::Retry(e.to_string()))?;
    let resp = client
        .post(url)
        .header("Content-Type", "application/json")
        .header("User-Agent", concat!("boneset/", env!("CARGO_PKG_VERSION")))
        .header("Boneset-Event", "job.finished")
        .header("Boneset-Delivery", d.id.as_str())
        .header(SIGNATURE_HEADER, signature(&d.secret, &body))
        .body(body)
        .send()
        .await
        .map_err(|e| Failure::Retry(format!("request: {e}")))?;
    if resp.status().is_success() {
        Ok(())
    } else {
        Err(Failure::Retry(format!("answered {}", resp.status())))
    }
}

/// Deliveries read at once.
const BATCH: usize = 16;
/// Deliveries of a batch in flight at once: a slow target (up to the 10 s timeout) holds up
/// one slot, not the whole queue.
const IN_FLIGHT: usize = 8;

/// Attempt one delivery and record the outcome (retry time, or given up).
async fn attempt(rt: &Runtime, d: &Delivery) {
    let cfg = &rt.cfg.webhooks;
    let (delivered, retry_at, result) = match deliver(d, cfg.allow_private).await {
        Ok(()) => {
            info!("webhook delivered");
            (true, None, "delivered")
        }
        Err(Failure::Permanent(why)) => {
            warn!(reason = %why, "webhook refused; giving up");
            (false, None, "gave_up")
        }
        Err(Failure::Retry(why)) if d.attempts + 1 >= cfg.max_attempts => {
            warn!(reason = %why, "webhook failed; giving up after the last attempt");
            (false, None, "gave_up")
        }
        Err(Failure::Retry(why)) => {
            let shift = d.attempts.clamp(0, 20) as u32;
            let delay = cfg
                .backoff
                .saturating_mul(1 << shift)
                .min(Duration::from_secs(3600));
            warn!(reason = %why, retry_in_ms = delay.as_millis() as u64, "webhook failed; will retry");
            (
                false,
                Some(crate::util::now_ms() + delay.as_millis() as i64),
                "retry",
            )
        }
    };
    rt.metrics.observe_webhook(result);
    if let Err(e) = rt
        .store
        .delivery_attempted(&d.id, delivered, retry_at)
        .await
    {
        warn!(error = %e, "recording the webhook attempt failed");
    }
}

/// Send due deliveries until shutdown, up to 8 at once (a slow target holds one slot).
pub async fn sender(rt: Arc<Runtime>) {
    loop {
        let due = match rt.store.due_deliveries(BATCH as i64).await {
            Ok(d) => d,
            Err(e) => {
                warn!(error = %e, "reading webhook deliveries failed");
                Vec::new()
            }
        };
        let full = due.len() == BATCH;
        futures_util::stream::iter(due)
            .for_each_concurrent(IN_FLIGHT, |d| {
                let span = tracing::info_span!("webhook", job_id = %d.job.id, delivery_id = %d.id, attempt = d.attempts + 1);
                let rt = &rt;
                async move { attempt(rt, &d).await }.instrument(span)
            })
            .await;
        if full {
            continue;
        }
        tokio::select! {
            _ = rt.webhook_wake.notified() => {}
            _ = tokio::time::sleep(Duration::from_millis(250)) => {}
            _ = rt.stopped() => return,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn signature_is_hmac_sha256_of_the_body() {
        // RFC 4231 test case 2.
        assert_eq!(
            signature("Jefe", b"what do ya want for nothing?"),
            "sha256=5bdcc146bf60754e6a042426089575c75a003f089d2739839dec58b964ec3843"
        );
    }

    #[test]
    fn private_addresses_are_not_public() {
        for a in [
            "127.0.0.1",
            "10.1.2.3",
            "172.16.0.1",
            "192.168.1.1",
            "169.254.169.254",
            "::1",
            "fd00::1",
            "::ffff:10.0.0.1",
            "100.64.0.1",
            "0.0.0.0",
            "192.0.0.1",
            "192.0.0.170",
            "64:ff9b::a00:1",
            "64:ff9b::7f00:1",
            "64:ff9b:1::a00:1",
            "2002:a00:1::1",
            "2002:7f00:1::",
        ] {
            assert!(!is_public(a.parse().unwrap()), "{a}");
        }
        for a in [
            "93.184.216.34",
            "2606:4700::1111",
            "192.0.1.1",
            "64:ff9c::1",
            "2001:4860::8888",
        ] {
            assert!(is_public(a.parse().unwrap()), "{a}");
        }
    }

    #[test]
    fn urls_are_checked() {
        assert!(check_url("https://hooks.example.org/x", false).is_ok());
        assert!(check_url("ftp://x.org/", false).is_err());
        assert!(check_url("https://u:p@x.org/", false).is_err());
        assert!(check_url("http://127.0.0.1:9/x", false).is_err());
        assert!(check_url("http://[::1]:9/x", false).is_err());
        assert!(check_url("http://127.0.0.1:9/x", true).is_ok());
        // Ranges that reach private IPv4 through a translator, and IETF-reserved ones.
        assert!(check_url("http://[64:ff9b::a9fe:a9fe]/x", false).is_err());
        assert!(check_url("http://[2002:c0a8:101::1]/x", false).is_err());
        assert!(check_url("http://192.0.0.8/x", false).is_err());
    }
}
