//! The commit the evaluation binary is built from, for the tables it prints
//! (`BONESET_COMMIT`, see `src/inputs.rs`): `git rev-parse HEAD`, with `+changes` when the code
//! (crates/, src/, the manifests) differs from it; `unknown` without git (the image build has
//! no history). A `BONESET_COMMIT` set in the build's environment wins.

use std::path::Path;
use std::process::Command;

fn git(root: &Path, args: &[&str]) -> Option<std::process::Output> {
    Command::new("git")
        .arg("-C")
        .arg(root)
        .args(args)
        .output()
        .ok()
}

fn main() {
    println!("cargo:rerun-if-env-changed=BONESET_COMMIT");
    if let Ok(c) = std::env::var("BONESET_COMMIT") {
        println!("cargo:rustc-env=BONESET_COMMIT={c}");
        return;
    }
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let commit = git(&root, &["rev-parse", "HEAD"])
        .filter(|o| o.status.success())
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .filter(|c| c.len() == 40);
    let Some(commit) = commit else {
        println!("cargo:rustc-env=BONESET_COMMIT=unknown");
        return;
    };
    // The code the binary is compiled from, against the commit (tests and docs aside).
    let changed = git(
        &root,
        &[
            "diff",
            "--quiet",
            "HEAD",
            "--",
            "crates",
            "src",
            "Cargo.toml",
            "Cargo.lock",
        ],
    )
    .is_some_and(|o| o.status.code() == Some(1));
    let suffix = if changed { "+changes" } else { "" };
    println!("cargo:rustc-env=BONESET_COMMIT={commit}{suffix}");
    // Again when HEAD moves or the code changes.
    if let Some(o) = git(&root, &["rev-parse", "--git-dir", "--git-common-dir"]) {
        let text = String::from_utf8_lossy(&o.stdout).into_owned();
        for dir in text.lines() {
            let dir = if Path::new(dir).is_absolute() {
                Path::new(dir).to_path_buf()
            } else {
                root.join(dir)
            };
            for f in ["HEAD", "index", "packed-refs", "refs/heads"] {
                let p = dir.join(f);
                if p.exists() {
                    println!("cargo:rerun-if-changed={}", p.display());
                }
            }
        }
    }
    for p in ["crates", "src", "Cargo.toml", "Cargo.lock"] {
        println!("cargo:rerun-if-changed={}", root.join(p).display());
    }
}
