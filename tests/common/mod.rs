//! Shared helpers of the server tests: start the real `boneset serve` binary on a free port
//! with a temporary data directory, talk HTTP to it, build small cases.
#![allow(dead_code)]

use boneset_engine::Mesh;
use boneset_io::MeshFormat;
use nalgebra::Point3;
use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A running `boneset serve`.
pub struct Server {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// The data directory (kept across restarts).
    pub data: PathBuf,
    _tmp: Option<tempfile::TempDir>,
    child: Option<Child>,
    log: PathBuf,
    runs: usize,
}

/// A port on 127.0.0.1 that was free a moment ago (a process started on it may still find
/// it taken: `Server::spawn` retries).
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port()
}

/// Straight to the terminal, past the harness's capture: the figures a test reports.
pub fn say(msg: &str) {
    use std::io::Write;
    let _ = writeln!(std::io::stderr(), "{msg}");
}

impl Server {
    /// Start with a fresh data directory.
    pub fn start(args: &[&str], env: &[(&str, &str)]) -> Server {
        let tmp = tempfile::tempdir().unwrap();
        let mut s = Server {
            base: String::new(),
            data: tmp.path().join("data"),
            log: tmp.path().join("server.log"),
            _tmp: Some(tmp),
            child: None,
            runs: 0,
        };
        s.spawn(args, env);
        s
    }

    /// Start (again) on the same data directory, on a new port.
    pub fn spawn(&mut self, args: &[&str], env: &[(&str, &str)]) {
        // A free port can be taken by another process before the server binds it (tests and
        // other builds run side by side): then start again on another.
        for _ in 0..4 {
            if self.try_spawn(args, env) {
                return;
            }
        }
        panic!("the server found no free port:\n{}", self.log_text());
    }

    /// Start once; false when the port was taken before the server could bind it.
    fn try_spawn(&mut self, args: &[&str], env: &[(&str, &str)]) -> bool {
        assert!(self.child.is_none(), "stop the server first");
        let port = free_port();
        let log_start = std::fs::metadata(&self.log).map_or(0, |m| m.len() as usize);
        self.runs += 1;
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(&self.log)
            .unwrap();
        let mut cmd = Command::new(env!("CARGO_BIN_EXE_boneset"));
        cmd.arg("serve")
            .arg("--listen")
            .arg(format!("127.0.0.1:{port}"))
            .arg("--data-dir")
            .arg(&self.data)
            .args(args)
            .stdout(Stdio::null())
            .stderr(log);
        // The tests' own environment must not configure the server.
        for (k, _) in std::env::vars() {
            if k.starts_with("BONESET_") {
                cmd.env_remove(k);
            }
        }
        for (k, v) in env {
            cmd.env(k, v);
        }
        self.child = Some(cmd.spawn().expect("spawn boneset serve"));
        self.base = format!("http://127.0.0.1:{port}");
        let deadline = Instant::now() + Duration::from_secs(30);
        let addr = format!("127.0.0.1:{port}");
        loop {
            let since = self
                .log_text()
                .get(log_start..)
                .unwrap_or_default()
                .to_string();
            if let Some(st) = self.child.as_mut().unwrap().try_wait().unwrap() {
                self.child = None;
                if since.contains("Address already in use") {
                    return false;
                }
                panic!("server exited at start ({st}):\n{}", self.log_text());
            }
            // Its own "listening" line, not just any listener on the port.
            if since
                .lines()
                .any(|l| l.contains("listening") && l.contains(&addr))
                && std::net::TcpStream::connect(("127.0.0.1", port)).is_ok()
            {
                return true;
            }
            assert!(
                Instant::now() < deadline,
                "server did not start:\n{}",
                self.log_text()
            );
            std::thread::sleep(Duration::from_millis(30));
        }
    }

    /// The server's log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// `kill -9`.
    pub fn kill9(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// SIGTERM, then wait for the exit; returns whether it exited successfully.
    pub fn terminate(&mut self, within: Duration) -> bool {
        let mut c = self.child.take().expect("running");
        let _ = Command::new("kill")
            .arg("-TERM")
            .arg(c.id().to_string())
            .status();
        let deadline = Instant::now() + within;
        loop {
            if let Some(st) = c.try_wait().unwrap() {
                return st.success();
            }
            if Instant::now() > deadline {
                let _ = c.kill();
                let _ = c.wait();
                return false;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Wait for the process to exit on its own (e.g. a failpoint abort).
    pub fn wait_exit(&mut self, within: Duration) -> Option<std::process::ExitStatus> {
        let deadline = Instant::now() + within;
        loop {
            if let Some(st) = self.child.as_mut()?.try_wait().unwrap() {
                self.child = None;
                return Some(st);
            }
            if Instant::now() > deadline {
                return None;
            }
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// A full URL.
    pub fn url(&self, path: &str) -> String {
        format!("{}{path}", self.base)
    }

    /// Files left in the blob store.
    pub fn blob_count(&self) -> usize {
        let mut n = 0;
        if let Ok(rd) = std::fs::read_dir(self.data.join("blobs")) {
            for d in rd.flatten() {
                n += std::fs::read_dir(d.path()).map(|r| r.count()).unwrap_or(0);
            }
        }
        n
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("---- server log ----\n{}", self.log_text());
        }
        self.kill9();
    }
}

/// An HTTP client; `key` adds `Authorization: Bearer`.
pub fn client() -> reqwest::Client {
    reqwest::Client::builder()
        .timeout(Duration::from_secs(120))
        .build()
        .unwrap()
}

/// The SHA-256 hex of an API key, as configured.
pub fn key_hash(key: &str) -> String {
    use sha2::Digest;
    hex::encode(sha2::Sha256::digest(key.as_bytes()))
}

/// A case as multipart parts: `(part name, bytes)`; the manifest is the part `manifest`.
pub type Parts = Vec<(String, Vec<u8>)>;

/// An axis-aligned box mesh, `size` mm, lower corner at `o`.
pub fn box_mesh(o: [f64; 3], size: f64) -> Mesh {
    let v = |x: f64, y: f64, z: f64| Point3::new(o[0] + x * size, o[1] + y * size, o[2] + z * size);
    let vertices = vec![
        v(0., 0., 0.),
        v(1., 0., 0.),
        v(1., 1., 0.),
        v(0., 1., 0.),
        v(0., 0., 1.),
        v(1., 0., 1.),
        v(1., 1., 1.),
        v(0., 1., 1.),
    ];
    let triangles = vec![
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ];
    Mesh {
        vertices,
        triangles,
    }
}

/// A closed loop of `n` points around a box's middle (on its surface).
pub fn loop_points(o: [f64; 3], size: f64, n: usize) -> Vec<[f64; 3]> {
    (0..n)
        .map(|i| {
            let t = i as f64 / n as f64 * 4.0;
            let (side, f) = (t.floor() as usize, t.fract() * size);
            let (x, y) = match side {
                0 => (f, 0.0),
                1 => (size, f),
                2 => (size - f, size),
                _ => (0.0, size - f),
            };
            [o[0] + x, o[1] + y, o[2] + size / 2.0]
        })
        .collect()
}

/// A manifest fragment on a box at `o`.
pub fn fragment(id: &str, mesh: &str, o: [f64; 3]) -> Value {
    json!({"id": id, "mesh": mesh, "fracture_lines": [{"points": loop_points(o, 20.0, 16), "closed": true}]})
}

/// The manifest JSON of fragments.
pub fn manifest(fragments: Vec<Value>) -> Value {
    json!({"format": "boneset-case/1", "units": "mm", "fragments": fragments})
}

/// A valid two-fragment case of boxes (the engine cannot reconstruct it: it is for the API).
pub fn tiny_case() -> Parts {
    let a = boneset_io::encode_mesh(&box_mesh([0.0; 3], 20.0), MeshFormat::StlBinary).unwrap();
    let b =
        boneset_io::encode_mesh(&box_mesh([30.0, 0.0, 0.0], 20.0), MeshFormat::PlyAscii).unwrap();
    let m = manifest(vec![
        fragment("a", "a.stl", [0.0; 3]),
        fragment("b", "b.ply", [30.0, 0.0, 0.0]),
    ]);
    vec![
        ("manifest".into(), serde_json::to_vec(&m).unwrap()),
        ("a.stl".into(), a),
        ("b.ply".into(), b),
    ]
}

/// The parts of a case directory (case.json and the meshes it names).
pub fn case_dir_parts(dir: &Path) -> Parts {
    let manifest = std::fs::read(dir.join("case.json")).unwrap();
    let m: Value = serde_json::from_slice(&manifest).unwrap();
    let mut parts = vec![("manifest".to_string(), manifest)];
    for f in m["fragments"].as_array().unwrap() {
        let name = f["mesh"].as_str().unwrap();
        parts.push((name.to_string(), std::fs::read(dir.join(name)).unwrap()));
    }
    parts
}

/// A synthetic 3-fragment phantom case from boneset-synth, as parts.
pub fn phantom_case(seed: u64) -> Parts {
    let spec = boneset_synth::SynthSpec {
        fragments: 3,
        seed,
        ..Default::default()
    };
    let case = boneset_synth::generate(&spec).expect("phantom case");
    let tmp = tempfile::tempdir().unwrap();
    case.write(tmp.path()).unwrap();
    case_dir_parts(&tmp.path().join(&case.truth.case_dir))
}

/// POST a multipart case.
pub async fn upload(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    parts: &Parts,
) -> reqwest::Response {
    // Raw part names, as curl sends them (reqwest would percent-encode `../x.stl`).
    let mut form = reqwest::multipart::Form::new().percent_encode_noop();
    for (name, bytes) in parts {
        let part = reqwest::multipart::Part::bytes(bytes.clone()).file_name(name.clone());
        form = form.part(name.clone(), part);
    }
    let mut req = c.post(s.url("/v1/cases")).multipart(form);
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    req.send().await.unwrap()
}

/// Upload and return the case id (asserting `201`).
pub async fn upload_ok(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    parts: &Parts,
) -> String {
    let r = upload(c, s, key, parts).await;
    let status = r.status();
    let body: Value = r.json().await.unwrap();
    assert_eq!(status, 201, "{body}");
    body["id"].as_str().unwrap().to_string()
}

/// POST a job.
pub async fn create_job(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    body: &Value,
    idem: Option<&str>,
) -> reqwest::Response {
    let mut req = c.post(s.url("/v1/jobs")).json(body);
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    if let Some(i) = idem {
        req = req.header("Idempotency-Key", i);
    }
    req.send().await.unwrap()
}

/// Create a job and return its document (asserting `202`).
pub async fn job_ok(c: &reqwest::Client, s: &Server, key: Option<&str>, case_id: &str) -> Value {
    let r = create_job(c, s, key, &json!({"case_id": case_id}), None).await;
    assert_eq!(r.status(), 202);
    r.json().await.unwrap()
}

/// GET a JSON document with an optional key; returns (status, body).
pub async fn get_json(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    path: &str,
) -> (u16, Value) {
    let mut req = c.get(s.url(path));
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    let r = req.send().await.unwrap();
    let st = r.status().as_u16();
    let text = r.text().await.unwrap();
    (
        st,
        serde_json::from_str(&text).unwrap_or(Value::String(text)),
    )
}

/// Poll a job until `pred` holds for it (or panic after `within`).
pub async fn wait_job(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    id: &str,
    within: Duration,
    pred: impl Fn(&Value) -> bool,
) -> Value {
    let deadline = Instant::now() + within;
    loop {
        let (st, j) = get_json(c, s, key, &format!("/v1/jobs/{id}")).await;
        assert_eq!(st, 200, "{j}");
        if pred(&j) {
            return j;
        }
        assert!(
            Instant::now() < deadline,
            "job never reached the expected state: {j}"
        );
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// Whether a job document is terminal.
pub fn terminal(j: &Value) -> bool {
    matches!(
        j["status"].as_str(),
        Some("succeeded" | "failed" | "canceled")
    )
}

/// One Server-Sent Event.
#[derive(Debug, Clone, PartialEq)]
pub struct Sse {
    /// `event:`.
    pub event: String,
    /// `id:`.
    pub id: Option<String>,
    /// `data:` parsed as JSON.
    pub data: Value,
}

/// Read an SSE stream to its end (or `within`), returning the events in order.
pub async fn read_sse(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    path: &str,
    last_id: Option<&str>,
    within: Duration,
) -> Vec<Sse> {
    read_sse_until(c, s, key, path, last_id, within, |_| false).await
}

/// Read an SSE stream until its end or until `stop` holds for an event (then disconnect).
pub async fn read_sse_until(
    c: &reqwest::Client,
    s: &Server,
    key: Option<&str>,
    path: &str,
    last_id: Option<&str>,
    within: Duration,
    stop: impl Fn(&Sse) -> bool,
) -> Vec<Sse> {
    let mut req = c.get(s.url(path)).timeout(within);
    if let Some(k) = key {
        req = req.bearer_auth(k);
    }
    if let Some(l) = last_id {
        req = req.header("Last-Event-ID", l);
    }
    let mut r = req.send().await.unwrap();
    assert_eq!(r.status(), 200);
    assert!(r.headers()["content-type"]
        .to_str()
        .unwrap()
        .starts_with("text/event-stream"));
    let mut buf = String::new();
    let mut out = Vec::new();
    while let Some(chunk) = r.chunk().await.expect("the stream ends cleanly") {
        buf.push_str(std::str::from_utf8(&chunk).unwrap());
        while let Some(end) = buf.find("\n\n") {
            let block: String = buf.drain(..end + 2).collect();
            let (mut event, mut id, mut data) = (String::from("message"), None, String::new());
            for line in block.lines() {
                if let Some(v) = line.strip_prefix("event:") {
                    event = v.trim().to_string();
                } else if let Some(v) = line.strip_prefix("id:") {
                    id = Some(v.trim().to_string());
                } else if let Some(v) = line.strip_prefix("data:") {
                    data.push_str(v.trim_start());
                }
            }
            if !data.is_empty() {
                let e = Sse {
                    event,
                    id,
                    data: serde_json::from_str(&data).unwrap(),
                };
                let done = stop(&e);
                out.push(e);
                if done {
                    return out;
                }
            }
        }
    }
    out
}

/// Assert a response is a problem document with `status`; returns it.
pub async fn problem(r: reqwest::Response, status: u16) -> Value {
    let got = r.status().as_u16();
    let ct = r
        .headers()
        .get("content-type")
        .map(|v| v.to_str().unwrap().to_string())
        .unwrap_or_default();
    let body = r.text().await.unwrap();
    assert_eq!(got, status, "{body}");
    assert_eq!(ct, "application/problem+json", "{body}");
    let p: Value = serde_json::from_str(&body).unwrap();
    assert_eq!(p["status"], status, "{p}");
    assert!(
        p["type"]
            .as_str()
            .unwrap()
            .starts_with("urn:boneset:problem:"),
        "{p}"
    );
    assert!(!p["detail"].as_str().unwrap().is_empty(), "{p}");
    p
}

/// Validate GLB bytes with the Khronos glTF validator; `None` when node or the validator is
/// missing (skipped loudly; a failure under `BONESET_REQUIRE_TOOLS=1`), else the validator's
/// report.
pub fn validate_glb(bytes: &[u8]) -> Option<Value> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support");
    if !root.join("node_modules/gltf-validator").exists() {
        return boneset_testkit::missing(
            boneset_testkit::Input::Tools,
            "tests/support/node_modules/gltf-validator is missing; the GLB was not validated",
        );
    }
    let tmp = tempfile::NamedTempFile::new().unwrap();
    std::fs::write(tmp.path(), bytes).unwrap();
    let out = match Command::new("node")
        .arg(root.join("validate-gltf.mjs"))
        .arg(tmp.path())
        .output()
    {
        Ok(o) => o,
        Err(e) => {
            return boneset_testkit::missing(
                boneset_testkit::Input::Tools,
                format!("cannot run node ({e}); the GLB was not validated"),
            );
        }
    };
    let report: Value = serde_json::from_slice(&out.stdout).unwrap_or_else(|_| {
        panic!(
            "validator output: {}\n{}",
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        )
    });
    Some(report)
}

/// The `case/` folder of a shared example case; `None` when the shared folder is missing
/// (skipped loudly; a failure under `BONESET_REQUIRE_SHARED=1`).
pub fn shared_example(name: &str) -> Option<PathBuf> {
    boneset_testkit::shared_path(&format!("examples/{name}/case"))
}

/// Run a fixture script of tests/support (`make_volumes.py`, `make_segs.py`: files written by
/// the formats' reference libraries) into a fresh directory, once per test process and
/// script; `None` after SKIPPED when python3 or the libraries are missing (a failure with
/// BONESET_REQUIRE_TOOLS=1). Returns the directory, holding the files and expected.json.
pub fn python_fixtures(script: &str) -> Option<(PathBuf, Value)> {
    use std::collections::HashMap;
    use std::sync::{Mutex, OnceLock};
    /// Per script: the directory and expected.json, or `None` when they cannot be made.
    type Made = HashMap<String, Option<(PathBuf, Value)>>;
    static MADE: OnceLock<Mutex<Made>> = OnceLock::new();
    let mut made = MADE.get_or_init(Default::default).lock().unwrap();
    made.entry(script.to_string())
        .or_insert_with(|| {
            let path = Path::new(env!("CARGO_MANIFEST_DIR"))
                .join("tests/support")
                .join(script);
            let out = std::env::temp_dir().join(format!(
                "boneset-{}-{}",
                script.trim_end_matches(".py"),
                std::process::id()
            ));
            let why = match Command::new("python3").arg(&path).arg(&out).output() {
                Err(e) => format!("python3 cannot be run ({e})"),
                Ok(o) if !o.status.success() => format!(
                    "{} failed (pip install nibabel pynrrd highdicom): {}",
                    path.display(),
                    String::from_utf8_lossy(&o.stderr)
                        .lines()
                        .last()
                        .unwrap_or("")
                ),
                Ok(_) => {
                    let e = std::fs::read(out.join("expected.json")).expect("expected.json");
                    return Some((out, serde_json::from_slice(&e).expect("expected.json")));
                }
            };
            boneset_testkit::missing(boneset_testkit::Input::Tools, why)
        })
        .clone()
}

/// `case_dir` (a generated volume case: case.json and labels.nii.gz) rewritten as `format`
/// (`nrrd` or `seg`) into `out` by tests/support/convert_volume.py with that format's
/// reference library (pynrrd, highdicom); `false` when the tools are missing (skipped loudly;
/// a failure under BONESET_REQUIRE_TOOLS=1).
pub fn convert_volume(case_dir: &Path, format: &str, out: &Path) -> bool {
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/support/convert_volume.py");
    let why = match Command::new("python3")
        .arg(&script)
        .arg(case_dir)
        .arg(format)
        .arg(out)
        .output()
    {
        Err(e) => format!("python3 cannot be run ({e})"),
        Ok(o) if !o.status.success() => format!(
            "{} failed (pip install nibabel pynrrd highdicom): {}",
            script.display(),
            String::from_utf8_lossy(&o.stderr)
                .lines()
                .last()
                .unwrap_or("")
        ),
        Ok(_) => return true,
    };
    boneset_testkit::skip(boneset_testkit::Input::Tools, why);
    false
}

/// Triangles of a binary STL (asserting its size matches its count).
pub fn binary_stl_triangles(stl: &[u8]) -> Vec<[[f32; 3]; 3]> {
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
