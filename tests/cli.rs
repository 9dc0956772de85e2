//! The command line: `synth` writes a case directory with its truth, `reconstruct` reads it
//! and writes the result document (stdout or `--out`), progress on stderr, errors as text.

use serde_json::Value;
use std::process::Command;

fn boneset() -> Command {
    Command::new(env!("CARGO_BIN_EXE_boneset"))
}

#[test]
fn synth_then_reconstruct() {
    let tmp = tempfile::tempdir().unwrap();
    let out = boneset()
        .args([
            "synth",
            "--count",
            "1",
            "--fragments",
            "3",
            "--seed",
            "4",
            "--out",
        ])
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let dir = tmp.path().join("case-0001");
    let truth: Value =
        serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
    let case_dir = dir.join(truth["case_dir"].as_str().unwrap_or("case"));
    assert!(case_dir.join("case.json").exists());

    let out = boneset()
        .arg("reconstruct")
        .arg(&case_dir)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let stdout_result: Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(stdout_result["format"], "boneset-result/1");
    assert!(
        String::from_utf8_lossy(&out.stderr).contains('%'),
        "progress on stderr"
    );

    let file = tmp.path().join("r.json");
    let out = boneset()
        .arg("reconstruct")
        .arg(&case_dir)
        .arg("--out")
        .arg(&file)
        .args(["--params", "{\"max_solutions\": 2}"])
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(out.stdout.is_empty());
    let r: Value = serde_json::from_slice(&std::fs::read(&file).unwrap()).unwrap();
    assert!(r["solutions"].as_array().unwrap().len() <= 2);
}

#[test]
fn reconstruct_reports_bad_input_plainly() {
    let tmp = tempfile::tempdir().unwrap();
    let out = boneset()
        .arg("reconstruct")
        .arg(tmp.path())
        .output()
        .unwrap();
    assert!(!out.status.success());
    assert!(
        String::from_utf8_lossy(&out.stderr).contains("case.json"),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let out = boneset()
        .arg("reconstruct")
        .arg(tmp.path())
        .args(["--params", "{\"bmax\": 1}"])
        .output()
        .unwrap();
    assert!(!out.status.success());
}

/// Text that only the failpoints' code holds; deploy/image-check.sh looks for the same.
const FAILPOINT_MARKERS: [&str; 5] = [
    "BONESET_FAILPOINT",
    "BONESET_STORE_FAILPOINT",
    "fault injection is on (tests only)",
    "store failpoint abort_in_result_write is on",
    "unknown failpoint",
];

/// The failpoints (`--failpoint`/`BONESET_FAILPOINT`, `BONESET_STORE_FAILPOINT`) are compiled
/// only with `cfg(any(test, feature = "test-support"))`. The binary these tests run is a test
/// build: the crate's dev-dependency on itself turns the feature on, so it must know the
/// flag and carry the failpoints' text. This is the other half of the release check in
/// deploy/image-check.sh (the image's binary rejects `--failpoint` and holds none of this
/// text): it shows that check looks for what a test-support build really contains.
#[test]
fn a_test_build_has_the_failpoints_the_image_check_looks_for() {
    let tmp = tempfile::tempdir().unwrap();
    let out = boneset()
        .args([
            "serve",
            "--listen",
            "127.0.0.1:0",
            "--failpoint",
            "no_such_point",
        ])
        .arg("--data-dir")
        .arg(tmp.path())
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("unknown failpoint `no_such_point`"),
        "{stderr}"
    );
    let bin = std::fs::read(env!("CARGO_BIN_EXE_boneset")).unwrap();
    // The settings' names and the failpoints' log and error messages: text the code keeps
    // as data. (Not the points' own names: a `match` on a short string may be compiled to
    // integer comparisons, leaving no such text behind.)
    for name in FAILPOINT_MARKERS {
        assert!(
            bin.windows(name.len()).any(|w| w == name.as_bytes()),
            "{name} is not in the test build"
        );
    }
}

/// The feature that compiles the failpoints reaches only test builds: cargo resolves a build
/// of the service (`cargo build --release`, the Dockerfile's `cargo build --locked --bin
/// boneset`) without dev-dependencies, and there `test-support` must be off. Asked of cargo
/// itself (`cargo tree`, the resolver of `cargo build`), with the test build as the control.
#[test]
fn only_test_builds_turn_the_failpoints_feature_on() {
    let features = |edges: &str| {
        let out = Command::new(std::env::var("CARGO").unwrap_or_else(|_| "cargo".into()))
            .current_dir(env!("CARGO_MANIFEST_DIR"))
            .args(["tree", "--locked", "--offline", "-p", "boneset"])
            .args(["--edges", edges, "--invert", "boneset", "--prefix", "none"])
            .output()
            .expect("cargo runs");
        assert!(
            out.status.success(),
            "cargo tree: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8(out.stdout).unwrap()
    };
    let with_dev = features("features");
    assert!(
        with_dev.contains("boneset feature \"test-support\""),
        "the test build's features: {with_dev}"
    );
    let build = features("features,no-dev");
    assert!(build.contains("boneset v"), "{build}");
    assert!(
        !build.contains("test-support"),
        "a build of the service would have the failpoints: {build}"
    );
}
