//! Prometheus metrics in the text exposition format, hand-rolled: a few counters and
//! histograms do not justify a metrics framework. Gauges (jobs by status, queue depth) are
//! read from the store at scrape time so every replica reports the same truth.

use crate::store::StoreStats;
use crate::util::lock;
use std::collections::BTreeMap;
use std::fmt::Write;
use std::sync::Mutex;

const LATENCY_BUCKETS: &[f64] = &[
    0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0,
];
const JOB_BUCKETS: &[f64] = &[
    0.1, 0.5, 1.0, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0, 600.0, 1800.0, 3600.0,
];

#[derive(Debug, Clone)]
struct Histogram {
    bounds: &'static [f64],
    counts: Vec<u64>,
    sum: f64,
    count: u64,
}

impl Histogram {
    fn new(bounds: &'static [f64]) -> Self {
        Histogram {
            bounds,
            counts: vec![0; bounds.len()],
            sum: 0.0,
            count: 0,
        }
    }
    fn observe(&mut self, v: f64) {
        for (i, b) in self.bounds.iter().enumerate() {
            if v <= *b {
                self.counts[i] += 1;
            }
        }
        self.sum += v;
        self.count += 1;
    }
    fn render(&self, out: &mut String, name: &str, labels: &str) {
        let sep = if labels.is_empty() { "" } else { "," };
        for (b, c) in self.bounds.iter().zip(&self.counts) {
            let _ = writeln!(out, "{name}_bucket{{{labels}{sep}le=\"{b}\"}} {c}");
        }
        let _ = writeln!(
            out,
            "{name}_bucket{{{labels}{sep}le=\"+Inf\"}} {}",
            self.count
        );
        let _ = writeln!(out, "{name}_sum{{{labels}}} {}", self.sum);
        let _ = writeln!(out, "{name}_count{{{labels}}} {}", self.count);
    }
}

/// The process's metrics registry.
#[derive(Debug, Default)]
pub struct Metrics {
    requests: Mutex<BTreeMap<(String, String, u16), u64>>,
    latency: Mutex<BTreeMap<String, Histogram>>,
    job_duration: Mutex<BTreeMap<&'static str, Histogram>>,
    webhooks: Mutex<BTreeMap<&'static str, u64>>,
}

fn escape(s: &str) -> String {
    s.replace('\\', "\\\\")
        .replace('"', "\\\"")
        .replace('\n', "\\n")
}

impl Metrics {
    /// Count one HTTP request on a route template (never a raw path: ids would explode the
    /// label set and could identify patients' cases).
    pub fn observe_request(&self, method: &str, route: &str, status: u16, seconds: f64) {
        *lock(&self.requests)
            .entry((method.into(), route.into(), status))
            .or_default() += 1;
        lock(&self.latency)
            .entry(route.into())
            .or_insert_with(|| Histogram::new(LATENCY_BUCKETS))
            .observe(seconds);
    }

    /// Record a finished run of the engine by its outcome.
    pub fn observe_job(&self, outcome: &'static str, seconds: f64) {
        lock(&self.job_duration)
            .entry(outcome)
            .or_insert_with(|| Histogram::new(JOB_BUCKETS))
            .observe(seconds);
    }

    /// Count a webhook delivery attempt by result (`delivered`, `retry`, `gave_up`).
    pub fn observe_webhook(&self, result: &'static str) {
        *lock(&self.webhooks).entry(result).or_default() += 1;
    }

    /// The exposition text, with the store's gauges and this process's running jobs.
    pub fn render(&self, stats: &StoreStats, running_here: usize) -> String {
        let mut out = String::new();
        out.push_str(
            "# HELP boneset_jobs Jobs in the store by status.\n# TYPE boneset_jobs gauge\n",
        );
        for (status, n) in &stats.jobs {
            let _ = writeln!(out, "boneset_jobs{{status=\"{status}\"}} {n}");
        }
        out.push_str("# HELP boneset_queue_depth Jobs waiting for a worker.\n# TYPE boneset_queue_depth gauge\n");
        let _ = writeln!(
            out,
            "boneset_queue_depth {}",
            stats.jobs.get("queued").copied().unwrap_or(0)
        );
        out.push_str("# HELP boneset_cases Stored cases.\n# TYPE boneset_cases gauge\n");
        let _ = writeln!(out, "boneset_cases {}", stats.cases);
        out.push_str("# HELP boneset_webhooks_pending Webhook deliveries not yet done.\n# TYPE boneset_webhooks_pending gauge\n");
        let _ = writeln!(out, "boneset_webhooks_pending {}", stats.pending_webhooks);
        out.push_str("# HELP boneset_jobs_running_here Jobs running in this process.\n# TYPE boneset_jobs_running_here gauge\n");
        let _ = writeln!(out, "boneset_jobs_running_here {running_here}");

        if let Some(m) = memory() {
            out.push_str("# HELP boneset_process_resident_memory_bytes Resident memory of this process now.\n# TYPE boneset_process_resident_memory_bytes gauge\n");
            let _ = writeln!(out, "boneset_process_resident_memory_bytes {}", m.resident);
            out.push_str("# HELP boneset_process_peak_resident_memory_bytes Peak resident memory of this process since it started (VmHWM).\n# TYPE boneset_process_peak_resident_memory_bytes gauge\n");
            let _ = writeln!(out, "boneset_process_peak_resident_memory_bytes {}", m.peak);
        }

        out.push_str("# HELP boneset_http_requests_total HTTP requests by route and status.\n# TYPE boneset_http_requests_total counter\n");
        for ((m, r, s), n) in lock(&self.requests).iter() {
            let _ = writeln!(
                out,
                "boneset_http_requests_total{{method=\"{}\",route=\"{}\",status=\"{s}\"}} {n}",
                escape(m),
                escape(r)
            );
        }
        out.push_str("# HELP boneset_http_request_duration_seconds HTTP request latency.\n# TYPE boneset_http_request_duration_seconds histogram\n");
        for (r, h) in lock(&self.latency).iter() {
            h.render(
                &mut out,
                "boneset_http_request_duration_seconds",
                &format!("route=\"{}\"", escape(r)),
            );
        }
        out.push_str("# HELP boneset_job_duration_seconds Engine run time by outcome.\n# TYPE boneset_job_duration_seconds histogram\n");
        for (o, h) in lock(&self.job_duration).iter() {
            h.render(
                &mut out,
                "boneset_job_duration_seconds",
                &format!("outcome=\"{o}\""),
            );
        }
        out.push_str("# HELP boneset_webhook_attempts_total Webhook delivery attempts by result.\n# TYPE boneset_webhook_attempts_total counter\n");
        for (r, n) in lock(&self.webhooks).iter() {
            let _ = writeln!(out, "boneset_webhook_attempts_total{{result=\"{r}\"}} {n}");
        }
        out
    }
}

/// Resident memory of this process, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Memory {
    /// Resident now (VmRSS).
    pub resident: u64,
    /// Peak resident since the process started (VmHWM).
    pub peak: u64,
}

/// This process's resident memory from `/proc/self/status` (Linux; `None` elsewhere or when
/// the file cannot be read).
pub fn memory() -> Option<Memory> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let kib = |key: &str| -> Option<u64> {
        let line = status.lines().find(|l| l.starts_with(key))?;
        line[key.len()..]
            .trim()
            .strip_suffix("kB")?
            .trim()
            .parse()
            .ok()
    };
    Some(Memory {
        resident: kib("VmRSS:")? * 1024,
        peak: kib("VmHWM:")? * 1024,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use openmetrics_parser::prometheus::parse_prometheus;
    use openmetrics_parser::{PrometheusType, PrometheusValue};

    /// A panic while a metrics lock is held (a handler's, say) does not take /metrics down
    /// nor stop the counting.
    #[test]
    fn metrics_survive_a_panic_while_a_lock_is_held() {
        let m = Metrics::default();
        m.observe_request("GET", "/v1/jobs", 200, 0.01);
        let r = std::panic::catch_unwind(|| {
            let _held = m.requests.lock().unwrap();
            let _also = m.latency.lock().unwrap();
            panic!("a panic while the metrics are locked");
        });
        assert!(r.is_err() && m.requests.is_poisoned() && m.latency.is_poisoned());
        m.observe_request("GET", "/v1/jobs", 200, 0.01);
        let text = m.render(&StoreStats::default(), 0);
        assert!(
            text.contains(
                "boneset_http_requests_total{method=\"GET\",route=\"/v1/jobs\",status=\"200\"} 2"
            ),
            "{text}"
        );
    }

    /// The families every exposition has (the memory gauges only where /proc is read).
    const FAMILIES: [(&str, PrometheusType); 9] = [
        ("boneset_jobs", PrometheusType::Gauge),
        ("boneset_queue_depth", PrometheusType::Gauge),
        ("boneset_cases", PrometheusType::Gauge),
        ("boneset_webhooks_pending", PrometheusType::Gauge),
        ("boneset_jobs_running_here", PrometheusType::Gauge),
        ("boneset_http_requests_total", PrometheusType::Counter),
        (
            "boneset_http_request_duration_seconds",
            PrometheusType::Histogram,
        ),
        ("boneset_job_duration_seconds", PrometheusType::Histogram),
        ("boneset_webhook_attempts_total", PrometheusType::Counter),
    ];

    /// The exposition, read back by a parser of the text format: every family has HELP and
    /// TYPE, every value parses, and label values come back unescaped as they went in.
    #[test]
    fn exposition_parses_with_help_type_values_and_escaped_labels() {
        let m = Metrics::default();
        // Routes are templates, but nothing stops one from holding what must be escaped.
        let hostile = "/v1/\"odd\"\\route\nnext";
        m.observe_request("GET", hostile, 200, 0.02);
        m.observe_request("GET", hostile, 200, 4.0);
        m.observe_request("POST", "/v1/cases", 201, 0.3);
        m.observe_job("succeeded", 12.0);
        m.observe_webhook("delivered");
        m.observe_webhook("retry");
        let stats = StoreStats {
            jobs: BTreeMap::from([("queued", 2), ("running", 1)]),
            cases: 3,
            pending_webhooks: 1,
        };
        let text = m.render(&stats, 1);
        let exp = parse_prometheus(&text).unwrap_or_else(|e| panic!("{e:?}:\n{text}"));

        for (name, kind) in FAMILIES {
            let f = exp
                .families
                .get(name)
                .unwrap_or_else(|| panic!("{name} missing:\n{text}"));
            assert_eq!(f.family_type, kind, "{name}");
        }
        let memory = [
            "boneset_process_resident_memory_bytes",
            "boneset_process_peak_resident_memory_bytes",
        ];
        assert_eq!(
            exp.families.len(),
            FAMILIES.len() + memory.len() * usize::from(super::memory().is_some())
        );
        for (name, f) in &exp.families {
            assert!(!f.help.trim().is_empty(), "{name} has no HELP");
            assert_ne!(f.family_type, PrometheusType::Unknown, "{name} has no TYPE");
        }

        let gauge = |family: &str, label: Option<(&str, &str)>| -> f64 {
            let s = exp.families[family]
                .iter_samples()
                .find(|s| {
                    label.is_none_or(|(k, v)| {
                        s.get_labelset().unwrap().get_label_value(k) == Some(v)
                    })
                })
                .unwrap_or_else(|| panic!("{family} {label:?}"));
            match &s.value {
                PrometheusValue::Gauge(n) => n.as_f64(),
                PrometheusValue::Counter(c) => c.value.as_f64(),
                v => panic!("{family}: {v:?}"),
            }
        };
        assert_eq!(gauge("boneset_jobs", Some(("status", "queued"))), 2.0);
        assert_eq!(gauge("boneset_queue_depth", None), 2.0);
        assert_eq!(gauge("boneset_cases", None), 3.0);
        assert_eq!(gauge("boneset_webhooks_pending", None), 1.0);
        assert_eq!(gauge("boneset_jobs_running_here", None), 1.0);
        assert_eq!(
            gauge("boneset_http_requests_total", Some(("route", hostile))),
            2.0
        );
        assert_eq!(
            gauge("boneset_webhook_attempts_total", Some(("result", "retry"))),
            1.0
        );

        let latency = exp.families["boneset_http_request_duration_seconds"]
            .iter_samples()
            .find(|s| s.get_labelset().unwrap().get_label_value("route") == Some(hostile))
            .expect("the hostile route's histogram");
        let PrometheusValue::Histogram(h) = &latency.value else {
            panic!("{:?}", latency.value)
        };
        assert_eq!(h.count, Some(2));
        assert_eq!(h.sum.map(|s| s.as_f64()), Some(0.02 + 4.0));
        let le = |bound: f64| {
            h.buckets
                .iter()
                .find(|b| b.upper_bound == bound)
                .map(|b| b.count.as_f64())
        };
        assert_eq!(le(0.025), Some(1.0));
        assert_eq!(le(5.0), Some(2.0));
        assert_eq!(le(f64::INFINITY), Some(2.0));
    }

    #[test]
    fn memory_is_read_on_linux() {
        if cfg!(target_os = "linux") {
            let m = super::memory().expect("/proc/self/status has VmRSS and VmHWM");
            assert!(m.resident > 0 && m.peak >= m.resident);
        }
    }
}
