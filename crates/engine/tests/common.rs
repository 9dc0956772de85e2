//! Helpers shared by the engine's integration tests.
#![allow(dead_code)]

use boneset_engine::geometry::{from_rows, Rigid};
use boneset_engine::{Case, Reconstruction};

/// Load a shared example case and its ground truth transforms D (displaced = D original);
/// `None` when the shared folder is missing (skipped loudly, a failure under
/// `BONESET_REQUIRE_SHARED=1`).
pub fn example(name: &str) -> Option<(Case, std::collections::BTreeMap<String, Rigid>)> {
    let dir = boneset_testkit::shared_path(&format!("examples/{name}"))?;
    let loaded =
        boneset_io::load_case_dir(&dir.join("case"), &Default::default()).expect("example loads");
    let truth: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("truth.json")).unwrap()).unwrap();
    let mut d = std::collections::BTreeMap::new();
    for (id, f) in truth["fragments"].as_object().unwrap() {
        let rows: [[f64; 4]; 4] = serde_json::from_value(f["D"].clone()).unwrap();
        d.insert(id.clone(), from_rows(&rows));
    }
    Some((loaded.case, d))
}

/// Per fragment (mean displacement of its mesh vertices in mm, rotation in degrees) of the
/// best solution relative to the truth, as the shared example cases define it:
/// inv(T_s D_s) (T_f D_f) should be the identity.
pub fn errors(
    case: &Case,
    res: &Reconstruction,
    d: &std::collections::BTreeMap<String, Rigid>,
) -> Vec<(String, f64, f64)> {
    solution_errors(case, &res.solutions[0], &res.reference_fragment, d)
}

/// [`errors`] of any ranked solution `s`, with `r` the reference fragment.
pub fn solution_errors(
    case: &Case,
    s: &boneset_engine::Solution,
    r: &str,
    d: &std::collections::BTreeMap<String, Rigid>,
) -> Vec<(String, f64, f64)> {
    let ts = from_rows(&s.transforms[r]) * d[r];
    s.transforms
        .iter()
        .map(|(id, m)| {
            let e = ts.inverse() * (from_rows(m) * d[id]);
            let frag = case.fragments.iter().find(|f| &f.id == id).unwrap();
            let dinv = d[id].inverse();
            let n = frag.mesh.vertices.len() as f64;
            let disp = frag
                .mesh
                .vertices
                .iter()
                .map(|p| {
                    let o = dinv * p;
                    (e * o - o).norm()
                })
                .sum::<f64>()
                / n;
            (id.clone(), disp, e.rotation.angle().to_degrees())
        })
        .collect()
}

/// Move every fragment of `case` by its own rigid motion.
pub fn moved(case: &Case, motions: &[Rigid]) -> Case {
    let mut c = case.clone();
    for (f, m) in c.fragments.iter_mut().zip(motions) {
        for v in f.mesh.vertices.iter_mut() {
            *v = m * *v;
        }
        for l in f.fracture_lines.iter_mut() {
            for p in l.points.iter_mut() {
                *p = m * *p;
            }
        }
    }
    c
}

/// The two real humerus meshes of `shared/data/humerus` (O35, then U35); `None` when the
/// shared folder is missing (skipped loudly, a failure under `BONESET_REQUIRE_SHARED=1`).
pub fn humerus_meshes() -> Option<Vec<boneset_engine::Mesh>> {
    let dir = boneset_testkit::shared_path("data/humerus")?;
    Some(
        ["O35_M_humerus_right.stl", "U35_F_proximal_humerus.stl"]
            .iter()
            .map(|f| {
                boneset_io::read_mesh_file(&dir.join(f), &Default::default())
                    .expect("shared humerus mesh reads")
            })
            .collect(),
    )
}

/// Reconstruct a generated case with the default parameters (an engine error fails the test,
/// named by `label`) and score its best solution against the truth; also the warning codes
/// of the result and of that solution.
pub fn reconstruct_scored(
    c: &boneset_synth::SynthCase,
    label: &str,
) -> (
    Reconstruction,
    boneset_synth::score::CaseScore,
    Vec<boneset_engine::WarningCode>,
) {
    let res = boneset_engine::reconstruct(
        &c.case,
        &boneset_engine::Params::default(),
        &boneset_engine::NoProgress,
        &boneset_engine::CancelToken::new(),
    )
    .unwrap_or_else(|e| panic!("{label}: {e}"));
    let best = &res.solutions[0];
    let score = boneset_synth::score::Scorer::from_synth(c)
        .score(&best.transforms)
        .expect("scores");
    let codes = res
        .warnings
        .iter()
        .chain(&best.warnings)
        .map(|w| w.code)
        .collect();
    (res, score, codes)
}

/// Distance from `p` to a polyline (a loop when `closed`), mm.
pub fn dist_to_polyline(
    p: &nalgebra::Point3<f64>,
    line: &[nalgebra::Point3<f64>],
    closed: bool,
) -> f64 {
    let n = line.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    (0..segs)
        .map(|i| {
            let (a, b) = (line[i], line[(i + 1) % n]);
            let ab = b - a;
            let t = ((p - a).dot(&ab) / ab.norm_squared().max(1e-18)).clamp(0.0, 1.0);
            (p - (a + ab * t)).norm()
        })
        .fold(f64::INFINITY, f64::min)
}

/// Points at most 0.5 mm apart along a polyline, each with the length it stands for.
pub fn dense(line: &[nalgebra::Point3<f64>], closed: bool) -> Vec<(nalgebra::Point3<f64>, f64)> {
    let n = line.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    let mut out = Vec::new();
    for i in 0..segs {
        let (a, b) = (line[i], line[(i + 1) % n]);
        let len = (b - a).norm();
        let k = (len / 0.5).ceil().max(1.0) as usize;
        for j in 0..k {
            out.push((a + (b - a) * ((j as f64 + 0.5) / k as f64), len / k as f64));
        }
    }
    out
}
