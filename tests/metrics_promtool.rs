//! What a real Prometheus makes of the service: `promtool` (Debian's `prometheus` package)
//! lints `/metrics` after real work, and checks and unit-tests the scrape configuration and
//! the alerting rules in `deploy/prometheus/`.

mod common;

use boneset_testkit::{skip, Input};
use common::*;
use std::path::Path;
use std::process::{Command, Stdio};
use std::time::Duration;

/// `promtool`, or why the checks cannot run.
fn promtool() -> Option<&'static str> {
    let found = Command::new("promtool")
        .arg("--version")
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .status()
        .is_ok_and(|s| s.success());
    if found {
        Some("promtool")
    } else {
        skip(
            Input::Tools,
            "promtool is not installed (Debian's prometheus package); the metrics were not linted",
        );
        None
    }
}

/// Run `promtool ARGS` with `stdin`; its exit status and everything it printed.
fn run(tool: &str, args: &[&str], stdin: Option<&[u8]>) -> (bool, String) {
    use std::io::Write;
    let mut child = Command::new(tool)
        .args(args)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")))
        .stdin(if stdin.is_some() {
            Stdio::piped()
        } else {
            Stdio::null()
        })
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("promtool starts");
    if let Some(bytes) = stdin {
        child.stdin.take().unwrap().write_all(bytes).unwrap();
    }
    let out = child.wait_with_output().unwrap();
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    (out.status.success(), text)
}

#[tokio::test]
async fn metrics_pass_promtool_after_real_work() {
    let Some(tool) = promtool() else { return };
    let s = Server::start(&[], &[]);
    let c = client();
    // Work of every kind first, so every family has samples: a job that succeeds, one that
    // fails (boxes share no fracture line), a 404.
    for (parts, outcome) in [(phantom_case(3), "succeeded"), (tiny_case(), "failed")] {
        let case = upload_ok(&c, &s, None, &parts).await;
        let job = job_ok(&c, &s, None, &case).await;
        let j = wait_job(
            &c,
            &s,
            None,
            job["id"].as_str().unwrap(),
            Duration::from_secs(120),
            terminal,
        )
        .await;
        assert_eq!(j["status"], outcome, "{j}");
    }
    let r = c
        .get(s.url("/v1/jobs/job_00000000000000000000000000000000"))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 404);
    let r = c.get(s.url("/metrics")).send().await.unwrap();
    assert_eq!(r.status(), 200);
    let content_type = r.headers()["content-type"].to_str().unwrap().to_string();
    assert!(
        content_type.starts_with("text/plain; version=0.0.4"),
        "the text exposition format: {content_type}"
    );
    let body = r.bytes().await.unwrap();
    let text = String::from_utf8_lossy(&body);
    for family in [
        "boneset_jobs",
        "boneset_queue_depth",
        "boneset_job_duration_seconds",
    ] {
        assert!(
            text.contains(&format!("# TYPE {family} ")),
            "{family} is exposed:\n{text}"
        );
    }
    // promtool's lint: exit 0 and nothing to say (it prints each problem it finds).
    let (ok, said) = run(tool, &["check", "metrics"], Some(&body));
    assert!(
        ok && said.trim().is_empty(),
        "promtool check metrics:\n{said}\non:\n{text}"
    );
}

#[test]
fn scrape_configuration_and_alerting_rules_pass_promtool() {
    let Some(tool) = promtool() else { return };
    let (ok, said) = run(
        tool,
        &["check", "rules", "deploy/prometheus/boneset-rules.yml"],
        None,
    );
    assert!(ok, "promtool check rules:\n{said}");
    assert!(said.contains("SUCCESS: 2 rules found"), "{said}");
    // The rules' own unit tests: each alert fires on the series it is meant for, and not on
    // the healthy ones beside them.
    let (ok, said) = run(
        tool,
        &["test", "rules", "deploy/prometheus/rules-test.yml"],
        None,
    );
    assert!(ok, "promtool test rules:\n{said}");
    // The configuration names the rules file; promtool checks it as well.
    let (ok, said) = run(
        tool,
        &["check", "config", "deploy/prometheus/prometheus.yml"],
        None,
    );
    assert!(ok, "promtool check config:\n{said}");
}
