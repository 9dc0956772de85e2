//! The whole loop from a labelled volume to a reconstruction, against the real `boneset
//! serve`: a generated CT-like fracture written as a NIfTI-1 label map with case.json naming
//! the `volume` and each fragment's `label` (no meshes, no lines: what a segmentation tool
//! hands over), fragments displaced moderately as in a patient (`SynthCase::volume_case`),
//! uploaded; a job runs; its result is in the volume's frame with the engine's found lines for
//! every fragment, and its best solution is scored against the truth: within 5 mm and 10
//! degrees for every fragment, or the result says the pose may be wrong (a warning other than
//! `incomplete_reconstruction`, see below). Never a silent wrong pose.
//!
//! Cases: phantoms (3 and 4 fragments) and, when `shared/data/humerus` is present, the real
//! U35 proximal humerus with 4 fragments (not run without it). `BONESET_VOLUME_CASES=N` runs N
//! more phantom cases (2-5 fragments) with the same assertions, except that a job refused
//! with a problem document is counted (refused) rather than failing the test, for the figures.

mod common;

use boneset_synth::score::Scorer;
use boneset_synth::{MeshKind, Source, SynthSpec, VolumeDisplacement};
use common::*;
use serde_json::Value;
use std::collections::BTreeMap;
use std::time::{Duration, Instant};

struct Row {
    label: String,
    fragments: usize,
    worst_mm: f64,
    worst_deg: f64,
    acceptable: bool,
    /// The job failed with a problem document (only allowed for the extra cases).
    refused: bool,
    warnings: Vec<String>,
    job_s: f64,
}

/// The fraction of the cases that must come back within 5 mm and 10 degrees.
const MIN_WITHIN: f64 = 0.9;

/// A number from the environment, or `default`.
fn env_f64(name: &str, default: f64) -> f64 {
    std::env::var(name)
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn warning_codes(v: &Value) -> Vec<String> {
    v.as_array()
        .map(|a| {
            a.iter()
                .map(|w| w["code"].as_str().unwrap_or("?").to_string())
                .collect()
        })
        .unwrap_or_default()
}

async fn run_case(
    c: &reqwest::Client,
    s: &Server,
    label: &str,
    source: Source,
    fragments: usize,
    seed: u64,
    must_succeed: bool,
) -> Row {
    let spec = SynthSpec {
        source,
        fragments,
        kind: MeshKind::Solid,
        seed,
        ..Default::default()
    };
    let case = boneset_synth::generate(&spec).expect("a CT-like case");
    let v = case
        .volume_case(&VolumeDisplacement {
            max_shift_mm: env_f64("BONESET_VOLUME_SHIFT_MM", 4.0),
            max_rotation_deg: env_f64("BONESET_VOLUME_ROTATION_DEG", 8.0),
            seed,
        })
        .expect("its label map");
    let tmp = tempfile::tempdir().unwrap();
    v.write(tmp.path()).unwrap();
    let case_dir = tmp.path().join("case");
    let manifest = std::fs::read(case_dir.join("case.json")).unwrap();
    let parts: Parts = vec![
        ("manifest".into(), manifest),
        (
            "labels.nii.gz".into(),
            std::fs::read(case_dir.join("labels.nii.gz")).unwrap(),
        ),
    ];
    eprintln!(
        "{label}: {} x {} x {} voxels, {} bytes gzipped, voxels {:?}, {} overlapping left empty",
        v.dims[0],
        v.dims[1],
        v.dims[2],
        parts[1].1.len(),
        v.voxels,
        v.overlap_voxels
    );
    let started = Instant::now();
    let id = upload_ok(c, s, None, &parts).await;
    let job = job_ok(c, s, None, &id).await;
    let jid = job["id"].as_str().unwrap();
    let j = wait_job(c, s, None, jid, Duration::from_secs(900), terminal).await;
    let job_s = started.elapsed().as_secs_f64();
    if !must_succeed && j["status"] == "failed" {
        eprintln!(
            "{label}: {fragments} fragments, REFUSED: {}",
            j["error"]["detail"]
        );
        return Row {
            label: label.to_string(),
            fragments,
            worst_mm: f64::NAN,
            worst_deg: f64::NAN,
            acceptable: false,
            refused: true,
            warnings: Vec::new(),
            job_s,
        };
    }
    assert_eq!(j["status"], "succeeded", "{label}: {j}");
    let (st, result) = get_json(c, s, None, &format!("/v1/jobs/{jid}/result")).await;
    assert_eq!(st, 200, "{result}");
    assert_eq!(
        result["frame"]["source"], "volume",
        "{label}: {}",
        result["frame"]
    );
    assert_eq!(
        result["frame"]["axes"], "RAS",
        "{label}: {}",
        result["frame"]
    );
    let mut found: Vec<&str> = result["found_lines"]
        .as_array()
        .expect("found_lines")
        .iter()
        .map(|f| f["id"].as_str().unwrap())
        .collect();
    found.sort_unstable();
    let mut ids: Vec<String> = v.manifest.fragments.iter().map(|f| f.id.clone()).collect();
    ids.sort_unstable();
    assert_eq!(found, ids, "{label}: found lines for every fragment");

    let best = &result["solutions"][0];
    let transforms: BTreeMap<String, [[f64; 4]; 4]> =
        serde_json::from_value(best["transforms"].clone()).expect("transforms");
    let points = case
        .fragments
        .iter()
        .map(|f| (f.id.clone(), f.outer_points.clone()))
        .collect();
    let scorer = Scorer::new(&v.truth, &case.original, points).unwrap();
    let score = scorer.score(&transforms).expect("the best solution scores");
    let mut warnings = warning_codes(&result["warnings"]);
    warnings.extend(warning_codes(&best["warnings"]));
    let worst_mm = score
        .fragments
        .iter()
        .map(|f| f.displacement_mm)
        .fold(0.0, f64::max);
    let worst_deg = score
        .fragments
        .iter()
        .map(|f| f.rotation_deg)
        .fold(0.0, f64::max);
    for f in &score.fragments {
        eprintln!(
            "{label}:   {:<6} {:6.2} mm {:6.2} deg",
            f.id, f.displacement_mm, f.rotation_deg
        );
    }
    eprintln!(
        "{label}: {fragments} fragments, worst {worst_mm:.2} mm / {worst_deg:.2} deg, {}, warnings {warnings:?}, unplaced {:?}, upload to result {job_s:.1} s",
        if score.clinically_acceptable { "within 5 mm / 10 deg" } else { "NOT within 5 mm / 10 deg" },
        score.unplaced
    );
    Row {
        label: label.to_string(),
        fragments,
        worst_mm,
        worst_deg,
        acceptable: score.clinically_acceptable,
        refused: false,
        warnings,
        job_s,
    }
}

/// At least 90 % of the cases within 5 mm / 10 degrees (the three above and
/// `BONESET_VOLUME_CASES` phantoms, 12 by default), and never a wrong pose without a pose
/// warning. Measured with 40 extra cases: 42 of 43 at the default displacement (4 mm, 8
/// degrees); at 20 degrees (`BONESET_VOLUME_ROTATION_DEG=20`) 37 of 43 with 2 wrong poses
/// without a pose warning, which this test then reports as a failure.
#[tokio::test(flavor = "multi_thread")]
async fn a_labelled_volume_is_reconstructed_within_tolerance_or_warned() {
    let s = Server::start(&[], &[]);
    let c = client();
    let mut rows = Vec::new();
    rows.push(run_case(&c, &s, "phantom-3", Source::Phantom, 3, 11, true).await);
    rows.push(run_case(&c, &s, "phantom-4", Source::Phantom, 4, 12, true).await);
    if let Some(dir) = boneset_testkit::shared_path("data/humerus") {
        let mesh = boneset_io::read_mesh_file(
            &dir.join("U35_F_proximal_humerus.stl"),
            &Default::default(),
        )
        .expect("the shared humerus reads");
        let bone = boneset_synth::prepare_mesh(&mesh, 2.0).expect("its frame");
        rows.push(run_case(&c, &s, "U35-4", Source::Bone(Box::new(bone)), 4, 13, true).await);
    }
    let extra: usize = std::env::var("BONESET_VOLUME_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    for k in 0..extra {
        let fragments = 2 + k % 4;
        let seed = 100 + k as u64;
        rows.push(
            run_case(
                &c,
                &s,
                &format!("phantom-{fragments}-s{seed}"),
                Source::Phantom,
                fragments,
                seed,
                false,
            )
            .await,
        );
    }
    eprintln!(
        "case, fragments, worst mm, worst deg, within, refused, warnings, upload to result s"
    );
    for r in &rows {
        eprintln!(
            "{}, {}, {:.2}, {:.2}, {}, {}, {:?}, {:.1}",
            r.label,
            r.fragments,
            r.worst_mm,
            r.worst_deg,
            r.acceptable,
            r.refused,
            r.warnings,
            r.job_s
        );
    }
    let refused = rows.iter().filter(|r| r.refused).count();
    let silent: Vec<&str> = rows
        .iter()
        .filter(|r| {
            !r.refused
                && !r.acceptable
                && r.warnings.iter().all(|w| w == "incomplete_reconstruction")
        })
        .map(|r| r.label.as_str())
        .collect();
    eprintln!("{refused} refused; wrong with no pose warning: {silent:?}");
    let within = rows.iter().filter(|r| r.acceptable).count();
    let warned = rows.iter().filter(|r| !r.warnings.is_empty()).count();
    let incomplete = rows
        .iter()
        .filter(|r| r.warnings.iter().any(|w| w == "incomplete_reconstruction"))
        .count();
    eprintln!(
        "{within} of {} within 5 mm / 10 deg; {warned} with warnings, {incomplete} of them incomplete_reconstruction (no piece is missing)",
        rows.len()
    );
    // `incomplete_reconstruction` says a piece is missing; none is in these cases, and the
    // engine raises it on nearly every case whose lines it found (their unmatched stretches),
    // so it does not count as saying the pose may be wrong: a wrong pose needs a warning about
    // the pose or the solution (uncertain_pose, ambiguous_solution, low_margin, ...).
    assert!(
        within as f64 >= MIN_WITHIN * rows.len() as f64,
        "{within} of {} within 5 mm / 10 deg, fewer than {:.0} %",
        rows.len(),
        100.0 * MIN_WITHIN
    );
    for r in &rows {
        let pose_warnings = r
            .warnings
            .iter()
            .filter(|w| *w != "incomplete_reconstruction")
            .count();
        assert!(
            r.refused || r.acceptable || pose_warnings > 0,
            "{}: a wrong pose ({:.2} mm / {:.2} deg) without a warning",
            r.label,
            r.worst_mm,
            r.worst_deg
        );
    }
}
