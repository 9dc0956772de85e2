//! The PACS round trip against a real archive: Orthanc with its DICOMweb plugin, started by
//! the tests. A job of a tenant with a DICOMweb endpoint stores its best solution there by
//! STOW-RS; the tests read the instances back through Orthanc's REST API (study, series,
//! instance count, the STL inside each one equal to the fragment's mesh moved by the
//! solution's transform), run `dciodvfy` on every instance produced, and take the archive
//! down, make it answer 500 and make it slow: retries, a clear delivery state, nothing lost.

mod common;
#[path = "common/orthanc.rs"]
mod orthanc;

use axum::body::Bytes;
use axum::extract::State;
use axum::http::{HeaderMap, Method, StatusCode, Uri};
use axum::response::{IntoResponse, Response};
use common::*;
use orthanc::{dciodvfy, Orthanc, PASSWORD, USER};
use serde_json::{json, Value};
use std::collections::BTreeMap;
use std::path::Path;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
use std::time::Duration;

const STUDY_UID: &str = "1.2.826.0.1.3680043.10.1066.4242.1";
const FRAME_UID: &str = "1.2.826.0.1.3680043.10.1066.4242.2";

/// A phantom case whose manifest carries the source CT's identifiers.
fn case_with_study(seed: u64) -> Parts {
    let mut parts = phantom_case(seed);
    let mut m: Value = serde_json::from_slice(&parts[0].1).unwrap();
    m["study"] = json!({
        "study_instance_uid": STUDY_UID,
        "frame_of_reference_uid": FRAME_UID,
        "patient_id": "BONESET-TEST-7",
        "patient_name": "Test^Patient",
        "accession_number": "ACC42",
        "study_date": "2026-12-01",
    });
    parts[0].1 = serde_json::to_vec(&m).unwrap();
    parts
}

fn endpoints_file(dir: &Path, url: &str, password: &str) -> String {
    let p = dir.join("dicomweb.json");
    std::fs::write(
        &p,
        serde_json::to_vec(&json!({"endpoints": [{
            "tenant": "dev", "stow_url": url,
            "basic": {"username": USER, "password": password}
        }]}))
        .unwrap(),
    )
    .unwrap();
    p.display().to_string()
}

fn server_env(
    file: &str,
    backoff_ms: &str,
    attempts: &str,
    timeout_s: &str,
) -> Vec<(String, String)> {
    vec![
        ("BONESET_DICOMWEB_FILE".into(), file.into()),
        ("BONESET_DICOMWEB_ALLOW_PRIVATE".into(), "true".into()),
        ("BONESET_DICOMWEB_BACKOFF_MS".into(), backoff_ms.into()),
        ("BONESET_DICOMWEB_MAX_ATTEMPTS".into(), attempts.into()),
        ("BONESET_DICOMWEB_TIMEOUT_SECONDS".into(), timeout_s.into()),
    ]
}

fn as_env(v: &[(String, String)]) -> Vec<(&str, &str)> {
    v.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect()
}

async fn run_job(c: &reqwest::Client, s: &Server, parts: &Parts, body: Value) -> (String, Value) {
    run_job_as(c, s, None, parts, body).await
}

/// Upload the case and run a job of it with `key` (`None`: no authentication) to success.
async fn run_job_as(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    parts: &Parts,
    body: Value,
) -> (String, Value) {
    let case = upload_ok(c, s, key, parts).await;
    let mut body = body;
    body["case_id"] = json!(case);
    let r = create_job(c, s, key, &body, None).await;
    assert_eq!(r.status(), 202);
    let j: Value = r.json().await.unwrap();
    let id = j["id"].as_str().unwrap().to_string();
    let done = wait_job(c, s, key, &id, Duration::from_secs(600), terminal).await;
    assert_eq!(done["status"], "succeeded", "{done}");
    (id, j)
}

async fn wait_delivery(
    c: &reqwest::Client,
    s: &Server,
    id: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    wait_delivery_as(c, s, None, id, pred).await
}

/// Poll the job (with `key`) until its `dicom_delivery` satisfies `pred`; returns it.
async fn wait_delivery_as(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    id: &str,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let j = wait_job(c, s, key, id, Duration::from_secs(300), |j| {
        pred(&j["dicom_delivery"])
    })
    .await;
    j["dicom_delivery"].clone()
}

/// The value bytes of a top-level element of a DICOM file.
fn element(bytes: &[u8], tag: dicom_core::Tag) -> Vec<u8> {
    let obj = dicom_object::from_reader(std::io::Cursor::new(&bytes[128..])).unwrap();
    obj.element(tag).unwrap().to_bytes().unwrap().to_vec()
}

fn element_str(bytes: &[u8], tag: dicom_core::Tag) -> String {
    let obj = dicom_object::from_reader(std::io::Cursor::new(&bytes[128..])).unwrap();
    obj.element(tag)
        .unwrap()
        .to_str()
        .unwrap()
        .trim()
        .to_string()
}

/// Triangles of a binary STL.
fn stl_triangles(stl: &[u8]) -> Vec<[[f32; 3]; 3]> {
    let n = u32::from_le_bytes(stl[80..84].try_into().unwrap()) as usize;
    assert_eq!(stl.len(), 84 + 50 * n, "binary STL size");
    (0..n)
        .map(|i| {
            let rec = &stl[84 + 50 * i..84 + 50 * (i + 1)];
            let f = |k: usize| f32::from_le_bytes(rec[12 + 4 * k..16 + 4 * k].try_into().unwrap());
            [[f(0), f(1), f(2)], [f(3), f(4), f(5)], [f(6), f(7), f(8)]]
        })
        .collect()
}

/// The largest distance (mm) between the STL's corners and the fragment's uploaded mesh
/// moved by `t`, triangle by triangle.
fn stl_deviation(stl: &[u8], mesh_name: &str, mesh_bytes: &[u8], t: &[[f64; 4]; 4]) -> f64 {
    let mesh =
        boneset_io::read_mesh(mesh_name, mesh_bytes, &boneset_io::Limits::default()).unwrap();
    let tris = stl_triangles(stl);
    assert_eq!(
        tris.len(),
        mesh.triangles.len(),
        "one STL facet per triangle"
    );
    let mut worst = 0f64;
    for (got, idx) in tris.iter().zip(&mesh.triangles) {
        for (g, &i) in got.iter().zip(idx) {
            let p = mesh.vertices[i as usize];
            for r in 0..3 {
                let want = t[r][0] * p.x + t[r][1] * p.y + t[r][2] * p.z + t[r][3];
                worst = worst.max((f64::from(g[r]) - want).abs());
            }
        }
    }
    worst
}

/// dciodvfy on each file: no errors; returns the warnings seen.
fn validate_all(dir: &Path, files: &[(String, Vec<u8>)]) -> Vec<String> {
    let mut warnings = Vec::new();
    for (name, bytes) in files {
        let p = dir.join(format!("{name}.dcm"));
        std::fs::write(&p, bytes).unwrap();
        if let Some((errors, w)) = dciodvfy(&p) {
            assert!(errors.is_empty(), "dciodvfy on {name}: {errors:#?}");
            warnings.extend(w);
        }
    }
    warnings
}

/// Split a `multipart/related` body into its parts' bodies.
fn multipart_parts(content_type: &str, body: &[u8]) -> Vec<Vec<u8>> {
    let boundary = content_type
        .split(';')
        .find_map(|p| p.trim().strip_prefix("boundary="))
        .unwrap()
        .trim_matches('"')
        .to_string();
    let delim = format!("--{boundary}");
    let mut out = Vec::new();
    let mut rest = body;
    loop {
        let start = rest
            .windows(delim.len())
            .position(|w| w == delim.as_bytes())
            .unwrap();
        rest = &rest[start + delim.len()..];
        if rest.starts_with(b"--") {
            break;
        }
        let head_end = rest.windows(4).position(|w| w == b"\r\n\r\n").unwrap();
        let head = String::from_utf8_lossy(&rest[..head_end]).to_ascii_lowercase();
        assert!(head.contains("content-type: application/dicom"), "{head}");
        rest = &rest[head_end + 4..];
        let end = rest
            .windows(delim.len() + 2)
            .position(|w| w == format!("\r\n{delim}").as_bytes())
            .unwrap();
        out.push(rest[..end].to_vec());
        rest = &rest[end + 2..];
    }
    out
}

#[tokio::test]
async fn round_trip_into_orthanc() {
    let Some(pacs) = Orthanc::start() else { return };
    let c = client();
    let file = endpoints_file(pacs.dir(), &pacs.stow_url(), PASSWORD);
    let env = server_env(&file, "200", "5", "60");
    let s = Server::start(&[], &as_env(&env));
    let parts = case_with_study(5);
    let meshes: BTreeMap<String, Vec<u8>> = parts[1..].iter().cloned().collect();
    let manifest: Value = serde_json::from_slice(&parts[0].1).unwrap();
    let mesh_of = |frag: &str| -> String {
        manifest["fragments"]
            .as_array()
            .unwrap()
            .iter()
            .find(|f| f["id"] == frag)
            .unwrap()["mesh"]
            .as_str()
            .unwrap()
            .to_string()
    };
    let (id, created) = run_job(&c, &s, &parts, json!({})).await;
    assert_eq!(created["dicom_delivery"]["state"], "pending", "{created}");
    let d = wait_delivery(&c, &s, &id, |d| d["state"] != "pending").await;
    assert_eq!(d["state"], "delivered", "{d}");
    assert_eq!(d["study_instance_uid"], STUDY_UID);
    let (_, result) = get_json(&c, &s, None, &format!("/v1/jobs/{id}/result")).await;
    let best = &result["solutions"][0];
    let transforms: BTreeMap<String, [[f64; 4]; 4]> =
        serde_json::from_value(best["transforms"].clone()).unwrap();
    let uids: Vec<String> = serde_json::from_value(d["sop_instance_uids"].clone()).unwrap();
    assert_eq!(uids.len(), transforms.len(), "one instance per fragment");

    // Read it back from the archive: the source study, one new series, every instance.
    let studies = pacs.lookup(&c, STUDY_UID).await;
    assert_eq!(studies.len(), 1, "{studies:?}");
    assert_eq!(studies[0]["Type"], "Study");
    let study = pacs
        .json(
            &c,
            &format!("/studies/{}", studies[0]["ID"].as_str().unwrap()),
        )
        .await;
    assert_eq!(study["PatientMainDicomTags"]["PatientID"], "BONESET-TEST-7");
    assert_eq!(study["PatientMainDicomTags"]["PatientName"], "Test^Patient");
    assert_eq!(study["MainDicomTags"]["AccessionNumber"], "ACC42");
    assert_eq!(study["MainDicomTags"]["StudyDate"], "20261201");
    let series = study["Series"].as_array().unwrap();
    assert_eq!(series.len(), 1);
    let se = pacs
        .json(&c, &format!("/series/{}", series[0].as_str().unwrap()))
        .await;
    assert_eq!(
        se["MainDicomTags"]["SeriesInstanceUID"],
        d["series_instance_uid"]
    );
    assert_eq!(se["MainDicomTags"]["Modality"], "M3D");
    let desc = se["MainDicomTags"]["SeriesDescription"].as_str().unwrap();
    assert!(desc.starts_with("boneset rank 1 frem "), "{desc}");
    let instances = se["Instances"].as_array().unwrap();
    assert_eq!(instances.len(), transforms.len());
    let mut files = Vec::new();
    for inst in instances {
        let r = pacs
            .get(&c, &format!("/instances/{}/file", inst.as_str().unwrap()))
            .await;
        assert_eq!(r.status(), 200);
        let bytes = r.bytes().await.unwrap().to_vec();
        let sop = element_str(&bytes, dicom_dictionary_std::tags::SOP_INSTANCE_UID);
        assert!(uids.contains(&sop), "{sop} was reported stored");
        assert_eq!(
            element_str(&bytes, dicom_dictionary_std::tags::SOP_CLASS_UID),
            "1.2.840.10008.5.1.4.1.1.104.3"
        );
        assert_eq!(
            element_str(&bytes, dicom_dictionary_std::tags::FRAME_OF_REFERENCE_UID),
            FRAME_UID
        );
        let title = element_str(&bytes, dicom_dictionary_std::tags::DOCUMENT_TITLE);
        let frag = transforms
            .keys()
            .find(|f| title.starts_with(&format!("Fragment {f} ")))
            .unwrap_or_else(|| panic!("which fragment is `{title}`?"))
            .clone();
        let stl = element(&bytes, dicom_dictionary_std::tags::ENCAPSULATED_DOCUMENT);
        let mesh = mesh_of(&frag);
        let dev = stl_deviation(&stl, &mesh, &meshes[&mesh], &transforms[&frag]);
        // f32 coordinates of points within a few hundred mm: about 1e-5 mm.
        assert!(
            dev < 1e-3,
            "fragment {frag}: the STL is {dev} mm off the moved mesh"
        );
        files.push((format!("pacs-{frag}"), bytes));
    }

    // The same series from the API, as multipart/related and as zip: the same instances.
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/solutions/1/dicom")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let ct = r.headers()["content-type"].to_str().unwrap().to_string();
    assert!(
        ct.starts_with("multipart/related; type=\"application/dicom\""),
        "{ct}"
    );
    let body = r.bytes().await.unwrap();
    let api_parts = multipart_parts(&ct, &body);
    assert_eq!(api_parts.len(), uids.len());
    for (i, p) in api_parts.iter().enumerate() {
        let sop = element_str(p, dicom_dictionary_std::tags::SOP_INSTANCE_UID);
        assert!(
            uids.contains(&sop),
            "the API serves the instances that were stored"
        );
        files.push((format!("api-{i}"), p.clone()));
    }
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/solutions/1/dicom")))
        .header("Accept", "application/zip")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    assert_eq!(r.headers()["content-type"], "application/zip");
    let zip_bytes = r.bytes().await.unwrap().to_vec();
    let mut z = zip::ZipArchive::new(std::io::Cursor::new(zip_bytes)).unwrap();
    assert_eq!(z.len(), uids.len());
    for i in 0..z.len() {
        use std::io::Read;
        let mut f = z.by_index(i).unwrap();
        let mut b = Vec::new();
        f.read_to_end(&mut b).unwrap();
        assert!(b[128..132] == *b"DICM");
    }
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/solutions/1/dicom")))
        .header("Accept", "text/html")
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 406);

    // A second rank, and a case without study context: a new study, no patient data.
    let (id2, created2) = run_job(&c, &s, &phantom_case(6), json!({"dicom_push": false})).await;
    assert!(
        created2.get("dicom_delivery").is_none(),
        "opted out: {created2}"
    );
    let r = c
        .get(s.url(&format!("/v1/jobs/{id2}/solutions/1/dicom")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    let ct = r.headers()["content-type"].to_str().unwrap().to_string();
    let body = r.bytes().await.unwrap();
    for (i, p) in multipart_parts(&ct, &body).into_iter().enumerate() {
        let study = element_str(&p, dicom_dictionary_std::tags::STUDY_INSTANCE_UID);
        assert!(study.starts_with("2.25.") && study != STUDY_UID);
        assert_eq!(element_str(&p, dicom_dictionary_std::tags::PATIENT_ID), "");
        files.push((format!("nocontext-{i}"), p));
    }
    let (_, j2) = get_json(&c, &s, None, &format!("/v1/jobs/{id2}")).await;
    assert!(j2.get("dicom_delivery").is_none());
    tokio::time::sleep(Duration::from_millis(500)).await;
    assert_eq!(
        pacs.instance_count(&c).await,
        uids.len(),
        "the opted-out job stored nothing"
    );

    let warnings = validate_all(pacs.dir(), &files);
    eprintln!(
        "dciodvfy: {} instances, 0 errors, {} warnings{}",
        files.len(),
        warnings.len(),
        warnings
            .iter()
            .collect::<std::collections::BTreeSet<_>>()
            .iter()
            .map(|w| format!("\n  {w}"))
            .collect::<String>()
    );
    assert!(!s.log_text().contains(PASSWORD), "credentials never logged");
    assert!(!s.log_text().contains("Test^Patient") && !s.log_text().contains("BONESET-TEST-7"));
}

#[tokio::test]
async fn archive_down_across_a_restart_then_up() {
    let Some(mut pacs) = Orthanc::start() else {
        return;
    };
    pacs.stop();
    let c = client();
    let file = endpoints_file(pacs.dir(), &pacs.stow_url(), PASSWORD);
    let env = server_env(&file, "300", "1000", "30");
    let mut s = Server::start(&[], &as_env(&env));
    let (id, _) = run_job(&c, &s, &case_with_study(7), json!({})).await;
    let d = wait_delivery(&c, &s, &id, |d| d["attempts"].as_i64() >= Some(2)).await;
    assert_eq!(d["state"], "pending", "{d}");
    assert!(
        d["answer"]
            .as_str()
            .unwrap()
            .contains("refused the connection"),
        "{d}"
    );
    assert!(d["next_attempt_at"].is_string(), "{d}");
    // The service dies while the archive is down; the push is in the store.
    s.kill9();
    pacs.restart();
    s.spawn(&[], &as_env(&env));
    let d = wait_delivery(&c, &s, &id, |d| d["state"] != "pending").await;
    assert_eq!(d["state"], "delivered", "{d}");
    let n = d["sop_instance_uids"].as_array().unwrap().len();
    assert_eq!(pacs.instance_count(&c).await, n, "every instance, once");
}

/// What the proxy in front of the archive does to the next requests.
#[derive(Clone)]
struct Proxy {
    target: String,
    /// Per request number (0-based): `Some(status)` answers that instead of forwarding,
    /// `None` forwards; past the end: forward.
    plan: Arc<Mutex<Vec<Step>>>,
    seen: Arc<AtomicUsize>,
}

#[derive(Clone, Copy)]
enum Step {
    Fail500,
    /// Forward, but only after this long (longer than the client waits).
    Slow(Duration),
    Forward,
}

async fn proxy_handler(
    State(p): State<Proxy>,
    method: Method,
    uri: Uri,
    headers: HeaderMap,
    body: Bytes,
) -> Response {
    let n = p.seen.fetch_add(1, Ordering::SeqCst);
    let step = p
        .plan
        .lock()
        .unwrap()
        .get(n)
        .copied()
        .unwrap_or(Step::Forward);
    match step {
        Step::Fail500 => {
            return (StatusCode::INTERNAL_SERVER_ERROR, "archive storage is full").into_response()
        }
        Step::Slow(d) => tokio::time::sleep(d).await,
        Step::Forward => {}
    }
    let mut req = reqwest::Client::new().request(method, format!("{}{}", p.target, uri));
    for (k, v) in &headers {
        if k != "host" && k != "content-length" {
            req = req.header(k, v);
        }
    }
    let r = req.body(body).send().await.unwrap();
    let status = StatusCode::from_u16(r.status().as_u16()).unwrap();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let b = r.bytes().await.unwrap();
    (status, [("content-type", ct)], b).into_response()
}

async fn start_proxy(target: &str, plan: Vec<Step>) -> (String, Arc<AtomicUsize>) {
    let p = Proxy {
        target: target.to_string(),
        plan: Arc::new(Mutex::new(plan)),
        seen: Arc::new(AtomicUsize::new(0)),
    };
    let seen = p.seen.clone();
    let app = axum::Router::new()
        .fallback(proxy_handler)
        .layer(axum::extract::DefaultBodyLimit::disable())
        .with_state(p);
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    (format!("http://{addr}"), seen)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn archive_answers_500_then_is_slow_then_stores_once() {
    let Some(pacs) = Orthanc::start() else { return };
    let c = client();
    let (proxy, seen) = start_proxy(
        &pacs.base,
        vec![
            Step::Fail500,
            Step::Fail500,
            Step::Slow(Duration::from_secs(6)),
            Step::Forward,
        ],
    )
    .await;
    let file = endpoints_file(pacs.dir(), &format!("{proxy}/dicom-web/studies"), PASSWORD);
    let env = server_env(&file, "300", "10", "2");
    let s = Server::start(&[], &as_env(&env));
    let (id, _) = run_job(&c, &s, &case_with_study(8), json!({})).await;
    let d = wait_delivery(&c, &s, &id, |d| d["attempts"].as_i64() >= Some(1)).await;
    if d["state"] == "pending" {
        let a = d["answer"].as_str().unwrap_or("");
        assert!(
            a.contains("HTTP 500") && a.contains("archive storage is full"),
            "the archive's answer: {d}"
        );
    }
    let d = wait_delivery(&c, &s, &id, |d| d["state"] != "pending").await;
    assert_eq!(d["state"], "delivered", "{d}");
    assert_eq!(d["attempts"], 4, "500, 500, timeout, stored: {d}");
    assert_eq!(seen.load(Ordering::SeqCst), 4);
    // The slow request reached the archive after the client gave up, and the retry sent
    // the same instances: stored once, not twice.
    tokio::time::sleep(Duration::from_secs(5)).await;
    let n = d["sop_instance_uids"].as_array().unwrap().len();
    assert_eq!(pacs.instance_count(&c).await, n, "no duplicates");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn archive_that_keeps_failing_is_given_up_and_nothing_is_lost() {
    let Some(pacs) = Orthanc::start() else { return };
    let c = client();
    let (proxy, seen) = start_proxy(&pacs.base, vec![Step::Fail500; 100]).await;
    let file = endpoints_file(pacs.dir(), &format!("{proxy}/dicom-web/studies"), PASSWORD);
    let env = server_env(&file, "100", "3", "10");
    let s = Server::start(&[], &as_env(&env));
    let (id, _) = run_job(&c, &s, &case_with_study(9), json!({})).await;
    let d = wait_delivery(&c, &s, &id, |d| d["state"] != "pending").await;
    assert_eq!(d["state"], "failed", "{d}");
    assert_eq!(d["attempts"], 3);
    let a = d["answer"].as_str().unwrap();
    assert!(
        a.contains("HTTP 500")
            && a.contains("archive storage is full")
            && a.contains("after 3 attempts"),
        "{a}"
    );
    assert_eq!(seen.load(Ordering::SeqCst), 3);
    // The job and its export are intact.
    let r = c
        .get(s.url(&format!("/v1/jobs/{id}/solutions/1/dicom")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);

    // Wrong credentials: the archive says 401 and retrying the same request cannot help.
    let file = endpoints_file(pacs.dir(), &pacs.stow_url(), "wrong-password");
    let env = server_env(&file, "100", "3", "10");
    let s2 = Server::start(&[], &as_env(&env));
    let (id, _) = run_job(&c, &s2, &case_with_study(9), json!({})).await;
    let d = wait_delivery(&c, &s2, &id, |d| d["state"] != "pending").await;
    assert_eq!(
        (d["state"].as_str(), d["attempts"].as_i64()),
        (Some("failed"), Some(1)),
        "{d}"
    );
    assert!(d["answer"].as_str().unwrap().contains("401"), "{d}");
    assert_eq!(pacs.instance_count(&c).await, 0);
}

/// `POST /v1/jobs/{id}/dicom-push` with `key`.
async fn push_again(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    id: &str,
) -> reqwest::Response {
    let mut req = c.post(s.url(&format!("/v1/jobs/{id}/dicom-push")));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    req.send().await.unwrap()
}

/// The audit lines of the server's log for `POST .../dicom-push` of job `id` whose outcome
/// is `outcome`.
fn push_audits(s: &Server, id: &str, outcome: &str) -> usize {
    s.log_text()
        .lines()
        .filter_map(|l| serde_json::from_str::<Value>(l).ok())
        .filter(|v| {
            v["target"] == "audit"
                && v["fields"]["action"] == "dicom.push"
                && v["fields"]["job_id"] == id
                && v["fields"]["outcome"] == outcome
        })
        .count()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failed_push_is_sent_again_on_request_once() {
    let Some(pacs) = Orthanc::start() else { return };
    let c = client();
    const DEV: &str = "key-of-the-dev-tenant-0123456789";
    const OTHER: &str = "key-of-another-tenant-0123456789";
    let keys = format!("dev:{},other:{}", key_hash(DEV), key_hash(OTHER));
    // Every STOW-RS request goes through the counting proxy: the first (wrong password) is
    // forwarded and refused, the second (the push sent again) is held for 3 s, so that a
    // request arriving meanwhile finds the push under way.
    let (proxy, seen) = start_proxy(
        &pacs.base,
        vec![
            Step::Forward,
            Step::Slow(Duration::from_secs(3)),
            Step::Forward,
        ],
    )
    .await;
    let stow = format!("{proxy}/dicom-web/studies");
    let file = endpoints_file(pacs.dir(), &stow, "wrong-password");
    let mut env = server_env(&file, "100", "3", "10");
    env.push(("BONESET_API_KEYS".into(), keys));
    let mut s = Server::start(&[], &as_env(&env));

    // Wrong credentials: the archive says 401 and the push fails for good, at once.
    let (id, _) = run_job_as(&c, &s, Some(DEV), &case_with_study(10), json!({})).await;
    let failed = wait_delivery_as(&c, &s, Some(DEV), &id, |d| d["state"] != "pending").await;
    assert_eq!(
        (failed["state"].as_str(), failed["attempts"].as_i64()),
        (Some("failed"), Some(1)),
        "{failed}"
    );
    assert!(
        failed["answer"].as_str().unwrap().contains("401"),
        "{failed}"
    );
    assert_eq!(seen.load(Ordering::SeqCst), 1);
    // A job that opted out, and another tenant's job (a tenant without an archive).
    let (bare, _) = run_job_as(
        &c,
        &s,
        Some(DEV),
        &case_with_study(11),
        json!({"dicom_push": false}),
    )
    .await;
    let (theirs, _) = run_job_as(&c, &s, Some(OTHER), &phantom_case(12), json!({})).await;

    // The operator fixes the secret; the endpoints file is read at start. No worker runs
    // jobs in the new process, so a job queued there stays queued.
    std::fs::write(
        &file,
        std::fs::read_to_string(&file)
            .unwrap()
            .replace("wrong-password", PASSWORD),
    )
    .unwrap();
    assert!(s.terminate(Duration::from_secs(30)), "clean shutdown");
    s.spawn(&["--concurrent-jobs", "0"], &as_env(&env));
    assert_eq!(
        wait_delivery_as(&c, &s, Some(DEV), &id, |_| true).await,
        failed,
        "a failed push stays failed across a restart"
    );

    // Refusals first: no key, another tenant's job, an unknown job, a tenant without archive.
    problem(push_again(&c, &s, None, &id).await, 401).await;
    let p = problem(push_again(&c, &s, Some(OTHER), &id).await, 404).await;
    assert_eq!(p["type"], "urn:boneset:problem:not-found", "{p}");
    problem(
        push_again(&c, &s, Some(DEV), "job_0123456789abcdef0123456789abcdef").await,
        404,
    )
    .await;
    let p = problem(push_again(&c, &s, Some(OTHER), &theirs).await, 422).await;
    assert_eq!(
        p["type"], "urn:boneset:problem:dicomweb-not-configured",
        "{p}"
    );
    assert!(
        p["detail"]
            .as_str()
            .unwrap()
            .contains("BONESET_DICOMWEB_FILE"),
        "{p}"
    );
    let (_, j) = get_json(&c, &s, Some(OTHER), &format!("/v1/jobs/{theirs}")).await;
    assert!(j.get("dicom_delivery").is_none(), "nothing made: {j}");
    assert_eq!(
        wait_delivery_as(&c, &s, Some(DEV), &id, |_| true).await,
        failed,
        "the refusals changed nothing"
    );
    assert_eq!(seen.load(Ordering::SeqCst), 1);

    // Sent again: pending with no attempts, the old answer kept until the next attempt.
    let r = push_again(&c, &s, Some(DEV), &id).await;
    assert_eq!(r.status(), 202);
    assert_eq!(r.headers()["location"], format!("/v1/jobs/{id}"));
    assert!(r.headers().contains_key("retry-after"));
    let queued: Value = r.json().await.unwrap();
    assert_eq!(
        (queued["state"].as_str(), queued["attempts"].as_i64()),
        (Some("pending"), Some(0)),
        "{queued}"
    );
    assert_eq!(queued["answer"], failed["answer"], "{queued}");
    assert_eq!(queued["last_attempt_at"], failed["last_attempt_at"]);
    // While it is under way (held by the proxy): 202, unchanged, nothing reset again.
    let r = push_again(&c, &s, Some(DEV), &id).await;
    assert_eq!(r.status(), 202);
    assert_eq!(r.json::<Value>().await.unwrap(), queued, "unchanged");
    let delivered = wait_delivery_as(&c, &s, Some(DEV), &id, |d| d["state"] != "pending").await;
    assert_eq!(
        (delivered["state"].as_str(), delivered["attempts"].as_i64()),
        (Some("delivered"), Some(1)),
        "{delivered}"
    );
    assert_eq!(delivered["study_instance_uid"], STUDY_UID);
    let n = delivered["sop_instance_uids"].as_array().unwrap().len();
    assert!(n > 0, "{delivered}");
    assert_eq!(seen.load(Ordering::SeqCst), 2, "sent again once");
    assert_eq!(pacs.instance_count(&c).await, n, "every instance, once");
    let se = pacs
        .lookup(&c, delivered["series_instance_uid"].as_str().unwrap())
        .await;
    assert_eq!(se.len(), 1, "{se:?}");
    assert_eq!(se[0]["Type"], "Series");

    // Delivered: 200 with the same state, nothing sent.
    let r = push_again(&c, &s, Some(DEV), &id).await;
    assert_eq!(r.status(), 200);
    assert_eq!(r.json::<Value>().await.unwrap(), delivered);
    tokio::time::sleep(Duration::from_secs(2)).await;
    assert_eq!(seen.load(Ordering::SeqCst), 2, "nothing sent twice");
    assert_eq!(
        wait_delivery_as(&c, &s, Some(DEV), &id, |_| true).await,
        delivered
    );
    assert_eq!(push_audits(&s, &id, "requeued"), 1);
    assert_eq!(push_audits(&s, &id, "already_pending"), 1);
    assert_eq!(push_audits(&s, &id, "already_delivered"), 1);

    // After the fact: the opted-out job gets its push.
    let (_, j) = get_json(&c, &s, Some(DEV), &format!("/v1/jobs/{bare}")).await;
    assert!(j.get("dicom_delivery").is_none(), "opted out: {j}");
    let r = push_again(&c, &s, Some(DEV), &bare).await;
    assert_eq!(r.status(), 202);
    let made: Value = r.json().await.unwrap();
    assert_eq!(made, json!({"state": "pending", "attempts": 0}));
    let d = wait_delivery_as(&c, &s, Some(DEV), &bare, |d| d["state"] != "pending").await;
    assert_eq!(
        (d["state"].as_str(), d["attempts"].as_i64()),
        (Some("delivered"), Some(1)),
        "{d}"
    );
    let m = d["sop_instance_uids"].as_array().unwrap().len();
    assert_eq!(seen.load(Ordering::SeqCst), 3);
    assert_eq!(pacs.instance_count(&c).await, n + m);
    assert_eq!(push_audits(&s, &bare, "created"), 1);

    // Only a succeeded job has a solution to push: 409 while queued, and once canceled.
    let case = upload_ok(&c, &s, Some(DEV), &phantom_case(13)).await;
    let r = create_job(&c, &s, Some(DEV), &json!({"case_id": case}), None).await;
    assert_eq!(r.status(), 202);
    let q: Value = r.json().await.unwrap();
    let q = q["id"].as_str().unwrap().to_string();
    let r = push_again(&c, &s, Some(DEV), &q).await;
    assert!(r.headers().contains_key("retry-after"));
    let p = problem(r, 409).await;
    assert_eq!(p["type"], "urn:boneset:problem:job-not-finished", "{p}");
    let r = c
        .post(s.url(&format!("/v1/jobs/{q}/cancel")))
        .bearer_auth(DEV)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 202);
    let p = problem(push_again(&c, &s, Some(DEV), &q).await, 409).await;
    assert_eq!(p["type"], "urn:boneset:problem:job-has-no-result", "{p}");
    let (_, j) = get_json(&c, &s, Some(DEV), &format!("/v1/jobs/{q}")).await;
    assert_eq!(j["dicom_delivery"]["state"], "skipped", "{j}");
    assert_eq!(seen.load(Ordering::SeqCst), 3);
    assert!(!s.log_text().contains(PASSWORD), "credentials never logged");
}
