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

/// A volume format the case is uploaded in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Format {
    /// The generator's own NIfTI-1 label map (RAS).
    Nifti,
    /// A 3D Slicer segmentation written by pynrrd (LPS).
    Nrrd,
    /// A DICOM SEG written by highdicom over a pydicom CT series (LPS).
    Seg,
}

impl Format {
    fn name(self) -> &'static str {
        match self {
            Format::Nifti => "nifti",
            Format::Nrrd => "nrrd",
            Format::Seg => "seg",
        }
    }

    /// The formats of `BONESET_VOLUME_FORMATS` (comma-separated names), all three by default.
    fn chosen() -> Vec<Format> {
        let all = [Format::Nifti, Format::Nrrd, Format::Seg];
        match std::env::var("BONESET_VOLUME_FORMATS") {
            Err(_) => all.to_vec(),
            Ok(v) => v
                .split(',')
                .map(|n| {
                    *all.iter()
                        .find(|f| f.name() == n.trim())
                        .unwrap_or_else(|| panic!("BONESET_VOLUME_FORMATS: unknown format {n:?}"))
                })
                .collect(),
        }
    }

    /// The world frame the format stores, as the result's `frame.axes` names it.
    fn axes(self) -> &'static str {
        match self {
            Format::Nifti => "RAS",
            Format::Nrrd | Format::Seg => "LPS",
        }
    }
}

struct Row {
    label: String,
    format: Format,
    fragments: usize,
    worst_mm: f64,
    worst_deg: f64,
    acceptable: bool,
    /// The job failed with a problem document (only allowed for the extra cases).
    refused: bool,
    warnings: Vec<String>,
    job_s: f64,
}

impl Row {
    /// Wrong, and nothing but `incomplete_reconstruction` said so (see the test's comment).
    fn silent(&self) -> bool {
        !self.refused
            && !self.acceptable
            && self
                .warnings
                .iter()
                .all(|w| w == "incomplete_reconstruction")
    }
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

/// A generated CT-like case, its label map written as NIfTI into a temporary folder.
struct Generated {
    case: boneset_synth::SynthCase,
    volume: boneset_synth::VolumeCase,
    dir: tempfile::TempDir,
}

fn generate(source: Source, fragments: usize, seed: u64) -> Generated {
    let spec = SynthSpec {
        source,
        fragments,
        kind: MeshKind::Solid,
        seed,
        ..Default::default()
    };
    let case = boneset_synth::generate(&spec).expect("a CT-like case");
    let volume = case
        .volume_case(&VolumeDisplacement {
            max_shift_mm: env_f64("BONESET_VOLUME_SHIFT_MM", 4.0),
            max_rotation_deg: env_f64("BONESET_VOLUME_ROTATION_DEG", 8.0),
            seed,
        })
        .expect("its label map");
    let dir = tempfile::tempdir().unwrap();
    volume.write(dir.path()).unwrap();
    Generated { case, volume, dir }
}

/// The upload of `g` in `format`: case.json and the volume file, or `None` when the
/// format's writer is missing (skipped loudly, a failure under BONESET_REQUIRE_TOOLS=1).
fn parts(g: &Generated, format: Format) -> Option<Parts> {
    let nifti = g.dir.path().join("case");
    let case_dir = if format == Format::Nifti {
        nifti
    } else {
        let out = g.dir.path().join(format.name());
        if !convert_volume(&nifti, format.name(), &out) {
            return None;
        }
        out
    };
    let manifest = std::fs::read(case_dir.join("case.json")).unwrap();
    let m: Value = serde_json::from_slice(&manifest).unwrap();
    let volume = m["volume"].as_str().expect("case.json names its volume");
    let bytes = std::fs::read(case_dir.join(volume)).unwrap();
    Some(vec![("manifest".into(), manifest), (volume.into(), bytes)])
}

/// `t` (volume frame to volume frame) in the generator's frame: the NIfTI's RAS is the
/// generator's; LPS is RAS turned half a turn about z (F = diag(-1, -1, 1)), so F t F.
fn to_generator_frame(t: [[f64; 4]; 4], axes: &str) -> [[f64; 4]; 4] {
    if axes == "RAS" {
        return t;
    }
    let f = [-1.0, -1.0, 1.0, 1.0];
    let mut out = t;
    for (r, row) in out.iter_mut().enumerate() {
        for (c, v) in row.iter_mut().enumerate() {
            *v *= f[r] * f[c];
        }
    }
    out
}

async fn run_case(
    c: &reqwest::Client,
    s: &Server,
    label: &str,
    g: &Generated,
    format: Format,
    must_succeed: bool,
) -> Option<Row> {
    let label = format!("{label} {}", format.name());
    let fragments = g.case.fragments.len();
    let parts = parts(g, format)?;
    let v = &g.volume;
    eprintln!(
        "{label}: {} x {} x {} voxels, {} bytes, voxels {:?}, {} overlapping left empty",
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
    let mut row = Row {
        label,
        format,
        fragments,
        worst_mm: f64::NAN,
        worst_deg: f64::NAN,
        acceptable: false,
        refused: false,
        warnings: Vec::new(),
        job_s,
    };
    if !must_succeed && j["status"] == "failed" {
        eprintln!(
            "{}: {fragments} fragments, REFUSED: {}",
            row.label, j["error"]["detail"]
        );
        row.refused = true;
        return Some(row);
    }
    assert_eq!(j["status"], "succeeded", "{}: {j}", row.label);
    let (st, result) = get_json(c, s, None, &format!("/v1/jobs/{jid}/result")).await;
    assert_eq!(st, 200, "{result}");
    score(g, &result, &mut row);
    Some(row)
}

/// The length of a line of `[x, y, z]` points, mm.
fn polyline_mm(points: &Value, closed: bool) -> f64 {
    let p: Vec<[f64; 3]> = serde_json::from_value(points.clone()).unwrap_or_default();
    let d = |a: &[f64; 3], b: &[f64; 3]| {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt()
    };
    let open: f64 = p.windows(2).map(|w| d(&w[0], &w[1])).sum();
    match (closed, p.first(), p.last()) {
        (true, Some(a), Some(b)) => open + d(b, a),
        _ => open,
    }
}

/// Checks the result's frame and found lines, and scores its best solution into `row`.
fn score(g: &Generated, result: &Value, row: &mut Row) {
    let label = &row.label;
    assert_eq!(
        result["frame"]["source"], "volume",
        "{label}: {}",
        result["frame"]
    );
    let axes = row.format.axes();
    assert_eq!(
        result["frame"]["axes"], axes,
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
    let mut ids: Vec<String> = g
        .volume
        .manifest
        .fragments
        .iter()
        .map(|f| f.id.clone())
        .collect();
    ids.sort_unstable();
    assert_eq!(found, ids, "{label}: found lines for every fragment");

    let best = &result["solutions"][0];
    let transforms: BTreeMap<String, [[f64; 4]; 4]> =
        serde_json::from_value::<BTreeMap<String, [[f64; 4]; 4]>>(best["transforms"].clone())
            .expect("transforms")
            .into_iter()
            .map(|(id, t)| (id, to_generator_frame(t, axes)))
            .collect();
    let points = g
        .case
        .fragments
        .iter()
        .map(|f| (f.id.clone(), f.outer_points.clone()))
        .collect();
    let scorer = Scorer::new(&g.volume.truth, &g.case.original, points).unwrap();
    let score = scorer.score(&transforms).expect("the best solution scores");
    row.warnings = warning_codes(&result["warnings"]);
    row.warnings.extend(warning_codes(&best["warnings"]));
    row.worst_mm = score
        .fragments
        .iter()
        .map(|f| f.displacement_mm)
        .fold(0.0, f64::max);
    row.worst_deg = score
        .fragments
        .iter()
        .map(|f| f.rotation_deg)
        .fold(0.0, f64::max);
    row.acceptable = score.clinically_acceptable;
    for f in &score.fragments {
        // What the result says about the fragment beside its true error: how much line it
        // has, how much of it is unmatched, and its uncertainty bound.
        let line_mm: f64 = result["found_lines"]
            .as_array()
            .into_iter()
            .flatten()
            .filter(|x| x["id"] == f.id.as_str())
            .flat_map(|x| x["lines"].as_array().cloned().unwrap_or_default())
            .map(|l| polyline_mm(&l["points"], l["closed"] == true))
            .sum();
        let bound = &best["uncertainty"][&f.id];
        eprintln!(
            "{label}:   {:<6} {:6.2} mm {:6.2} deg; line {line_mm:.0} mm, unmatched {} mm, bound {} mm {} deg",
            f.id,
            f.displacement_mm,
            f.rotation_deg,
            best["unmatched_line_mm"][&f.id],
            bound["mm"],
            bound["deg"]
        );
    }
    eprintln!(
        "{label}: {} fragments, worst {:.2} mm / {:.2} deg, {}, warnings {:?}, unplaced {:?}, upload to result {:.1} s",
        row.fragments,
        row.worst_mm,
        row.worst_deg,
        if row.acceptable { "within 5 mm / 10 deg" } else { "NOT within 5 mm / 10 deg" },
        row.warnings,
        score.unplaced,
        row.job_s
    );
}

/// Per format, at least 90 % of the cases within 5 mm / 10 degrees (the three above and
/// `BONESET_VOLUME_CASES` phantoms, 12 by default), and never a wrong pose without a pose
/// warning. Every case is uploaded in each format of `BONESET_VOLUME_FORMATS` (NIfTI as
/// generated, and the same label map rewritten as a Slicer .seg.nrrd by pynrrd and as a DICOM
/// SEG by highdicom; both in LPS, scored through the half turn to the generator's RAS).
/// Measured with 40 extra cases (NIfTI): 43 of 43 at the default displacement (4 mm, 8
/// degrees); at 20 degrees (`BONESET_VOLUME_ROTATION_DEG=20`) 40 of 43, every wrong pose
/// warned, 2 of the 40 good ones with a pose warning; at 30 degrees 36 of 43 (3 refused: a
/// small fragment's lines not found), every wrong pose warned, which this test then reports
/// as below 90 %.
#[tokio::test(flavor = "multi_thread")]
async fn a_labelled_volume_is_reconstructed_within_tolerance_or_warned() {
    let s = Server::start(&[], &[]);
    let c = client();
    let formats = Format::chosen();
    let mut cases = vec![
        (
            "phantom-3".to_string(),
            generate(Source::Phantom, 3, 11),
            true,
        ),
        (
            "phantom-4".to_string(),
            generate(Source::Phantom, 4, 12),
            true,
        ),
    ];
    if let Some(dir) = boneset_testkit::shared_path("data/humerus") {
        let mesh = boneset_io::read_mesh_file(
            &dir.join("U35_F_proximal_humerus.stl"),
            &Default::default(),
        )
        .expect("the shared humerus reads");
        let bone = boneset_synth::prepare_mesh(&mesh, 2.0).expect("its frame");
        cases.push((
            "U35-4".into(),
            generate(Source::Bone(Box::new(bone)), 4, 13),
            true,
        ));
    }
    let extra: usize = std::env::var("BONESET_VOLUME_CASES")
        .ok()
        .and_then(|v| v.parse().ok())
        .unwrap_or(12);
    let mut rows = Vec::new();
    let run = |label: String, g: Generated, must_succeed: bool| {
        let (c, s, formats) = (&c, &s, &formats);
        async move {
            let mut out = Vec::new();
            for &f in formats {
                out.extend(run_case(c, s, &label, &g, f, must_succeed).await);
            }
            out
        }
    };
    for (label, g, must) in cases {
        rows.extend(run(label, g, must).await);
    }
    for k in 0..extra {
        let fragments = 2 + k % 4;
        let seed = 100 + k as u64;
        let g = generate(Source::Phantom, fragments, seed);
        rows.extend(run(format!("phantom-{fragments}-s{seed}"), g, false).await);
    }
    report(&rows);
    // `incomplete_reconstruction` says a piece is missing; none is in these cases, and the
    // engine raises it on nearly every case whose lines it found (their unmatched stretches),
    // so it does not count as saying the pose may be wrong: a wrong pose needs a warning about
    // the pose or the solution (uncertain_pose, ambiguous_solution, low_margin, ...).
    for &f in &formats {
        let of: Vec<&Row> = rows.iter().filter(|r| r.format == f).collect();
        if of.is_empty() {
            continue;
        }
        let within = of.iter().filter(|r| r.acceptable).count();
        assert!(
            within as f64 >= MIN_WITHIN * of.len() as f64,
            "{}: {within} of {} within 5 mm / 10 deg, fewer than {:.0} %",
            f.name(),
            of.len(),
            100.0 * MIN_WITHIN
        );
    }
    for r in &rows {
        assert!(
            !r.silent(),
            "{}: a wrong pose ({:.2} mm / {:.2} deg) without a warning",
            r.label,
            r.worst_mm,
            r.worst_deg
        );
    }
}

/// The table of every case and, per format, the figures.
fn report(rows: &[Row]) {
    eprintln!(
        "case, format, fragments, worst mm, worst deg, within, refused, warnings, upload to result s"
    );
    for r in rows {
        eprintln!(
            "{}, {}, {}, {:.2}, {:.2}, {}, {}, {:?}, {:.1}",
            r.label,
            r.format.name(),
            r.fragments,
            r.worst_mm,
            r.worst_deg,
            r.acceptable,
            r.refused,
            r.warnings,
            r.job_s
        );
    }
    for f in [Format::Nifti, Format::Nrrd, Format::Seg] {
        let of: Vec<&Row> = rows.iter().filter(|r| r.format == f).collect();
        if of.is_empty() {
            eprintln!("{}: not run", f.name());
            continue;
        }
        let within = of.iter().filter(|r| r.acceptable).count();
        let refused = of.iter().filter(|r| r.refused).count();
        let silent: Vec<&str> = of
            .iter()
            .filter(|r| r.silent())
            .map(|r| r.label.as_str())
            .collect();
        let warned = of.iter().filter(|r| !r.warnings.is_empty()).count();
        let mut times: Vec<f64> = of.iter().map(|r| r.job_s).collect();
        times.sort_by(f64::total_cmp);
        eprintln!(
            "{}: {within} of {} within 5 mm / 10 deg, {refused} refused, {warned} with warnings, wrong with no pose warning: {silent:?}, median upload to result {:.1} s",
            f.name(),
            of.len(),
            times[times.len() / 2]
        );
    }
}
