//! Figures that reproduce: `boneset eval` gives the same cases, bit for bit, in
//! another process and with other CPU features, and its output says what it was made of
//! (the commit and every source mesh by its SHA-256).
//!
//! Two processes differ in everything outside the inputs that could reach a result: the hash
//! seeds (std's `RandomState` and foldhash are seeded per process, from the address space
//! layout and the clock), the heap's addresses, the time. The second run also masks FMA and
//! AVX2 from glibc (`GLIBC_TUNABLES`), as on a CPU without them: glibc picks its own `exp`,
//! `log`, `sin`, `cos`, `atan`, ... variant by CPU when it loads, and the FMA variants round
//! differently in the last bit. Before the engine and the generator took those functions
//! from the `libm` crate, case 6 of this very subset (`multi`, the male humerus, 5
//! fragments) came out different in the 14th digit of every pose under the masked CPU.

use serde_json::Value;
use sha2::{Digest, Sha256};
use std::path::{Path, PathBuf};
use std::process::Command;

fn shared_humerus() -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/data/humerus");
    if dir.is_dir() {
        return Some(dir);
    }
    if std::env::var("BONESET_REQUIRE_SHARED").is_ok_and(|v| v == "1") {
        panic!("{} not found and BONESET_REQUIRE_SHARED=1", dir.display());
    }
    eprintln!(
        "SKIPPED: {} not found; the reproducibility test needs the real humeri",
        dir.display()
    );
    None
}

const MESHES: [&str; 2] = ["U35_F_proximal_humerus.stl", "O35_M_humerus_right.stl"];

/// The tunable that hides FMA and AVX2 from glibc's function selection.
const NO_FMA: &str = "glibc.cpu.hwcaps=-AVX2,-FMA";

fn eval(dir: &Path, out: &Path, tunables: Option<&str>) -> Value {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_boneset"));
    cmd.args([
        "eval",
        "--conditions",
        "--only",
        "multi",
        "--per-condition",
        "6",
        "--quiet",
    ]);
    for m in MESHES {
        cmd.arg("--source").arg(dir.join(m));
    }
    cmd.arg("--json").arg(out);
    if let Some(t) = tunables {
        cmd.env("GLIBC_TUNABLES", t);
    }
    let o = cmd.output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    serde_json::from_slice(&std::fs::read(out).unwrap()).unwrap()
}

/// Whether glibc's FMA bit (CPUID leaf 1, ECX bit 12) is usable by default and masked with
/// [`NO_FMA`], from the loader's diagnostics; None when they say nothing (another libc).
fn tunable_masks_fma() -> Option<bool> {
    let fma = |env: Option<&str>| -> Option<bool> {
        let mut c = Command::new("/lib64/ld-linux-x86-64.so.2");
        c.arg("--list-diagnostics");
        if let Some(t) = env {
            c.env("GLIBC_TUNABLES", t);
        }
        let text = String::from_utf8(c.output().ok()?.stdout).ok()?;
        let v = text
            .lines()
            .find_map(|l| l.strip_prefix("x86.cpu_features.features[0x0].active[0x2]="))?;
        let v = u64::from_str_radix(v.trim().trim_start_matches("0x"), 16).ok()?;
        Some(v & (1 << 12) != 0)
    };
    Some(fma(None)? && !fma(Some(NO_FMA))?)
}

/// `v` without the fields `drop`: what measures the run (time, memory) rather than the result.
fn without(v: &Value, drop: &[&str]) -> Value {
    let mut c = v.clone();
    let o = c.as_object_mut().unwrap();
    for k in drop {
        assert!(o.remove(*k).is_some(), "no field `{k}` to leave out");
    }
    c
}

/// A case's JSON without what measures the run rather than the result.
fn result_part(case: &Value) -> Value {
    without(case, &["elapsed_ms", "peak_rss_mib"])
}

#[test]
fn eval_gives_the_same_cases_in_another_process_and_without_fma_and_names_its_inputs() {
    let Some(dir) = shared_humerus() else { return };
    let tmp = tempfile::tempdir().unwrap();
    let a = eval(&dir, &tmp.path().join("a.json"), None);
    let b = eval(&dir, &tmp.path().join("b.json"), Some(NO_FMA));
    match tunable_masks_fma() {
        Some(true) => eprintln!("second run: FMA and AVX2 masked from glibc"),
        _ => eprintln!(
            "NOTE: this CPU or libc does not let GLIBC_TUNABLES mask FMA: the second run checks \
             another process (hash seeds, addresses), not other CPU features"
        ),
    }
    let (ca, cb) = (
        a["cases"].as_array().unwrap(),
        b["cases"].as_array().unwrap(),
    );
    assert_eq!(ca.len(), 6);
    assert_eq!(ca.len(), cb.len());
    for (x, y) in ca.iter().zip(cb) {
        assert!(
            x["error"].is_null(),
            "seed {}: {}",
            x["spec"]["seed"],
            x["error"]
        );
        assert_eq!(
            result_part(x),
            result_part(y),
            "seed {} ({}) differs between the two processes",
            x["spec"]["seed"],
            x["spec"]["source"]
        );
    }
    let rows = |v: &Value| -> Vec<Value> {
        v["summary"]["imperfections"]
            .as_array()
            .unwrap()
            .iter()
            .map(|r| without(r, &["time_median_s"]))
            .collect()
    };
    assert_eq!(rows(&a), rows(&b));

    // What the table was made of: the meshes by their checksums, the phantom, the commit.
    let inputs = &a["inputs"];
    assert_eq!(inputs["phantom"], true);
    let sources = inputs["sources"].as_array().unwrap();
    assert_eq!(sources.len(), 2);
    for (s, m) in sources.iter().zip(MESHES) {
        let bytes = std::fs::read(dir.join(m)).unwrap();
        let hex: String = Sha256::digest(&bytes)
            .iter()
            .map(|b| format!("{b:02x}"))
            .collect();
        assert_eq!(s["file"], m);
        assert_eq!(s["sha256"], hex.as_str(), "{m}");
        assert_eq!(s["bytes"], bytes.len() as u64);
    }
    let commit = inputs["commit"].as_str().unwrap();
    let head = Command::new("git")
        .args(["-C", env!("CARGO_MANIFEST_DIR"), "rev-parse", "HEAD"])
        .output()
        .ok()
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string());
    match head {
        // The binary was built from this tree: its commit, maybe with uncommitted changes.
        Some(h) => assert!(commit.starts_with(&h), "eval says {commit}, HEAD is {h}"),
        None => assert_eq!(commit, "unknown"),
    }
}
