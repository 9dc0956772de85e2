//! # boneset-synth
//!
//! Synthetic fractured proximal humeri with ground truth, so that boneset's reconstruction
//! engine can be tested and benchmarked without outside files.
//!
//! [`generate`] takes a [`SynthSpec`]: a bone ([`Source::Phantom`], a procedural humerus that
//! varies with the seed, or any watertight humerus mesh), the number of fragments (2-5), the
//! mesh kind (closed cortical shells or open outer patches), annotation and mesh noise, bone
//! loss, and whether to leave a fragment out. It returns a [`SynthCase`]: the engine's
//! [`Case`] (every fragment moved by a random rigid transform), the [`Truth`] (those
//! transforms, `displaced = D · original`), the unbroken surface, and per fragment its
//! original-frame outer surface points for [`score`]. [`SynthCase::write`] writes the case
//! directory, `truth.json` and `original.ply` in the layout of `shared/examples`.
//!
//! The same seed gives the same case, bit for bit: one ChaCha stream, no threads.
//!
//! Conventions. The original frame is the bone frame ([`Anatomy`]). A fragment's fracture line
//! is its boundary loop, counter-clockwise around the fragment seen from outside: for an open
//! patch the patch boundary itself (as in `shared/examples/k4-open`, whose line points lie on
//! the surface within noise of the boundary), for a shell the outer boundary moved inward along
//! the surface normal by half the cortical thickness, i.e. the middle of the fracture band.
//! Annotation resamples it at irregular arc-length steps (log-uniform 0.6-3 mm, mean 1.5 mm)
//! and adds N(0, `line_noise`²) to each coordinate; mesh vertices get N(0, `mesh_noise`²).

#![warn(missing_docs)]

pub mod frame;
pub mod meshops;
pub mod phantom;
pub mod score;

mod cut;
mod fracture;

pub use frame::{prepare_mesh, Bone};
pub use phantom::{Phantom, PhantomParams};

use boneset_engine::{Case, FractureLineInput, Fragment, Mesh, Role};
use boneset_io::{encode_mesh, FractureLineSpec, FragmentSpec, Manifest, MeshFormat};
use nalgebra::{Isometry3, Matrix4, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use rand_chacha::rand_core::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal, StandardNormal};
use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;
use std::path::Path;

/// The format tag of `truth.json`.
pub const TRUTH_FORMAT: &str = "boneset-truth/1";

/// Where head, groove and tuberosities are, in the bone frame (`z` proximal along the shaft,
/// `x` lateral, `y = z × x`, origin on the shaft axis level with the head centre).
#[derive(Debug, Clone, PartialEq)]
pub struct Anatomy {
    /// Centre of the sphere fitted to the head.
    pub head_centre: Point3<f64>,
    /// Its radius, mm.
    pub head_radius: f64,
    /// Unit direction from the head centre to the middle of the articular surface.
    pub head_axis: Vector3<f64>,
    /// Distance from the head centre, along `head_axis`, of the plane of the articular margin
    /// (the anatomical neck), mm.
    pub rim_offset: f64,
    /// Angle of the bicipital groove about `z`, from `x` toward `y`, radians.
    pub groove_angle: f64,
    /// +1 when the greater tuberosity lies at increasing angles from the groove, -1 when at
    /// decreasing ones (the lesser tuberosity lies on the other side).
    pub gt_direction: f64,
}

/// The bone to break.
#[derive(Debug, Clone)]
pub enum Source {
    /// A procedural proximal humerus, its proportions drawn from the seed.
    Phantom,
    /// Any closed humerus surface mesh (mm; whole or proximal, cut end closed). Its frame is
    /// found automatically; a whole humerus is cropped to its proximal 15 cm or so.
    Mesh(Mesh),
    /// A bone already prepared by [`prepare_mesh`], to skip that work when generating many
    /// cases from one mesh.
    Bone(Box<Bone>),
}

/// The kind of fragment mesh written.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum MeshKind {
    /// Closed cortical shells: outer surface, inner surface, fracture band.
    Shell,
    /// Open outer-surface patches whose boundary is the fracture.
    Open,
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    /// The bone.
    pub source: Source,
    /// Number of fragments, 2 to 5: shaft + head, then the greater tuberosity, the lesser
    /// tuberosity, and for 5 the greater tuberosity split in two.
    pub fragments: usize,
    /// Shells or open patches.
    pub kind: MeshKind,
    /// Standard deviation (mm, per coordinate) of the noise added to each annotated line point.
    pub line_noise: f64,
    /// Standard deviation (mm, per coordinate) of the jitter added to each mesh vertex.
    pub mesh_noise: f64,
    /// Width (mm) of bone removed from every fragment along its fracture (0: none).
    pub bone_loss: f64,
    /// Leave one random non-shaft fragment out of the case (it stays in the truth, `missing`).
    pub drop_fragment: bool,
    /// The seed: everything random comes from it.
    pub seed: u64,
    /// Attribution of the source mesh, copied into `truth.json` (needed for CC BY meshes).
    pub attribution: Option<String>,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            source: Source::Phantom,
            fragments: 4,
            kind: MeshKind::Shell,
            line_noise: 0.3,
            mesh_noise: 0.1,
            bone_loss: 0.0,
            drop_fragment: false,
            seed: 0,
            attribution: None,
        }
    }
}

/// Why a case could not be generated or a file not read.
#[derive(Debug, thiserror::Error)]
pub enum SynthError {
    /// The spec is out of range.
    #[error("invalid synthesis spec: {0}")]
    InvalidSpec(String),
    /// The source mesh cannot be used.
    #[error("unusable bone mesh: {0}")]
    BadMesh(String),
    /// The humerus frame (axis, head) could not be found in the mesh.
    #[error("cannot find the humerus' frame: {0}")]
    FrameNotFound(String),
    /// No random fracture plan gave valid fragments.
    #[error("no valid fracture after {attempts} random draws (last: {reason}); try another seed or fewer fragments")]
    NoValidFracture {
        /// Draws made.
        attempts: usize,
        /// Why the last one failed.
        reason: String,
    },
    /// A file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The error.
        source: std::io::Error,
    },
    /// The case directory could not be written.
    #[error("cannot write the case: {0}")]
    Write(String),
    /// A truth file is malformed.
    #[error("bad truth file: {0}")]
    BadTruth(String),
}

fn io_err(path: &Path) -> impl FnOnce(std::io::Error) -> SynthError + '_ {
    move |source| SynthError::Io {
        path: path.display().to_string(),
        source,
    }
}

/// Ground truth of one fragment.
#[derive(Debug, Clone, PartialEq)]
pub struct FragmentTruth {
    /// Rigid transform with `displaced = D · original` (homogeneous column vectors): a
    /// uniformly random rotation about the fragment's centroid, then a shift of the centroid
    /// uniformly within a 150 mm ball.
    pub d: Matrix4<f64>,
    /// The fragment's role.
    pub role: Role,
    /// Product of the two longest sides of the fragment mesh's oriented bounding box, mm².
    pub area_obb_mm2: f64,
    /// True when the fragment was left out of the case.
    pub missing: bool,
    /// The fragment's faces `[start, end)` in `original.ply` (faces are grouped by fragment).
    pub original_faces: Option<[usize; 2]>,
}

/// How a case was made (informational; kept in `truth.json` under `synth`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerationInfo {
    /// The seed.
    pub seed: u64,
    /// `phantom` or `mesh`.
    pub source: String,
    /// Mesh kind.
    pub kind: MeshKind,
    /// Fragments generated (including a dropped one).
    pub fragments: usize,
    /// Line noise, mm.
    pub line_noise: f64,
    /// Mesh noise, mm.
    pub mesh_noise: f64,
    /// Bone loss, mm.
    pub bone_loss: f64,
    /// Cortical thickness of the shells, mm.
    pub cortical_thickness_mm: f64,
    /// Random fracture plans drawn until one was valid.
    pub attempts: usize,
}

/// The ground truth of a case, as in `truth.json`.
#[derive(Debug, Clone, PartialEq)]
pub struct Truth {
    /// The case id (also in the case's result document).
    pub case_id: String,
    /// Folder of the case, relative to the truth file.
    pub case_dir: String,
    /// File of the unbroken surface, relative to the truth file.
    pub original: String,
    /// The reference fragment (the shaft).
    pub reference: String,
    /// Per fragment id.
    pub fragments: BTreeMap<String, FragmentTruth>,
    /// Attribution of the source mesh.
    pub source_attribution: Option<String>,
    /// How it was generated, when known.
    pub synth: Option<GenerationInfo>,
}

#[derive(Serialize, Deserialize)]
struct FragmentTruthJson {
    #[serde(rename = "D")]
    d: [[f64; 4]; 4],
    role: Role,
    area_obb_mm2: f64,
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    missing: bool,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    original_faces: Option<[usize; 2]>,
}

#[derive(Serialize, Deserialize)]
struct TruthJson {
    format: String,
    case_id: String,
    case_dir: String,
    original: String,
    reference: String,
    fragments: BTreeMap<String, FragmentTruthJson>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    source_attribution: Option<String>,
    #[serde(default, skip_serializing_if = "Option::is_none")]
    synth: Option<GenerationInfo>,
}

/// Row-major nested arrays of a 4x4 matrix.
pub fn matrix_rows(m: &Matrix4<f64>) -> [[f64; 4]; 4] {
    let mut r = [[0.0; 4]; 4];
    for (i, row) in r.iter_mut().enumerate() {
        for (j, x) in row.iter_mut().enumerate() {
            *x = m[(i, j)];
        }
    }
    r
}

/// The 4x4 matrix of row-major nested arrays.
pub fn matrix_from_rows(r: &[[f64; 4]; 4]) -> Matrix4<f64> {
    Matrix4::from_fn(|i, j| r[i][j])
}

impl Truth {
    /// The `truth.json` document.
    pub fn to_json(&self) -> serde_json::Value {
        serde_json::to_value(self.file()).expect("truth serialises")
    }

    /// The `truth.json` text, keys in the order of `shared/examples`.
    pub fn to_json_string(&self) -> String {
        serde_json::to_string_pretty(&self.file()).expect("truth serialises")
    }

    fn file(&self) -> TruthJson {
        TruthJson {
            format: TRUTH_FORMAT.into(),
            case_id: self.case_id.clone(),
            case_dir: self.case_dir.clone(),
            original: self.original.clone(),
            reference: self.reference.clone(),
            fragments: self
                .fragments
                .iter()
                .map(|(k, f)| {
                    (
                        k.clone(),
                        FragmentTruthJson {
                            d: matrix_rows(&f.d),
                            role: f.role,
                            area_obb_mm2: f.area_obb_mm2,
                            missing: f.missing,
                            original_faces: f.original_faces,
                        },
                    )
                })
                .collect(),
            source_attribution: self.source_attribution.clone(),
            synth: self.synth.clone(),
        }
    }

    /// Parses a `truth.json` document (format `boneset-truth/1`).
    pub fn from_json(v: &serde_json::Value) -> Result<Truth, SynthError> {
        let t: TruthJson =
            serde_json::from_value(v.clone()).map_err(|e| SynthError::BadTruth(e.to_string()))?;
        if t.format != TRUTH_FORMAT {
            return Err(SynthError::BadTruth(format!(
                "format is `{}`, expected `{TRUTH_FORMAT}`",
                t.format
            )));
        }
        if !t.fragments.contains_key(&t.reference) {
            return Err(SynthError::BadTruth(format!(
                "reference `{}` is not among the fragments",
                t.reference
            )));
        }
        Ok(Truth {
            case_id: t.case_id,
            case_dir: t.case_dir,
            original: t.original,
            reference: t.reference,
            fragments: t
                .fragments
                .into_iter()
                .map(|(k, f)| {
                    (
                        k,
                        FragmentTruth {
                            d: matrix_from_rows(&f.d),
                            role: f.role,
                            area_obb_mm2: f.area_obb_mm2,
                            missing: f.missing,
                            original_faces: f.original_faces,
                        },
                    )
                })
                .collect(),
            source_attribution: t.source_attribution,
            synth: t.synth,
        })
    }
}

/// Reads a `truth.json` file.
pub fn read_truth(path: &Path) -> Result<Truth, SynthError> {
    let text = std::fs::read_to_string(path).map_err(io_err(path))?;
    let v: serde_json::Value =
        serde_json::from_str(&text).map_err(|e| SynthError::BadTruth(e.to_string()))?;
    Truth::from_json(&v)
}

/// One fragment of a generated case, with what scoring and tests need.
#[derive(Debug, Clone)]
pub struct SynthFragment {
    /// The id (`shaft`, `head`, `gt`, `lt`, `gtp`).
    pub id: String,
    /// Its role.
    pub role: Role,
    /// Rigid transform with `displaced = D · original`.
    pub d: Matrix4<f64>,
    /// Left out of the case.
    pub missing: bool,
    /// Its outer-cortex surface points (mesh vertices), original frame, before noise.
    pub outer_points: Vec<Point3<f64>>,
    /// Its fracture line before resampling and noise, original frame (closed loop, running
    /// counter-clockwise around the fragment's outer surface seen from outside).
    pub clean_line: Vec<Point3<f64>>,
    /// Its mesh before noise and displacement (original frame); the first
    /// `outer_points.len()` vertices are the outer surface.
    pub mesh_original: Mesh,
    /// File name of its mesh in the case directory.
    pub mesh_file: String,
}

/// A generated case.
#[derive(Debug, Clone)]
pub struct SynthCase {
    /// What the engine gets: displaced, noisy meshes and annotated lines.
    pub case: Case,
    /// The ground truth.
    pub truth: Truth,
    /// The unbroken outer surface in the original frame (faces grouped by fragment).
    pub original: Mesh,
    /// Per fragment (the dropped one included), in case order.
    pub fragments: Vec<SynthFragment>,
}

fn random_rotation<R: Rng>(rng: &mut R) -> UnitQuaternion<f64> {
    // Normalised 4D Gaussian: uniform on SO(3).
    loop {
        let q = Quaternion::new(
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
            StandardNormal.sample(rng),
        );
        if q.norm() > 1e-6 {
            return UnitQuaternion::from_quaternion(q);
        }
    }
}

fn random_in_ball<R: Rng>(rng: &mut R, r: f64) -> Vector3<f64> {
    loop {
        let v = Vector3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        );
        if v.norm_squared() <= 1.0 {
            return v * r;
        }
    }
}

/// Resamples a closed polyline at irregular arc-length steps (log-uniform 0.6-3 mm, like
/// clicks by hand) and adds Gaussian noise to every point.
fn annotate<R: Rng>(line: &[Point3<f64>], noise: f64, rng: &mut R) -> Vec<Point3<f64>> {
    let n = line.len();
    let mut cum = vec![0.0; n + 1];
    for i in 0..n {
        cum[i + 1] = cum[i] + (line[(i + 1) % n] - line[i]).norm();
    }
    let total = cum[n];
    let at = |s: f64| {
        let s = s.rem_euclid(total);
        let k = cum.partition_point(|&x| x <= s).clamp(1, n) - 1;
        let seg = (cum[k + 1] - cum[k]).max(1e-12);
        let t = ((s - cum[k]) / seg).clamp(0.0, 1.0);
        line[k] + (line[(k + 1) % n] - line[k]) * t
    };
    let normal = Normal::new(0.0, noise.max(0.0)).expect("finite sigma");
    let s0 = rng.random_range(0.0..total.min(3.0));
    let mut s = s0;
    let mut out = Vec::new();
    while s < s0 + total - 0.6 {
        let mut p = at(s);
        if noise > 0.0 {
            p += Vector3::new(normal.sample(rng), normal.sample(rng), normal.sample(rng));
        }
        out.push(p);
        s += (rng.random_range(0.6f64.ln()..3.0f64.ln())).exp();
    }
    out
}

fn round_f32(p: &Point3<f64>) -> Point3<f64> {
    p.map(|c| c as f32 as f64)
}

fn round_line(p: &Point3<f64>) -> Point3<f64> {
    p.map(|c| (c * 1e4).round() / 1e4)
}

/// Generates one fractured humerus with its ground truth.
pub fn generate(spec: &SynthSpec) -> Result<SynthCase, SynthError> {
    if !(2..=5).contains(&spec.fragments) {
        return Err(SynthError::InvalidSpec(format!(
            "fragments must be 2 to 5, not {}",
            spec.fragments
        )));
    }
    for (name, v, max) in [
        ("line_noise", spec.line_noise, 5.0),
        ("mesh_noise", spec.mesh_noise, 2.0),
        ("bone_loss", spec.bone_loss, 5.0),
    ] {
        if !(v.is_finite() && (0.0..=max).contains(&v)) {
            return Err(SynthError::InvalidSpec(format!(
                "{name} must be in [0, {max}] mm, not {v}"
            )));
        }
    }
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let (bone, source_name) = match &spec.source {
        Source::Phantom => {
            let p = phantom::phantom(&PhantomParams::random(&mut rng));
            (
                Bone {
                    mesh: p.mesh,
                    anatomy: p.anatomy,
                    input_to_frame: Isometry3::identity(),
                },
                "phantom",
            )
        }
        Source::Mesh(m) => (prepare_mesh(m, 1.5)?, "mesh"),
        Source::Bone(b) => ((**b).clone(), "mesh"),
    };
    let case_id = format!("{:012x}", rng.random::<u64>() & 0xffff_ffff_ffff);
    let thickness = rng.random_range(1.5..3.0);
    let fr = fracture::fracture(&mut rng, &bone, spec.fragments, spec.bone_loss)?;
    let dropped = if spec.drop_fragment {
        Some(rng.random_range(1..spec.fragments))
    } else {
        None
    };
    let exts = ["stl", "ply", "obj"];
    let ext_offset = (spec.seed % 3) as usize;
    let mesh_normal = Normal::new(0.0, spec.mesh_noise).expect("finite sigma");
    let mut fragments = Vec::new();
    let mut case_fragments = Vec::new();
    let mut truth_frags = BTreeMap::new();
    for (i, piece) in fr.pieces.iter().enumerate() {
        let (mesh0, clean_line) = match spec.kind {
            MeshKind::Shell => fracture::shell(piece, thickness),
            MeshKind::Open => fracture::open_patch(piece),
        };
        // Vertices in order of first use, as an STL reader rebuilds them, so a case read back
        // from its files equals this one. The outer vertices stay first.
        let (mesh0, _) = meshops::submesh(&mesh0.vertices, &mesh0.triangles);
        let n_outer = piece.outer.vertices.len();
        let n = mesh0.vertices.len() as f64;
        let centre = Point3::from(
            mesh0
                .vertices
                .iter()
                .fold(Vector3::zeros(), |s, p| s + p.coords)
                / n,
        );
        let rot = random_rotation(&mut rng);
        let shift = random_in_ball(&mut rng, 150.0);
        let iso = Isometry3::from_parts(
            Translation3::from(centre.coords + shift - rot * centre.coords),
            rot,
        );
        let d = iso.to_homogeneous();
        let mut mesh = mesh0.clone();
        for p in &mut mesh.vertices {
            if spec.mesh_noise > 0.0 {
                *p += Vector3::new(
                    mesh_normal.sample(&mut rng),
                    mesh_normal.sample(&mut rng),
                    mesh_normal.sample(&mut rng),
                );
            }
            *p = round_f32(&(iso * *p));
        }
        let line: Vec<Point3<f64>> = annotate(&clean_line, spec.line_noise, &mut rng)
            .iter()
            .map(|p| round_line(&(iso * p)))
            .collect();
        let missing = dropped == Some(i);
        let mesh_file = format!("{}.{}", piece.id, exts[(i + ext_offset) % 3]);
        truth_frags.insert(
            piece.id.to_string(),
            FragmentTruth {
                d,
                role: piece.role,
                area_obb_mm2: meshops::obb_area(&mesh0.vertices),
                missing,
                original_faces: Some(piece.original_faces),
            },
        );
        if !missing {
            case_fragments.push(Fragment {
                id: piece.id.to_string(),
                role: Some(piece.role),
                mesh,
                fracture_lines: vec![FractureLineInput {
                    points: line,
                    closed: true,
                }],
            });
        }
        fragments.push(SynthFragment {
            id: piece.id.to_string(),
            role: piece.role,
            d,
            missing,
            outer_points: mesh0.vertices[..n_outer].to_vec(),
            clean_line,
            mesh_original: mesh0,
            mesh_file,
        });
    }
    let truth = Truth {
        case_id: case_id.clone(),
        case_dir: "case".into(),
        original: "original.ply".into(),
        reference: "shaft".into(),
        fragments: truth_frags,
        source_attribution: spec.attribution.clone(),
        synth: Some(GenerationInfo {
            seed: spec.seed,
            source: source_name.into(),
            kind: spec.kind,
            fragments: spec.fragments,
            line_noise: spec.line_noise,
            mesh_noise: spec.mesh_noise,
            bone_loss: spec.bone_loss,
            cortical_thickness_mm: thickness,
            attempts: fr.attempts,
        }),
    };
    Ok(SynthCase {
        case: Case {
            id: case_id,
            fragments: case_fragments,
        },
        truth,
        original: fr.original,
        fragments,
    })
}

impl SynthCase {
    /// The `case.json` manifest of the case (format `boneset-case/1`, with `case_id`).
    pub fn manifest(&self) -> Manifest {
        let frags = self
            .case
            .fragments
            .iter()
            .map(|f| FragmentSpec {
                id: f.id.clone(),
                mesh: self.mesh_file(&f.id).to_string(),
                role: f.role,
                fracture_lines: f
                    .fracture_lines
                    .iter()
                    .map(|l| FractureLineSpec {
                        points: l.points.iter().map(|p| [p.x, p.y, p.z]).collect(),
                        closed: l.closed,
                    })
                    .collect(),
            })
            .collect();
        let mut m = Manifest::new(frags);
        m.case_id = Some(self.case.id.clone());
        m
    }

    fn mesh_file(&self, id: &str) -> &str {
        &self
            .fragments
            .iter()
            .find(|s| s.id == id)
            .expect("every case fragment is a synth fragment")
            .mesh_file
    }

    /// Writes `dir/case/` (case.json and one mesh per fragment, binary STL, binary PLY and OBJ
    /// mixed), `dir/truth.json` and `dir/original.ply` (binary PLY). Loading `dir/case` with
    /// `boneset_io::load_case_dir` gives back exactly [`SynthCase::case`].
    pub fn write(&self, dir: &Path) -> Result<(), SynthError> {
        let case_dir = dir.join(&self.truth.case_dir);
        let mut meshes = BTreeMap::new();
        for f in &self.case.fragments {
            let file = self.mesh_file(&f.id);
            let format = if file.ends_with(".stl") {
                MeshFormat::StlBinary
            } else if file.ends_with(".ply") {
                MeshFormat::PlyBinaryLittleEndian
            } else {
                MeshFormat::Obj
            };
            let bytes = encode_mesh(&f.mesh, format).map_err(io_err(&case_dir.join(file)))?;
            meshes.insert(file.to_string(), bytes);
        }
        boneset_io::write_case_dir(&case_dir, &self.manifest(), &meshes)
            .map_err(|e| SynthError::Write(e.to_string()))?;
        let truth = dir.join("truth.json");
        std::fs::write(&truth, self.truth.to_json_string()).map_err(io_err(&truth))?;
        let orig = dir.join(&self.truth.original);
        let bytes = encode_mesh(&self.original, MeshFormat::PlyBinaryLittleEndian)
            .map_err(io_err(&orig))?;
        std::fs::write(&orig, bytes).map_err(io_err(&orig))?;
        Ok(())
    }
}

#[cfg(test)]
mod tests;
