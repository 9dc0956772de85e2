//! Cases pulled from the archive: `POST /v1/cases` with `{"dicomweb": {"study_instance_uid",
//! "series_instance_uid"}}` retrieves the SEG by WADO-RS from the tenant's archive (the
//! STOW-RS push's endpoint) and makes the case, against the real Orthanc the DICOM tests
//! start (tests/common/orthanc.rs). The CT series and the SEG come from
//! tests/support/make_segs.py (pydicom, highdicom) and are stored in Orthanc through its REST
//! API. Checked: the case is the one a direct upload of the same SEG gives (same fragments,
//! byte-identical surfaces), the refusals (the CT's series, an unknown series, a tenant
//! without an archive, bad UIDs, the archive down), and a retrieval cut off by `kill -9` of
//! the service leaves no case and no blob behind, the request repeated after the restart
//! making it. Without Orthanc or the fixture libraries: SKIPPED (a failure with
//! BONESET_REQUIRE_ORTHANC=1 or BONESET_REQUIRE_TOOLS=1).

mod common;
#[path = "common/orthanc.rs"]
mod orthanc;

use axum::extract::State;
use axum::http::{HeaderMap, Uri};
use axum::response::{IntoResponse, Response};
use common::*;
use orthanc::{Orthanc, PASSWORD, USER};
use serde_json::{json, Value};
use std::path::Path;
use std::time::Duration;

fn endpoints_file(dir: &Path, stow_url: &str) -> String {
    let p = dir.join("dicomweb.json");
    std::fs::write(
        &p,
        serde_json::to_vec(&json!({"endpoints": [{
            "tenant": "dev", "stow_url": stow_url,
            "basic": {"username": USER, "password": PASSWORD}
        }]}))
        .unwrap(),
    )
    .unwrap();
    p.display().to_string()
}

fn env(file: &str) -> Vec<(&str, &str)> {
    vec![
        ("BONESET_DICOMWEB_FILE", file),
        ("BONESET_DICOMWEB_ALLOW_PRIVATE", "true"),
        ("BONESET_DICOMWEB_TIMEOUT_SECONDS", "30"),
    ]
}

/// Store a DICOM file in Orthanc through its REST API.
async fn store(c: &reqwest::Client, pacs: &Orthanc, bytes: Vec<u8>) {
    let r = c
        .post(format!("{}/instances", pacs.base))
        .basic_auth(USER, Some(PASSWORD))
        .body(bytes)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
}

/// The CT series and the binary SEG in the archive; (fixtures' dir, expected.json).
async fn archive_with_seg(
    c: &reqwest::Client,
    pacs: &Orthanc,
) -> Option<(std::path::PathBuf, Value)> {
    let (dir, e) = python_fixtures("make_segs.py")?;
    for f in std::fs::read_dir(dir.join("ct")).unwrap() {
        store(c, pacs, std::fs::read(f.unwrap().path()).unwrap()).await;
    }
    store(c, pacs, std::fs::read(dir.join("binary.dcm")).unwrap()).await;
    Some((dir, e))
}

async fn post_uids(
    c: &reqwest::Client,
    s: &Server,
    study: &str,
    series: &str,
    labels: Option<Value>,
) -> reqwest::Response {
    let mut body =
        json!({"dicomweb": {"study_instance_uid": study, "series_instance_uid": series}});
    if let Some(l) = labels {
        body["labels"] = l;
    }
    c.post(s.url("/v1/cases")).json(&body).send().await.unwrap()
}

async fn stl(c: &reqwest::Client, s: &Server, case: &str, fragment: &str) -> Vec<u8> {
    let r = c
        .get(s.url(&format!("/v1/cases/{case}/fragments/{fragment}/mesh.stl")))
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200);
    r.bytes().await.unwrap().to_vec()
}

/// The Series Instance UID of the CT (any file of the series).
fn ct_series_uid(dir: &Path) -> String {
    let bytes = std::fs::read(dir.join("ct/ct00.dcm")).unwrap();
    let obj = dicom_object::from_reader(std::io::Cursor::new(&bytes[128..])).unwrap();
    obj.element(dicom_dictionary_std::tags::SERIES_INSTANCE_UID)
        .unwrap()
        .to_str()
        .unwrap()
        .trim_end_matches('\0')
        .to_string()
}

#[tokio::test]
async fn a_seg_pulled_from_the_archive_is_the_uploaded_case() {
    let Some(mut pacs) = Orthanc::start() else {
        return;
    };
    let c = client();
    let Some((dir, e)) = archive_with_seg(&c, &pacs).await else {
        return;
    };
    let file = endpoints_file(pacs.dir(), &pacs.stow_url());
    let s = Server::start(&[], &env(&file));
    let study = e["study"]["study_instance_uid"].as_str().unwrap();
    let series = e["series_instance_uid"].as_str().unwrap();

    let started = std::time::Instant::now();
    let r = post_uids(&c, &s, study, series, Some(json!({"source": "pacs"}))).await;
    let status = r.status();
    let doc: Value = r.json().await.unwrap();
    assert_eq!(status, 201, "{doc}");
    eprintln!(
        "case pulled from Orthanc by WADO-RS in {} ms",
        started.elapsed().as_millis()
    );
    assert_eq!(
        doc["fragments"],
        json!(["Humerus_shaft", "Humeral_head_fragment"]),
        "{doc}"
    );
    assert_eq!(doc["labels"], json!({"source": "pacs"}));
    assert_eq!(doc["files"][0]["name"], "segmentation.dcm", "{doc}");
    let pulled = doc["id"].as_str().unwrap().to_string();

    // The same SEG uploaded as a file: the same surfaces, byte for byte.
    let parts: Parts = vec![(
        "segmentation.dcm".into(),
        std::fs::read(dir.join("binary.dcm")).unwrap(),
    )];
    let uploaded = upload_ok(&c, &s, None, &parts).await;
    for f in ["Humerus_shaft", "Humeral_head_fragment"] {
        let a = stl(&c, &s, &pulled, f).await;
        let b = stl(&c, &s, &uploaded, f).await;
        assert!(
            a == b,
            "fragment {f}: the pulled surface differs from the uploaded one"
        );
    }

    // The CT's series holds no SEG; an unknown series; bad UIDs; unknown members.
    let p = problem(
        post_uids(&c, &s, study, &ct_series_uid(&dir), None).await,
        422,
    )
    .await;
    assert_eq!(p["fault"], "no_segmentation", "{p}");
    assert!(
        p["detail"].as_str().unwrap().contains("24 instances"),
        "{p}"
    );
    let p = problem(post_uids(&c, &s, study, "1.2.3.4.5.6", None).await, 404).await;
    assert!(p["detail"].as_str().unwrap().contains("1.2.3.4.5.6"), "{p}");
    let p = problem(post_uids(&c, &s, "1.02.3", series, None).await, 422).await;
    assert_eq!(p["field"], "dicomweb.study_instance_uid", "{p}");
    let r = c
        .post(s.url("/v1/cases"))
        .json(&json!({"dicomweb": {"study_instance_uid": study}}))
        .send()
        .await
        .unwrap();
    problem(r, 422).await;

    // The archive down: a clear 502, nothing stored; up again: the case.
    let (_, before) = get_json(&c, &s, None, "/v1/cases").await;
    pacs.stop();
    let p = problem(post_uids(&c, &s, study, series, None).await, 502).await;
    assert_eq!(p["type"], "urn:boneset:problem:archive-unavailable", "{p}");
    let (_, after) = get_json(&c, &s, None, "/v1/cases").await;
    assert_eq!(before["items"], after["items"]);
    pacs.restart();
    let r = post_uids(&c, &s, study, series, None).await;
    assert_eq!(r.status(), 201);

    // A tenant without an archive.
    let bare = Server::start(&[], &[]);
    let p = problem(post_uids(&c, &bare, study, series, None).await, 422).await;
    assert_eq!(p["type"], "urn:boneset:problem:no-archive", "{p}");
}

/// A proxy in front of the archive that holds every answer back for `delay`.
async fn slow_proxy(target: String, delay: Duration) -> String {
    async fn handler(
        State((target, delay)): State<(String, Duration)>,
        uri: Uri,
        headers: HeaderMap,
    ) -> Response {
        tokio::time::sleep(delay).await;
        let mut req = reqwest::Client::new().get(format!("{target}{uri}"));
        for (k, v) in &headers {
            if k != "host" {
                req = req.header(k, v);
            }
        }
        let r = req.send().await.unwrap();
        let status = axum::http::StatusCode::from_u16(r.status().as_u16()).unwrap();
        let ct = r.headers()["content-type"].to_str().unwrap().to_string();
        (status, [("content-type", ct)], r.bytes().await.unwrap()).into_response()
    }
    let app = axum::Router::new()
        .fallback(handler)
        .with_state((target, delay));
    let l = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = l.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(l, app).await.unwrap() });
    format!("http://{addr}")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_retrieval_cut_off_by_kill_9_leaves_nothing_and_is_repeated() {
    let Some(pacs) = Orthanc::start() else {
        return;
    };
    let c = client();
    let Some((_, e)) = archive_with_seg(&c, &pacs).await else {
        return;
    };
    let proxy = slow_proxy(pacs.base.clone(), Duration::from_secs(3)).await;
    let file = endpoints_file(pacs.dir(), &format!("{proxy}/dicom-web/studies"));
    let mut s = Server::start(&[], &env(&file));
    let study = e["study"]["study_instance_uid"]
        .as_str()
        .unwrap()
        .to_string();
    let series = e["series_instance_uid"].as_str().unwrap().to_string();

    // The request is in flight (the archive holds its answer) when the service dies.
    let url = s.url("/v1/cases");
    let body = json!({"dicomweb": {"study_instance_uid": study, "series_instance_uid": series}});
    let inflight = tokio::spawn({
        let c = c.clone();
        async move { c.post(url).json(&body).send().await }
    });
    tokio::time::sleep(Duration::from_millis(1500)).await;
    s.kill9();
    let r = inflight.await.unwrap();
    assert!(r.is_err(), "the client is told: its request failed ({r:?})");

    // After the restart: no case, no blob, and the repeated request makes the case.
    s.spawn(&[], &env(&file));
    let (_, list) = get_json(&c, &s, None, "/v1/cases").await;
    assert_eq!(list["items"], json!([]), "{list}");
    assert_eq!(s.blob_count(), 0, "no half-stored case");
    let r = post_uids(&c, &s, &study, &series, None).await;
    let status = r.status();
    let doc: Value = r.json().await.unwrap();
    assert_eq!(status, 201, "{doc}");
    assert_eq!(doc["fragments"].as_array().unwrap().len(), 2);
}

/// The other end of the loop without a job (the engine on this branch still needs fracture
/// lines, which a SEG does not carry): a solution of the SEG's case, its fragments left where
/// they were segmented, exported as DICOM goes into the SEG's study, in its Frame of
/// Reference, with its patient and accession, `dciodvfy`-clean; stored by STOW-RS it is the
/// third series of that study in the archive, beside the CT and the SEG.
#[tokio::test]
async fn the_export_of_a_seg_case_lands_in_the_ct_study_and_frame() {
    use boneset::export::dicom::{multipart_related, solution_series, DicomFragment, SeriesInfo};
    use dicom_dictionary_std::tags;
    let Some(pacs) = Orthanc::start() else {
        return;
    };
    let c = client();
    let Some((dir, e)) = archive_with_seg(&c, &pacs).await else {
        return;
    };
    let files = std::collections::BTreeMap::from([(
        "segmentation.dcm".to_string(),
        std::fs::read(dir.join("binary.dcm")).unwrap(),
    )]);
    let loaded = boneset_io::build_case(
        &boneset_io::volume_manifest("segmentation.dcm"),
        &files,
        &boneset_io::Limits::default(),
    )
    .unwrap();
    let identity = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];
    let transforms: std::collections::BTreeMap<String, [[f64; 4]; 4]> = loaded
        .case
        .fragments
        .iter()
        .map(|f| (f.id.clone(), identity))
        .collect();
    let solution: boneset_engine::Solution = serde_json::from_value(json!({
        "rank": 1, "frem": 0.5, "transforms": transforms, "merge_tree": "",
        "warnings": [], "confidence": 1.0, "unmatched_line_mm": {},
    }))
    .unwrap();
    let frags: Vec<DicomFragment> = loaded
        .case
        .fragments
        .iter()
        .map(|f| DicomFragment {
            id: &f.id,
            mesh: &f.mesh,
            transform: identity,
        })
        .collect();
    let info = SeriesInfo {
        job_id: "job_seg_export",
        solution: &solution,
        result_warnings: &[],
        study: loaded.manifest.study.as_ref(),
        finished_at_ms: 1_790_000_000_000,
    };
    let series = solution_series(&info, &frags).unwrap();
    let study_uid = e["study"]["study_instance_uid"].as_str().unwrap();
    let frame_uid = e["study"]["frame_of_reference_uid"].as_str().unwrap();
    assert_eq!(series.study_instance_uid, study_uid);
    assert_eq!(series.instances.len(), 2);
    let value = |bytes: &[u8], tag| {
        let obj = dicom_object::from_reader(std::io::Cursor::new(&bytes[128..])).unwrap();
        obj.element(tag)
            .unwrap()
            .to_str()
            .unwrap()
            .trim_end_matches('\0')
            .trim()
            .to_string()
    };
    for inst in &series.instances {
        assert_eq!(value(&inst.bytes, tags::FRAME_OF_REFERENCE_UID), frame_uid);
        assert_eq!(
            value(&inst.bytes, tags::PATIENT_ID),
            e["study"]["patient_id"].as_str().unwrap()
        );
        assert_eq!(
            value(&inst.bytes, tags::ACCESSION_NUMBER),
            e["study"]["accession_number"].as_str().unwrap()
        );
        let path = pacs.dir().join(format!("{}.dcm", inst.fragment));
        std::fs::write(&path, &inst.bytes).unwrap();
        if let Some((errors, _)) = orthanc::dciodvfy(&path) {
            assert!(errors.is_empty(), "{}: {errors:?}", inst.fragment);
        }
    }

    // STOW-RS into the archive: the study now has the CT, the SEG and the model.
    let (ct, body) = multipart_related(&series);
    let r = c
        .post(pacs.stow_url())
        .basic_auth(USER, Some(PASSWORD))
        .header("Content-Type", ct)
        .header("Accept", "application/dicom+json")
        .body(body)
        .send()
        .await
        .unwrap();
    assert_eq!(r.status(), 200, "{}", r.text().await.unwrap());
    let found = pacs.lookup(&c, study_uid).await;
    assert_eq!(found.len(), 1, "{found:?}");
    let study = pacs
        .json(
            &c,
            &format!("/studies/{}", found[0]["ID"].as_str().unwrap()),
        )
        .await;
    let mut modalities = Vec::new();
    for s in study["Series"].as_array().unwrap() {
        let se = pacs
            .json(&c, &format!("/series/{}", s.as_str().unwrap()))
            .await;
        modalities.push(
            se["MainDicomTags"]["Modality"]
                .as_str()
                .unwrap()
                .to_string(),
        );
    }
    modalities.sort();
    assert_eq!(modalities, ["CT", "M3D", "SEG"]);
}
