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
