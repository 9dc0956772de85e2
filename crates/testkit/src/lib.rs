//! The optional inputs of boneset's test suites, in one place.
//!
//! Some tests need something outside the repository: the shared data folder beside it, a
//! PostgreSQL server, an Orthanc archive, an external tool such as the Khronos glTF
//! validator, or the right to mount a tmpfs. Locally a test whose input is missing *skips*:
//! it says so on stderr, loudly (`*** SKIPPED: ... ***`, written to the stderr handle so the
//! harness's output capture cannot swallow it), and passes. Under the input's REQUIRE switch
//! (`BONESET_REQUIRE_SHARED=1` and so on; CI sets every switch) a missing input fails the
//! test instead, so that a green run in CI means the test really ran.
//!
//! ```no_run
//! use boneset_testkit::{shared_path, skip, Input};
//!
//! let Some(dir) = shared_path("examples/k3-shell") else {
//!     return; // skipped loudly, or panicked under BONESET_REQUIRE_SHARED=1
//! };
//! if std::process::Command::new("node").arg("--version").output().is_err() {
//!     skip(Input::Tools, "node is not installed; the GLB was not validated");
//! }
//! # let _ = dir;
//! ```

#![warn(missing_docs)]

use std::fmt::Display;
use std::io::Write;
use std::path::PathBuf;

/// An input a test may find missing; each has its own REQUIRE switch.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Input {
    /// The shared data folder beside the repository (`../shared`: example cases, the real
    /// humerus meshes).
    Shared,
    /// A PostgreSQL server (`BONESET_TEST_POSTGRES_URL`, default `127.0.0.1:5432`).
    Postgres,
    /// Orthanc with its DICOMweb plugin, and dicom3tools' `dciodvfy`.
    Orthanc,
    /// External tools the tests run: node with the glTF validator of `tests/support`, the
    /// Python fixture writers (nibabel, pynrrd, highdicom), Debian's `promtool`.
    Tools,
    /// Mounting a small tmpfs (the full-disk tests; needs root).
    Tmpfs,
}

impl Input {
    /// Every input, for documentation and for checks that CI sets every switch.
    pub const ALL: [Input; 5] = [
        Input::Shared,
        Input::Postgres,
        Input::Orthanc,
        Input::Tools,
        Input::Tmpfs,
    ];

    /// The environment variable that, set to `1`, makes a missing input a failure.
    pub fn switch(self) -> &'static str {
        match self {
            Input::Shared => "BONESET_REQUIRE_SHARED",
            Input::Postgres => "BONESET_REQUIRE_POSTGRES",
            Input::Orthanc => "BONESET_REQUIRE_ORTHANC",
            Input::Tools => "BONESET_REQUIRE_TOOLS",
            Input::Tmpfs => "BONESET_REQUIRE_TMPFS",
        }
    }

    /// How to provide the input.
    fn remedy(self) -> &'static str {
        match self {
            Input::Shared => "put the shared data folder beside the repository",
            Input::Postgres => {
                "start PostgreSQL on 127.0.0.1:5432 or set BONESET_TEST_POSTGRES_URL"
            }
            Input::Orthanc => "install Debian's orthanc, orthanc-dicomweb and dicom3tools",
            Input::Tools => {
                "install what `.ci/run` installs in its tools phase (npm ci --prefix tests/support; pip nibabel, pynrrd, highdicom; apt prometheus for promtool)"
            }
            Input::Tmpfs => "run the tests as root",
        }
    }

    /// Whether the input's switch is set to `1`.
    pub fn required(self) -> bool {
        std::env::var(self.switch()).is_ok_and(|v| v == "1")
    }
}

/// The message a skip prints (and a required input panics with).
fn message(input: Input, why: &dyn Display) -> String {
    format!(
        "{why}; {} ({}=1 makes this a failure)",
        input.remedy(),
        input.switch()
    )
}

/// A test (or part of one) cannot run because `input` is missing, for the reason `why`:
/// panics when the input's switch is set, else prints `*** SKIPPED: ... ***` to stderr and
/// returns, and the caller goes on without it.
pub fn skip(input: Input, why: impl Display) {
    let msg = message(input, &why);
    if input.required() {
        panic!("{msg}");
    }
    // Straight to the stderr handle: the harness captures `eprintln!` of passing tests, and
    // a skip must be seen.
    let _ = writeln!(std::io::stderr(), "\n*** SKIPPED: {msg} ***\n");
}

/// [`skip`], then `None`: `return boneset_testkit::missing(Input::Tools, "...")`.
pub fn missing<T>(input: Input, why: impl Display) -> Option<T> {
    skip(input, why);
    None
}

/// The shared data folder beside the repository; it need not exist.
pub fn shared_root() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../../shared")
}

/// `relative` inside the shared data folder (`examples/k3-shell`, `data/humerus`), when it
/// exists; else [`skip`] with [`Input::Shared`] and `None`.
pub fn shared_path(relative: &str) -> Option<PathBuf> {
    let p = shared_root().join(relative);
    if p.exists() {
        Some(p)
    } else {
        missing(
            Input::Shared,
            format!("{} not found; the test did not use it", p.display()),
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_input_has_its_own_switch() {
        let mut switches: Vec<_> = Input::ALL.iter().map(|i| i.switch()).collect();
        switches.sort();
        switches.dedup();
        assert_eq!(switches.len(), Input::ALL.len());
        assert!(switches.iter().all(|s| s.starts_with("BONESET_REQUIRE_")));
    }

    /// CI must set every switch, or a missing input would pass there unseen.
    #[test]
    fn ci_sets_every_switch() {
        let ci = std::fs::read_to_string(
            PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../.ci/run"),
        )
        .expect(".ci/run is there");
        for input in Input::ALL {
            assert!(
                ci.contains(&format!("export {}=1", input.switch())),
                ".ci/run does not export {}=1",
                input.switch()
            );
        }
    }

    /// Both outcomes, whatever the environment of the run: the switch is set and cleared
    /// here (no other test of this crate reads it), then restored.
    #[test]
    fn a_missing_shared_path_skips_or_fails_by_its_switch() {
        let name = "no-such-folder-of-the-testkit";
        let saved = std::env::var_os(Input::Shared.switch());
        std::env::set_var(Input::Shared.switch(), "1");
        let required = std::panic::catch_unwind(|| shared_path(name));
        std::env::remove_var(Input::Shared.switch());
        let optional = std::panic::catch_unwind(|| shared_path(name));
        if let Some(v) = saved {
            std::env::set_var(Input::Shared.switch(), v);
        }
        let err = required.expect_err("required: a missing path panics");
        let text = err.downcast_ref::<String>().cloned().unwrap_or_default();
        assert!(
            text.contains(name) && text.contains("BONESET_REQUIRE_SHARED=1"),
            "{text}"
        );
        assert_eq!(optional.expect("not required: no panic"), None);
    }
}
