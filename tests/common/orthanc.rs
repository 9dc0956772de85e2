//! A real Orthanc (Debian's `orthanc` with the `orthanc-dicomweb` plugin) for the DICOM
//! tests: started as a plain process on a free port with its own JSON configuration and
//! storage directory (no system service), HTTP basic authentication on, the DICOM port off.
//! Where it cannot be started the tests say SKIPPED, and fail when
//! `BONESET_REQUIRE_ORTHANC=1` (as in CI).
#![allow(dead_code)]

use serde_json::{json, Value};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The user the archive accepts (HTTP basic).
pub const USER: &str = "boneset";
/// Its password.
pub const PASSWORD: &str = "orthanc-test-password";

/// A running (or stopped) Orthanc with its storage.
pub struct Orthanc {
    /// `http://127.0.0.1:PORT`.
    pub base: String,
    /// Its HTTP port (kept across restarts).
    pub port: u16,
    bin: PathBuf,
    dir: tempfile::TempDir,
    child: Option<Child>,
}

fn find_bin() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("BONESET_ORTHANC_BIN") {
        return Some(PathBuf::from(p));
    }
    ["/usr/sbin/Orthanc", "/usr/bin/Orthanc"]
        .iter()
        .map(PathBuf::from)
        .find(|p| p.exists())
}

/// The DICOMweb plugin: Debian installs it here (`dpkg -L orthanc-dicomweb`).
fn find_plugin() -> Option<PathBuf> {
    if let Ok(p) = std::env::var("BONESET_ORTHANC_DICOMWEB_PLUGIN") {
        return Some(PathBuf::from(p));
    }
    [
        "/usr/share/orthanc/plugins/libOrthancDicomWeb.so",
        "/usr/lib/orthanc/libOrthancDicomWeb.so.1.7",
    ]
    .iter()
    .map(PathBuf::from)
    .find(|p| p.exists())
}

fn skip(why: &str) -> Option<Orthanc> {
    boneset_testkit::missing(boneset_testkit::Input::Orthanc, why)
}

impl Orthanc {
    /// Start a fresh archive, or `None` (after printing SKIPPED) when it cannot run here.
    pub fn start() -> Option<Orthanc> {
        let Some(bin) = find_bin() else {
            return skip("the Orthanc binary was not found");
        };
        let Some(plugin) = find_plugin() else {
            return skip("the Orthanc DICOMweb plugin was not found");
        };
        let dir = tempfile::tempdir().unwrap();
        let port = crate::common::free_port();
        let storage = dir.path().join("storage");
        std::fs::create_dir_all(&storage).unwrap();
        let cfg = json!({
            "Name": "boneset-test",
            "StorageDirectory": storage,
            "IndexDirectory": storage,
            "HttpPort": port,
            "DicomServerEnabled": false,
            "RemoteAccessAllowed": false,
            "AuthenticationEnabled": true,
            "RegisteredUsers": { USER: PASSWORD },
            "Plugins": [plugin],
            "DicomWeb": { "Enable": true, "Root": "/dicom-web/" },
            "StorageCompression": false,
            "HttpCompressionEnabled": false,
        });
        std::fs::write(
            dir.path().join("orthanc.json"),
            serde_json::to_vec_pretty(&cfg).unwrap(),
        )
        .unwrap();
        let mut o = Orthanc {
            base: format!("http://127.0.0.1:{port}"),
            port,
            bin,
            dir,
            child: None,
        };
        if let Err(why) = o.spawn() {
            return skip(&format!("Orthanc did not start: {why}"));
        }
        Some(o)
    }

    fn spawn(&mut self) -> Result<(), String> {
        let log = std::fs::OpenOptions::new()
            .create(true)
            .append(true)
            .open(self.dir.path().join("orthanc.log"))
            .unwrap();
        let child = Command::new(&self.bin)
            .arg(self.dir.path().join("orthanc.json"))
            .current_dir(self.dir.path())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .map_err(|e| format!("{}: {e}", self.bin.display()))?;
        self.child = Some(child);
        let deadline = Instant::now() + Duration::from_secs(60);
        loop {
            if let Some(st) = self.child.as_mut().unwrap().try_wait().unwrap() {
                self.child = None;
                return Err(format!("exited ({st}):\n{}", self.log_text()));
            }
            let ok = std::process::Command::new("curl")
                .args(["-sf", "-o", "/dev/null", "-u"])
                .arg(format!("{USER}:{PASSWORD}"))
                .arg(format!("{}/system", self.base))
                .status()
                .map(|s| s.success())
                .unwrap_or(false);
            if ok {
                return Ok(());
            }
            if Instant::now() > deadline {
                return Err(format!("no answer on {}:\n{}", self.base, self.log_text()));
            }
            std::thread::sleep(Duration::from_millis(100));
        }
    }

    /// Its log so far.
    pub fn log_text(&self) -> String {
        std::fs::read_to_string(self.dir.path().join("orthanc.log")).unwrap_or_default()
    }

    /// The STOW-RS URL.
    pub fn stow_url(&self) -> String {
        format!("{}/dicom-web/studies", self.base)
    }

    /// Stop the process (the storage stays): the archive is down.
    pub fn stop(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = Command::new("kill")
                .arg("-TERM")
                .arg(c.id().to_string())
                .status();
            let deadline = Instant::now() + Duration::from_secs(20);
            while c.try_wait().unwrap().is_none() {
                if Instant::now() > deadline {
                    let _ = c.kill();
                    break;
                }
                std::thread::sleep(Duration::from_millis(50));
            }
            let _ = c.wait();
        }
    }

    /// Start again on the same port and storage.
    pub fn restart(&mut self) {
        assert!(self.child.is_none(), "stop it first");
        self.spawn().expect("Orthanc restarts");
    }

    /// A directory for the test's own files.
    pub fn dir(&self) -> &Path {
        self.dir.path()
    }

    /// GET a REST resource of Orthanc.
    pub async fn get(&self, c: &reqwest::Client, path: &str) -> reqwest::Response {
        c.get(format!("{}{path}", self.base))
            .basic_auth(USER, Some(PASSWORD))
            .send()
            .await
            .unwrap()
    }

    /// GET a JSON REST resource of Orthanc (asserting 200).
    pub async fn json(&self, c: &reqwest::Client, path: &str) -> Value {
        let r = self.get(c, path).await;
        assert_eq!(r.status(), 200, "GET {path}");
        r.json().await.unwrap()
    }

    /// Orthanc's ids of the resources with this DICOM UID (`/tools/lookup`).
    pub async fn lookup(&self, c: &reqwest::Client, uid: &str) -> Vec<Value> {
        let r = c
            .post(format!("{}/tools/lookup", self.base))
            .basic_auth(USER, Some(PASSWORD))
            .body(uid.to_string())
            .send()
            .await
            .unwrap();
        assert_eq!(r.status(), 200);
        r.json().await.unwrap()
    }

    /// Every instance Orthanc holds.
    pub async fn instance_count(&self, c: &reqwest::Client) -> usize {
        self.json(c, "/instances").await.as_array().unwrap().len()
    }
}

impl Orthanc {
    /// A server's environment for pushing to this archive as tenant `dev`, with quick retries
    /// and no give-up (the fault tests want every push through, however long it takes).
    pub fn push_env(&self) -> Vec<(String, String)> {
        let file = self.dir().join("dicomweb.json");
        std::fs::write(
            &file,
            serde_json::to_vec(&json!({"endpoints": [{
                "tenant": "dev", "stow_url": self.stow_url(),
                "basic": {"username": USER, "password": PASSWORD}
            }]}))
            .unwrap(),
        )
        .unwrap();
        [
            ("BONESET_DICOMWEB_FILE", file.display().to_string()),
            ("BONESET_DICOMWEB_ALLOW_PRIVATE", "true".into()),
            ("BONESET_DICOMWEB_BACKOFF_MS", "200".into()),
            ("BONESET_DICOMWEB_MAX_ATTEMPTS", "1000".into()),
            ("BONESET_DICOMWEB_TIMEOUT_SECONDS", "10".into()),
        ]
        .into_iter()
        .map(|(k, v)| (k.to_string(), v))
        .collect()
    }
}

/// `parts` with the source CT's identifiers in the manifest, so the DICOM export has a study
/// to go to.
pub fn with_study(mut parts: Vec<(String, Vec<u8>)>, patient: &str) -> Vec<(String, Vec<u8>)> {
    let mut m: Value = serde_json::from_slice(&parts[0].1).unwrap();
    m["study"] = json!({
        "study_instance_uid": "1.2.826.0.1.3680043.10.1066.4242.7",
        "frame_of_reference_uid": "1.2.826.0.1.3680043.10.1066.4242.8",
        "patient_id": patient,
    });
    parts[0].1 = serde_json::to_vec(&m).unwrap();
    parts
}

impl Drop for Orthanc {
    fn drop(&mut self) {
        if std::thread::panicking() {
            eprintln!("---- Orthanc log ----\n{}", self.log_text());
        }
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }
}

/// Run `dciodvfy` (dicom3tools) on a DICOM file: (error lines, warning lines). `None` when
/// the validator is missing (skipped loudly; a failure under `BONESET_REQUIRE_ORTHANC=1`).
pub fn dciodvfy(file: &Path) -> Option<(Vec<String>, Vec<String>)> {
    let out = match Command::new("dciodvfy").arg(file).output() {
        Ok(o) => o,
        Err(e) => {
            return boneset_testkit::missing(
                boneset_testkit::Input::Orthanc,
                format!("dciodvfy could not run ({e}); the DICOM files were not validated"),
            );
        }
    };
    let text = format!(
        "{}{}",
        String::from_utf8_lossy(&out.stdout),
        String::from_utf8_lossy(&out.stderr)
    );
    let errors = text
        .lines()
        .filter(|l| l.starts_with("Error"))
        .map(str::to_string)
        .collect();
    let warnings = text
        .lines()
        .filter(|l| l.starts_with("Warning"))
        .map(str::to_string)
        .collect();
    Some((errors, warnings))
}
