//! Scoring a reconstruction against the ground truth.
//!
//! With D the true displacements and T a result's transforms (input coordinates to the
//! reconstructed frame), fragment f is where it belongs relative to the reference s when
//! `E_f = inv(T_s · D_s) · (T_f · D_f)` is the identity. Per fragment: the rotation angle of
//! E_f, the mean displacement `|E_f p - p|` of its outer surface points p (original frame), and
//! the paper's distance error: mean and SD of the distance from `E_f p` to the closest point of
//! the unbroken surface. Clinically acceptable (paper 3.3): every fragment within 5 mm mean
//! displacement and 10°.

use crate::meshops::SurfaceIndex;
use crate::{SynthCase, SynthError, Truth};
use boneset_engine::geometry::{self, Rigid};
use boneset_engine::{Mesh, Role};
use nalgebra::{Matrix3, Matrix4, Point3};
use std::collections::BTreeMap;

/// The clinical cut-off on the mean displacement, mm.
pub const MAX_DISPLACEMENT_MM: f64 = 5.0;
/// The clinical cut-off on the rotation, degrees.
pub const MAX_ROTATION_DEG: f64 = 10.0;

/// The errors of one fragment.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FragmentScore {
    /// Fragment id.
    pub id: String,
    /// Its role.
    pub role: Role,
    /// Rotation angle of the residual transform, degrees.
    pub rotation_deg: f64,
    /// Mean displacement of its outer surface points, mm.
    pub displacement_mm: f64,
    /// Mean distance of its reduced outer points to the unbroken surface, mm.
    pub distance_mean_mm: f64,
    /// Standard deviation of that distance, mm.
    pub distance_sd_mm: f64,
    /// Within 5 mm and 10°.
    pub acceptable: bool,
}

/// The errors of one reconstruction.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct CaseScore {
    /// The reference fragment.
    pub reference: String,
    /// Scored fragments (the reference too), in id order.
    pub fragments: Vec<FragmentScore>,
    /// Fragments left out of the case on purpose (`missing` in the truth): not scored.
    pub missing: Vec<String>,
    /// Fragments in the case that the result gives no transform for.
    pub unplaced: Vec<String>,
    /// Every fragment of the case placed, and each within the clinical cut-off.
    pub clinically_acceptable: bool,
}

/// Why a result cannot be scored.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ScoreError {
    /// The result has no transform for the truth's reference fragment.
    #[error("the result has no transform for the reference fragment `{0}`")]
    NoReference(String),
    /// A transform names a fragment the truth does not know.
    #[error("the result has a transform for `{0}`, which is not in the truth")]
    UnknownFragment(String),
    /// A transform has non-finite entries or is not rigid.
    #[error("the transform of `{0}` is not a finite rigid transform")]
    BadTransform(String),
    /// Scoring data is missing for a fragment.
    #[error("no surface points for fragment `{0}`")]
    NoPoints(String),
}

/// Scores results against one case's truth; holds the k-d tree of the unbroken surface.
pub struct Scorer {
    truth: Truth,
    surface: SurfaceIndex,
    points: BTreeMap<String, Vec<Point3<f64>>>,
}

/// A checked 4x4 matrix as the engine's rigid transform (re-orthonormalised: within the
/// 1e-3 that [`check_rigid`] allows, only rounding).
fn rigid(m: &Matrix4<f64>) -> Rigid {
    geometry::from_rows(&crate::matrix_rows(m))
}

fn check_rigid(id: &str, m: &Matrix4<f64>) -> Result<(), ScoreError> {
    let r = m.fixed_view::<3, 3>(0, 0);
    let ortho = (r.transpose() * r - Matrix3::identity()).abs().max();
    if m.iter().any(|x| !x.is_finite()) || ortho > 1e-3 || r.determinant() < 0.0 {
        return Err(ScoreError::BadTransform(id.to_string()));
    }
    Ok(())
}

impl Scorer {
    /// A scorer from the truth, the unbroken surface (original frame) and per fragment its
    /// outer-surface points (original frame).
    pub fn new(
        truth: &Truth,
        original: &Mesh,
        points: BTreeMap<String, Vec<Point3<f64>>>,
    ) -> Result<Scorer, SynthError> {
        if original.triangles.is_empty() {
            return Err(SynthError::BadMesh("the original surface is empty".into()));
        }
        Ok(Scorer {
            truth: truth.clone(),
            surface: SurfaceIndex::new(original),
            points,
        })
    }

    /// A scorer for a generated case (exact noise-free outer points).
    pub fn from_synth(case: &SynthCase) -> Scorer {
        let points = case
            .fragments
            .iter()
            .map(|f| (f.id.clone(), f.outer_points.clone()))
            .collect();
        Scorer::new(&case.truth, &case.original, points).expect("a generated case scores")
    }

    /// A scorer from `truth.json` and `original.ply` alone: each fragment's points are the
    /// vertices of its `original_faces` range (before any bone loss).
    pub fn from_original_faces(truth: &Truth, original: &Mesh) -> Result<Scorer, SynthError> {
        let mut points = BTreeMap::new();
        for (id, f) in &truth.fragments {
            let [a, b] = f.original_faces.ok_or_else(|| {
                SynthError::BadTruth(format!("fragment `{id}` has no original_faces"))
            })?;
            if a > b || b > original.triangles.len() {
                return Err(SynthError::BadTruth(format!(
                    "fragment `{id}`: original_faces [{a}, {b}) outside the {} faces",
                    original.triangles.len()
                )));
            }
            let mut ids: Vec<u32> = original.triangles[a..b].iter().flatten().copied().collect();
            ids.sort_unstable();
            ids.dedup();
            points.insert(
                id.clone(),
                ids.iter().map(|&i| original.vertices[i as usize]).collect(),
            );
        }
        Scorer::new(truth, original, points)
    }

    /// A scorer from a written case folder: `dir/truth.json` and the `original.ply` it names,
    /// with points from `original_faces` (see [`Scorer::from_original_faces`]).
    pub fn from_dir(dir: &std::path::Path) -> Result<Scorer, SynthError> {
        let truth = crate::read_truth(&dir.join("truth.json"))?;
        let original =
            boneset_io::read_mesh_file(&dir.join(&truth.original), &boneset_io::Limits::default())
                .map_err(|e| SynthError::BadMesh(e.to_string()))?;
        Scorer::from_original_faces(&truth, &original)
    }

    /// The truth this scorer holds.
    pub fn truth(&self) -> &Truth {
        &self.truth
    }

    /// Distance from `q` to the unbroken surface (closest point on the triangles around its
    /// nearest vertices).
    pub fn distance_to_original(&self, q: &Point3<f64>) -> f64 {
        self.surface.distance(q)
    }

    /// Scores one result: `transforms` maps fragment ids to row-major 4x4 transforms, as in
    /// the result document's `solutions[k].transforms`.
    pub fn score(
        &self,
        transforms: &BTreeMap<String, [[f64; 4]; 4]>,
    ) -> Result<CaseScore, ScoreError> {
        let t: BTreeMap<String, Matrix4<f64>> = transforms
            .iter()
            .map(|(k, v)| (k.clone(), crate::matrix_from_rows(v)))
            .collect();
        self.score_matrices(&t)
    }

    /// [`Scorer::score`] with nalgebra matrices.
    pub fn score_matrices(
        &self,
        transforms: &BTreeMap<String, Matrix4<f64>>,
    ) -> Result<CaseScore, ScoreError> {
        for (id, m) in transforms {
            if !self.truth.fragments.contains_key(id) {
                return Err(ScoreError::UnknownFragment(id.clone()));
            }
            check_rigid(id, m)?;
        }
        let s = &self.truth.reference;
        let ts = transforms
            .get(s)
            .ok_or_else(|| ScoreError::NoReference(s.clone()))?;
        let ref_inv = (rigid(ts) * rigid(&self.truth.fragments[s].d)).inverse();
        let mut out = CaseScore {
            reference: s.clone(),
            fragments: Vec::new(),
            missing: Vec::new(),
            unplaced: Vec::new(),
            clinically_acceptable: true,
        };
        for (id, ft) in &self.truth.fragments {
            if ft.missing {
                out.missing.push(id.clone());
                continue;
            }
            let Some(tf) = transforms.get(id) else {
                out.unplaced.push(id.clone());
                out.clinically_acceptable = false;
                continue;
            };
            let e = ref_inv * rigid(tf) * rigid(&ft.d);
            let pts = self
                .points
                .get(id)
                .filter(|p| !p.is_empty())
                .ok_or_else(|| ScoreError::NoPoints(id.clone()))?;
            let (mut disp, mut dsum, mut dsq) = (0.0, 0.0, 0.0);
            for p in pts {
                let q = e * p;
                disp += (q - p).norm();
                let d = self.distance_to_original(&q);
                dsum += d;
                dsq += d * d;
            }
            let n = pts.len() as f64;
            let mean = dsum / n;
            let rotation_deg = geometry::rotation_deg(&e);
            let displacement_mm = disp / n;
            let acceptable =
                displacement_mm < MAX_DISPLACEMENT_MM && rotation_deg < MAX_ROTATION_DEG;
            out.clinically_acceptable &= acceptable;
            out.fragments.push(FragmentScore {
                id: id.clone(),
                role: ft.role,
                rotation_deg,
                displacement_mm,
                distance_mean_mm: mean,
                distance_sd_mm: (dsq / n - mean * mean).max(0.0).sqrt(),
                acceptable,
            });
        }
        Ok(out)
    }

    /// The transforms of a perfect reconstruction with the reference fragment as identity:
    /// `T_f = D_s · inv(D_f)`.
    pub fn true_transforms(&self) -> BTreeMap<String, [[f64; 4]; 4]> {
        let ds = rigid(&self.truth.fragments[&self.truth.reference].d);
        self.truth
            .fragments
            .iter()
            .filter(|(_, f)| !f.missing)
            .map(|(id, f)| (id.clone(), geometry::to_rows(&(ds * rigid(&f.d).inverse()))))
            .collect()
    }
}
