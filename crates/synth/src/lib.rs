//! # boneset-synth
//!
//! Synthetic fractured proximal humeri with ground truth, so that boneset's reconstruction
//! engine can be tested and benchmarked without outside files.
//!
//! [`generate`] takes a [`SynthSpec`]: a bone ([`Source::Phantom`], a procedural humerus that
//! varies with the seed, or any watertight humerus mesh), the number of fragments (2-8), the
//! mesh kind (closed cortical shells, open outer patches, or CT-like solid fragments and
//! cortical shells made from voxels, see [`MeshKind`]), annotation and mesh noise, bone
//! loss, whether to leave a fragment out, and how the lines are clicked
//! ([`AnnotationSpec`]: click spacing, unannotated stretches, several or open lines). It returns a [`SynthCase`]: the engine's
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

pub mod annotation;
pub mod frame;
pub mod meshops;
pub mod phantom;
pub mod score;

mod ct;
mod volume;
pub use volume::{VolumeCase, VolumeDisplacement};
mod cut;
mod fracture;

pub use annotation::{AnnotationSpec, AnnotationTruth, LineTruth};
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
#[serde(rename_all = "snake_case")]
pub enum MeshKind {
    /// Closed cortical shells: outer surface, inner surface, fracture band.
    Shell,
    /// Open outer-surface patches whose boundary is the fracture.
    Open,
    /// CT-like solid fragments: the bone voxelised with the marrow filled, labelled by the
    /// fracture and meshed per fragment; a fracture face is a broad surface through
    /// the bone and the line runs along its edge on the outer surface.
    Solid,
    /// CT-like cortical shells: only the voxels within the cortical thickness of the outer
    /// surface, meshed per fragment; the line runs along the middle of the fracture band.
    CtShell,
}

impl MeshKind {
    /// Made from voxels (the CT-like kinds).
    pub fn is_ct(self) -> bool {
        matches!(self, MeshKind::Solid | MeshKind::CtShell)
    }

    /// The name used in `truth.json` and on the command line.
    pub fn as_str(self) -> &'static str {
        match self {
            MeshKind::Shell => "shell",
            MeshKind::Open => "open",
            MeshKind::Solid => "solid",
            MeshKind::CtShell => "ct_shell",
        }
    }
}

/// What to generate.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    /// The bone.
    pub source: Source,
    /// Number of fragments, 2 to 8: shaft + head, then the greater tuberosity, the lesser
    /// tuberosity, for 5 the greater tuberosity split in two, and for the comminuted 6 to 8 a
    /// head split (`head2`), the lesser tuberosity split (`lt2`) and a third greater
    /// tuberosity piece (`gt3`).
    pub fragments: usize,
    /// Shells or open patches.
    pub kind: MeshKind,
    /// Standard deviation (mm, per coordinate) of the noise added to each annotated line point.
    pub line_noise: f64,
    /// Standard deviation (mm, per coordinate) of the jitter added to each mesh vertex.
    pub mesh_noise: f64,
    /// Width (mm) of bone removed from every fragment along its fracture (0: none).
    pub bone_loss: f64,
    /// Voxel edge of the CT-like kinds, mm (0.4-1.0 for a clinical CT).
    pub voxel_size_mm: f64,
    /// Standard deviation of the CT-like kinds' Gaussian point spread, mm (0: none).
    pub point_spread_mm: f64,
    /// Leave one random non-shaft fragment out of the case (it stays in the truth, `missing`).
    pub drop_fragment: bool,
    /// How the fracture lines are clicked (sparse clicks, gaps, several or open lines). Its
    /// random draws come from a stream of their own, so the fracture, the poses and the meshes
    /// of a seed are the same whatever the annotation.
    pub annotation: AnnotationSpec,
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
            voxel_size_mm: 0.6,
            point_spread_mm: 0.0,
            drop_fragment: false,
            annotation: AnnotationSpec::default(),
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
    /// How its fracture lines were annotated (absent in older truth files; also kept for a
    /// missing fragment, whose lines were not uploaded).
    pub annotation: Option<AnnotationTruth>,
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
    /// Voxel edge of a CT-like case, mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub voxel_size_mm: Option<f64>,
    /// Gaussian point spread of a CT-like case, mm.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub point_spread_mm: Option<f64>,
    /// The fragment left out of the case, if any.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub dropped: Option<String>,
    /// How the lines were annotated.
    #[serde(default)]
    pub annotation: AnnotationSpec,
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
    #[serde(default, skip_serializing_if = "Option::is_none")]
    annotation: Option<AnnotationTruth>,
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
                            annotation: f.annotation.clone(),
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
                            annotation: f.annotation,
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
    /// Its outer-cortex surface points, original frame, before noise: the first vertices of
    /// its mesh for shells and open patches, the exact outer surface the voxels were made
    /// from for the CT-like kinds.
    pub outer_points: Vec<Point3<f64>>,
    /// Its fracture line before resampling and noise, original frame (closed loop, running
    /// counter-clockwise around the fragment's outer surface seen from outside).
    pub clean_line: Vec<Point3<f64>>,
    /// Its mesh before noise and displacement (original frame); for shells and open patches
    /// the first `outer_points.len()` vertices are the outer surface.
    pub mesh_original: Mesh,
    /// Voxels of the fragment (CT-like kinds; 0 otherwise).
    pub voxels: usize,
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
    /// The CT-like kinds' labelled voxels of the unbroken bone (piece index per voxel), from
    /// which [`SynthCase::volume_case`] makes a label map.
    grid: Option<ct::Grid>,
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

/// Length of a polyline, mm (closing segment included when `closed`).
pub fn polyline_length(line: &[Point3<f64>], closed: bool) -> f64 {
    let n = line.len();
    let segs = if closed { n } else { n.saturating_sub(1) };
    (0..segs)
        .map(|i| (line[(i + 1) % n] - line[i]).norm())
        .sum()
}

fn round_f32(p: &Point3<f64>) -> Point3<f64> {
    p.map(|c| c as f32 as f64)
}

fn round_line(p: &Point3<f64>) -> Point3<f64> {
    p.map(|c| (c * 1e4).round() / 1e4)
}

/// Generates one fractured humerus with its ground truth.
pub fn generate(spec: &SynthSpec) -> Result<SynthCase, SynthError> {
    validate(spec)?;
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    // The conditions' own stream: the same seed gives the same fracture and poses with or
    // without them, so conditions are compared on paired cases.
    let mut cond_rng = ChaCha8Rng::seed_from_u64(spec.seed ^ 0x9e37_79b9_7f4a_7c15);
    let (bone, source_name) = source_bone(&spec.source, &mut rng)?;
    let case_id = format!("{:012x}", rng.random::<u64>() & 0xffff_ffff_ffff);
    let thickness = rng.random_range(1.5..3.0);
    let fr = fracture::fracture(&mut rng, &bone, spec.fragments, spec.bone_loss)?;
    let dropped = if spec.drop_fragment {
        Some(rng.random_range(1..spec.fragments))
    } else {
        None
    };
    let gapped = gapped_fragments(spec, dropped, &mut cond_rng);
    let (ct, grid) = ct_meshes(spec, &fr, thickness)?;
    let maker = FragmentMaker {
        spec,
        thickness,
        ct: &ct,
        gapped: &gapped,
        dropped,
        mesh_normal: Normal::new(0.0, spec.mesh_noise).expect("finite sigma"),
    };
    let mut fragments = Vec::new();
    let mut case_fragments = Vec::new();
    let mut truth_frags = BTreeMap::new();
    for (i, piece) in fr.pieces.iter().enumerate() {
        let (truth, given, fragment) = maker.make(i, piece, &mut rng, &mut cond_rng);
        truth_frags.insert(piece.id.to_string(), truth);
        case_fragments.extend(given);
        fragments.push(fragment);
    }
    let truth = Truth {
        case_id: case_id.clone(),
        case_dir: "case".into(),
        original: "original.ply".into(),
        reference: "shaft".into(),
        fragments: truth_frags,
        source_attribution: spec.attribution.clone(),
        synth: Some(generation_info(spec, source_name, thickness, &fr, dropped)),
    };
    Ok(SynthCase {
        case: Case {
            id: case_id,
            fragments: case_fragments,
        },
        truth,
        original: fr.original,
        fragments,
        grid,
    })
}

/// Refuses a spec out of range before anything is drawn, so a bad request costs nothing and
/// says which setting is wrong.
fn validate(spec: &SynthSpec) -> Result<(), SynthError> {
    if !(2..=fracture::MAX_FRAGMENTS).contains(&spec.fragments) {
        return Err(SynthError::InvalidSpec(format!(
            "fragments must be 2 to {}, not {}",
            fracture::MAX_FRAGMENTS,
            spec.fragments
        )));
    }
    spec.annotation
        .validate()
        .map_err(SynthError::InvalidSpec)?;
    if spec.kind.is_ct() && !(0.2..=2.0).contains(&spec.voxel_size_mm) {
        return Err(SynthError::InvalidSpec(format!(
            "voxel_size_mm must be in [0.2, 2] mm, not {}",
            spec.voxel_size_mm
        )));
    }
    for (name, v, max) in [
        ("line_noise", spec.line_noise, 5.0),
        ("mesh_noise", spec.mesh_noise, 2.0),
        ("bone_loss", spec.bone_loss, 5.0),
        ("point_spread_mm", spec.point_spread_mm, 2.0),
    ] {
        if !(v.is_finite() && (0.0..=max).contains(&v)) {
            return Err(SynthError::InvalidSpec(format!(
                "{name} must be in [0, {max}] mm, not {v}"
            )));
        }
    }
    Ok(())
}

/// The bone to break in its frame, and the source's name for the truth: a phantom draws its
/// proportions first from the main stream, so it must be made before anything else is drawn.
fn source_bone(source: &Source, rng: &mut ChaCha8Rng) -> Result<(Bone, &'static str), SynthError> {
    Ok(match source {
        Source::Phantom => {
            let p = phantom::phantom(&PhantomParams::random(rng));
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
    })
}

/// Which fragments get an unannotated stretch (per fragment index), chosen among those in the
/// case from the conditions' stream so the fracture and poses stay those of the seed.
fn gapped_fragments(
    spec: &SynthSpec,
    dropped: Option<usize>,
    cond_rng: &mut ChaCha8Rng,
) -> Vec<bool> {
    let present: Vec<usize> = (0..spec.fragments)
        .filter(|&i| dropped != Some(i))
        .collect();
    let mut gapped = vec![false; spec.fragments];
    if spec.annotation.gap_fragments > 0.0 && spec.annotation.gap_fraction > 0.0 {
        let k = ((spec.annotation.gap_fragments * present.len() as f64).round() as usize)
            .clamp(1, present.len());
        let mut order = present.clone();
        for i in (1..order.len()).rev() {
            order.swap(i, cond_rng.random_range(0..=i));
        }
        for &i in &order[..k] {
            gapped[i] = true;
        }
    }
    gapped
}

/// The CT-like kinds' voxel-made fragment meshes and the labelled grid they came from (which
/// a volume case is made of); nothing for the other kinds.
fn ct_meshes(
    spec: &SynthSpec,
    fr: &fracture::Fractured,
    thickness: f64,
) -> Result<(Vec<ct::CtFragment>, Option<ct::Grid>), SynthError> {
    if spec.kind.is_ct() {
        let o = ct::CtOptions {
            voxel: spec.voxel_size_mm,
            point_spread: spec.point_spread_mm,
            solid: spec.kind == MeshKind::Solid,
            thickness,
            bone_loss: spec.bone_loss,
        };
        let (ct, grid) = ct::ct_fragments(fr, &o).map_err(SynthError::BadMesh)?;
        Ok((ct, Some(grid)))
    } else {
        Ok((Vec::new(), None))
    }
}

/// What every fragment of a case is made with: the spec and the case-wide draws.
struct FragmentMaker<'a> {
    spec: &'a SynthSpec,
    /// Cortical thickness of the shells, mm.
    thickness: f64,
    /// The CT-like meshes, per piece (empty for the other kinds).
    ct: &'a [ct::CtFragment],
    /// Per piece: its loop gets an unannotated stretch.
    gapped: &'a [bool],
    /// The piece left out of the case.
    dropped: Option<usize>,
    /// The mesh noise per coordinate.
    mesh_normal: Normal<f64>,
}

impl FragmentMaker<'_> {
    /// Piece `i` as the truth records it, as the engine gets it (none when dropped), and as
    /// scoring and tests see it. Draws its pose, mesh noise and clicks, in that order.
    fn make(
        &self,
        i: usize,
        piece: &fracture::Piece,
        rng: &mut ChaCha8Rng,
        cond_rng: &mut ChaCha8Rng,
    ) -> (FragmentTruth, Option<Fragment>, SynthFragment) {
        let spec = self.spec;
        let (mesh0, clean_line) = fragment_mesh(spec, piece, self.thickness, self.ct, i);
        // The scorer's points: the exact outer surface (a CT-like mesh's own vertices are
        // the voxel grid's, off it by up to half a voxel).
        let outer_points = if spec.kind.is_ct() {
            piece.outer.vertices.clone()
        } else {
            mesh0.vertices[..piece.outer.vertices.len()].to_vec()
        };
        let iso = random_pose(rng, &mesh0);
        let d = iso.to_homogeneous();
        let mesh = displaced_mesh(&mesh0, &iso, spec.mesh_noise, &self.mesh_normal, rng);
        let (lines, annotation_truth) =
            annotate_fragment(&clean_line, spec, self.gapped[i], rng, cond_rng);
        let fracture_lines: Vec<FractureLineInput> = lines
            .into_iter()
            .map(|(pts, closed)| FractureLineInput {
                points: pts.iter().map(|p| round_line(&(iso * p))).collect(),
                closed,
            })
            .collect();
        let missing = self.dropped == Some(i);
        let exts = ["stl", "ply", "obj"];
        let ext_offset = (spec.seed % 3) as usize;
        let mesh_file = format!("{}.{}", piece.id, exts[(i + ext_offset) % 3]);
        let truth = FragmentTruth {
            d,
            role: piece.role,
            area_obb_mm2: meshops::obb_area(&mesh0.vertices),
            missing,
            original_faces: Some(piece.original_faces),
            annotation: Some(annotation_truth),
        };
        let given = (!missing).then(|| Fragment {
            id: piece.id.to_string(),
            role: Some(piece.role),
            mesh,
            fracture_lines,
        });
        let fragment = SynthFragment {
            id: piece.id.to_string(),
            role: piece.role,
            d,
            missing,
            outer_points,
            clean_line,
            voxels: self.ct.get(i).map_or(0, |c| c.voxels),
            mesh_original: mesh0,
            mesh_file,
        };
        (truth, given, fragment)
    }
}

/// A fragment's mesh of the spec's kind, in the original frame and before noise, with its
/// clean fracture line (`ct`: the CT-like meshes, piece `i`'s among them).
fn fragment_mesh(
    spec: &SynthSpec,
    piece: &fracture::Piece,
    thickness: f64,
    ct: &[ct::CtFragment],
    i: usize,
) -> (Mesh, Vec<Point3<f64>>) {
    let (mesh0, clean_line) = match spec.kind {
        MeshKind::Shell => fracture::shell(piece, thickness),
        MeshKind::Open => fracture::open_patch(piece),
        MeshKind::Solid | MeshKind::CtShell => {
            // The exact fracture edge on the outer surface (solid) or the middle of the
            // cortex (shell), moved onto the voxel-made mesh as a user clicks on it.
            let depth = if spec.kind == MeshKind::Solid {
                0.0
            } else {
                0.5 * thickness
            };
            let index = meshops::SurfaceIndex::new(&ct[i].mesh);
            let line = piece
                .boundary
                .iter()
                .map(|&b| {
                    let p = piece.outer.vertices[b as usize] - piece.normals[b as usize] * depth;
                    index.closest(&p).0
                })
                .collect();
            (ct[i].mesh.clone(), line)
        }
    };
    // Vertices in order of first use, as an STL reader rebuilds them, so a case read back
    // from its files equals this one. The outer vertices stay first.
    let (mesh0, _) = meshops::submesh(&mesh0.vertices, &mesh0.triangles);
    (mesh0, clean_line)
}

/// The truth's displacement of a fragment: a uniformly random rotation about its vertex
/// centroid, then a shift of the centroid within a 150 mm ball.
fn random_pose(rng: &mut ChaCha8Rng, mesh0: &Mesh) -> Isometry3<f64> {
    let n = mesh0.vertices.len() as f64;
    let centre = Point3::from(
        mesh0
            .vertices
            .iter()
            .fold(Vector3::zeros(), |s, p| s + p.coords)
            / n,
    );
    let rot = random_rotation(rng);
    let shift = random_in_ball(rng, 150.0);
    Isometry3::from_parts(
        Translation3::from(centre.coords + shift - rot * centre.coords),
        rot,
    )
}

/// The mesh the engine gets: the vertices jittered by the mesh noise, moved by `iso` and
/// rounded to `f32` as a mesh file stores them.
fn displaced_mesh(
    mesh0: &Mesh,
    iso: &Isometry3<f64>,
    mesh_noise: f64,
    mesh_normal: &Normal<f64>,
    rng: &mut ChaCha8Rng,
) -> Mesh {
    let mut mesh = mesh0.clone();
    for p in &mut mesh.vertices {
        if mesh_noise > 0.0 {
            *p += Vector3::new(
                mesh_normal.sample(rng),
                mesh_normal.sample(rng),
                mesh_normal.sample(rng),
            );
        }
        *p = round_f32(&(*iso * *p));
    }
    mesh
}

/// A fragment's clicked lines (original frame) and what was clicked. The default annotation
/// always draws from the main stream (the cases it always gave); any other draws from the
/// conditions' stream, after the same main-stream draws.
fn annotate_fragment(
    clean_line: &[Point3<f64>],
    spec: &SynthSpec,
    gapped: bool,
    rng: &mut ChaCha8Rng,
    cond_rng: &mut ChaCha8Rng,
) -> (annotation::Lines, AnnotationTruth) {
    let default_line = annotation::annotate_closed(clean_line, spec.line_noise, rng);
    if spec.annotation.is_default() {
        let n = default_line.len();
        let lp = annotation::AnnotationTruth {
            loop_mm: polyline_length(clean_line, true),
            lines: vec![annotation::LineTruth {
                start_mm: 0.0,
                length_mm: polyline_length(clean_line, true),
                closed: true,
                points: n,
            }],
            gap_mm: 0.0,
        };
        (vec![(default_line, true)], lp)
    } else {
        annotation::annotate(
            clean_line,
            spec.line_noise,
            &spec.annotation,
            gapped,
            cond_rng,
        )
    }
}

/// The `synth` record of the truth: how the case was made.
fn generation_info(
    spec: &SynthSpec,
    source_name: &str,
    thickness: f64,
    fr: &fracture::Fractured,
    dropped: Option<usize>,
) -> GenerationInfo {
    GenerationInfo {
        seed: spec.seed,
        source: source_name.into(),
        kind: spec.kind,
        fragments: spec.fragments,
        line_noise: spec.line_noise,
        mesh_noise: spec.mesh_noise,
        bone_loss: spec.bone_loss,
        cortical_thickness_mm: thickness,
        attempts: fr.attempts,
        voxel_size_mm: spec.kind.is_ct().then_some(spec.voxel_size_mm),
        point_spread_mm: spec.kind.is_ct().then_some(spec.point_spread_mm),
        dropped: dropped.map(|i| fr.pieces[i].id.to_string()),
        annotation: spec.annotation.clone(),
    }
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
                mesh: Some(self.mesh_file(&f.id).to_string()),
                label: None,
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
