//! The result document (`boneset-result/1`, see case-format.md): what the engine returns and
//! what the CLI and the HTTP API serve unchanged.

use serde::{Deserialize, Serialize};
use std::collections::BTreeMap;

/// The format tag of the result document.
pub const RESULT_FORMAT: &str = "boneset-result/1";

/// A row-major 4x4 rigid transform: fragment input coordinates to the reconstructed frame.
pub type Matrix4Rows = [[f64; 4]; 4];

/// The result of one reconstruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Reconstruction {
    /// Always [`RESULT_FORMAT`].
    pub format: String,
    /// The id of the case this result is for.
    pub case_id: String,
    /// The fragment whose transform is the identity in every solution.
    pub reference_fragment: String,
    /// Fragments left out of the reconstruction, with the reason.
    pub excluded_fragments: Vec<Excluded>,
    /// Warnings about the whole reconstruction (incomplete, ambiguous, inferred roles, ...).
    pub warnings: Vec<Warning>,
    /// Ranked solutions, best (smallest `frem`) first.
    pub solutions: Vec<Solution>,
    /// Figures about the run.
    pub stats: Stats,
    /// Per fragment id, the kind of mesh detected: `shell` (closed cortical layer), `solid`
    /// (closed, marrow filled, e.g. a threshold segmentation) or `open` (outer surface patch).
    #[serde(default)]
    pub mesh_kinds: BTreeMap<String, crate::MeshKind>,
    /// The bone lost along the fracture lines that every solution assumes.
    #[serde(default)]
    pub bone_loss: BoneLoss,
    /// The fracture lines the engine found on the meshes of fragments uploaded without
    /// them, in each fragment's uploaded coordinates (fragments with given lines are not
    /// listed: they were used as given).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub found_lines: Vec<FragmentLines>,
    /// The coordinate frame of the fragments' input coordinates, which the transforms map
    /// from and every point of the document is in. The engine does not know it (its input is
    /// meshes); the CLI and the service fill it in from the case. `None` in results from
    /// before it was stated.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame: Option<CoordinateFrame>,
}

/// What the fragments' input coordinates are: the frame the transforms map from.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct CoordinateFrame {
    /// Where the fragment surfaces came from: `meshes` (uploaded, used as given) or `volume`
    /// (extracted from a labelled volume, in its world coordinates).
    pub source: FrameSource,
    /// The anatomical axes: `RAS` (+x right, +y anterior, +z superior: NIfTI), `LPS` (+x
    /// left, +y posterior, +z superior: DICOM patient coordinates), or `unspecified` (the
    /// uploaded meshes' own axes, or a volume without an anatomical orientation).
    pub axes: String,
    /// Always `mm`.
    pub units: String,
    /// The DICOM Frame of Reference UID of these coordinates, when the case gives it (a
    /// SEG's, or the manifest's `study.frame_of_reference_uid`).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frame_of_reference_uid: Option<String>,
    /// The labelled volume's file name, for a volume case.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub volume: Option<String>,
}

/// Where a case's fragment surfaces came from (see [`CoordinateFrame::source`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum FrameSource {
    /// Meshes uploaded by the client.
    Meshes,
    /// Surfaces extracted from a labelled volume.
    Volume,
}

/// Where a fragment's fracture lines come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum LineSource {
    /// Annotated by the client (`fracture_lines` in case.json), used as given.
    Given,
    /// Found by the engine on the fragment's mesh.
    Extracted,
}

/// Every fragment's fracture lines of a case, given or found: what `boneset lines` prints and
/// `GET /v1/cases/{id}/fracture-lines` returns, for a viewer to draw on the uploaded meshes
/// and a client to correct and upload again as a new case.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LinesDocument {
    /// The case id.
    pub case_id: String,
    /// Per fragment, in upload order.
    pub fragments: Vec<FragmentLines>,
}

/// One fragment's fracture lines, as a front end draws them on its mesh.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FragmentLines {
    /// The fragment id.
    pub id: String,
    /// Given or found.
    pub source: LineSource,
    /// The mesh kind the lines were found on (found lines only).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mesh_kind: Option<crate::MeshKind>,
    /// The lines, in the fragment's uploaded coordinates.
    pub lines: Vec<LineDoc>,
    /// Why no line could be found (then `lines` is empty).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub error: Option<String>,
}

/// One fracture line.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LineDoc {
    /// Points `[x, y, z]`, mm.
    pub points: Vec<[f64; 3]>,
    /// A loop.
    pub closed: bool,
    /// How sure the engine is of a found line, 0-1 (absent for given lines): the fraction
    /// of it where the fracture surface was seen on both sides.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub confidence: Option<f64>,
}

/// The bone lost along the fracture lines (crushed cortex, impaction) that the solutions
/// assume: each contact is held open by this width on either side.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, Default)]
pub struct BoneLoss {
    /// Width lost on each side of every break, mm (a contact's `gap_mm` holds twice it).
    pub mm_per_side: f64,
    /// Where the width comes from.
    pub source: BoneLossSource,
    /// What the estimate tried on the best solution: per width (mm per side), the RMS
    /// distance across the contacts (mm) after refinement; the least is kept. Empty when the
    /// width was stated.
    #[serde(default)]
    pub residuals: Vec<[f64; 2]>,
}

/// Where [`BoneLoss::mm_per_side`] comes from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
pub enum BoneLossSource {
    /// The job's `bone_loss_mm` parameter.
    Stated,
    /// The width at which the contacts of the best solution fit best.
    Estimated,
    /// Not estimated (refinement off, or a result from before the estimate): none assumed.
    #[default]
    None,
}

/// A fragment that did not take part in the reconstruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Excluded {
    /// The fragment id.
    pub id: String,
    /// Why it was excluded, in words a user can act on.
    pub reason: String,
}

/// The stable, machine-readable codes of the warnings (serialised in snake_case).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum WarningCode {
    /// Fracture line is left without a partner where no other fragment is near: a piece is
    /// missing from the case (lost, not segmented, or excluded by area). Carries the stretches.
    IncompleteReconstruction,
    /// Another solution, different by more than the clinical cut-off on some fragment, scores
    /// within the noise of the best one.
    AmbiguousSolution,
    /// This solution barely beats the next different one.
    LowMargin,
    /// Some fragment's pose is not pinned within the clinical cut-off by its contacts (its
    /// uncertainty bound exceeds 5 mm or 10 degrees).
    UncertainPose,
    /// A fragment's role was inferred, not given.
    RoleInferred,
    /// A fragment was uploaded without fracture lines and the lines found on its mesh are
    /// unsure (a band or crease seen on one side only): check them (`found_lines`).
    FoundLinesUnsure,
    /// The fragments lie in place (as a segmentation leaves them) and the solution turns some
    /// fragment by more than a fracture in place is displaced: likely matched upside down.
    ImplausibleReduction,
}

impl WarningCode {
    /// The code as it appears in the result document.
    pub fn as_str(self) -> &'static str {
        match self {
            WarningCode::IncompleteReconstruction => "incomplete_reconstruction",
            WarningCode::AmbiguousSolution => "ambiguous_solution",
            WarningCode::LowMargin => "low_margin",
            WarningCode::UncertainPose => "uncertain_pose",
            WarningCode::RoleInferred => "role_inferred",
            WarningCode::FoundLinesUnsure => "found_lines_unsure",
            WarningCode::ImplausibleReduction => "implausible_reduction",
        }
    }
}

impl std::fmt::Display for WarningCode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.as_str())
    }
}

impl PartialEq<&str> for WarningCode {
    fn eq(&self, other: &&str) -> bool {
        self.as_str() == *other
    }
}

/// A warning with a stable machine-readable code and a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Warning {
    /// Stable code.
    pub code: WarningCode,
    /// What it means and what the user should look at.
    pub message: String,
    /// Where on the fracture lines the warning applies (the unexplained stretches of an
    /// incomplete reconstruction), so a front end can highlight them.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub stretches: Vec<Stretch>,
}

impl Warning {
    /// A warning from a code and a message.
    pub fn new(code: WarningCode, message: impl Into<String>) -> Self {
        Warning {
            code,
            message: message.into(),
            stretches: Vec::new(),
        }
    }
}

/// A stretch of one fragment's fracture line that has no partner on any other fragment and
/// no other fragment's surface near it in a solution: where a missing piece belongs.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Stretch {
    /// The fragment whose line it is.
    pub fragment: String,
    /// Which of the fragment's fracture lines (index into the manifest's `fracture_lines`).
    pub line: usize,
    /// Length along the line, mm.
    pub length_mm: f64,
    /// Its first, middle and last point, in the fragment's input (uploaded) coordinates.
    pub start: [f64; 3],
    /// See `start`.
    pub middle: [f64; 3],
    /// See `start`.
    pub end: [f64; 3],
}

/// How far a fragment's pose may be off in a solution, relative to the reference fragment.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Uncertainty {
    /// Bound on the mean displacement of the fragment's points, mm.
    pub mm: f64,
    /// Bound on its rotation, degrees.
    pub deg: f64,
}

/// One contact between two fragments in a solution: how long it is, how well it fits and the
/// gap across it (bone lost on either side, crushed cortex).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Contact {
    /// The two fragment ids, in case order.
    pub fragments: [String; 2],
    /// Length of fracture line in contact, mm (counted on both sides, halved).
    pub length_mm: f64,
    /// RMS distance across the contact, mm.
    pub rms_mm: f64,
    /// Estimated gap between the two fracture lines across the break, mm (0 when they touch).
    pub gap_mm: f64,
}

/// One complete reconstruction: a pose for every included fragment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Solution {
    /// 1-based rank.
    pub rank: usize,
    /// Fracture reconstruction error (Eq. 6), mm, after refinement.
    pub frem: f64,
    /// Per fragment id, its transform (the reference fragment is the identity).
    pub transforms: BTreeMap<String, Matrix4Rows>,
    /// The merge order that produced the solution, e.g. `((shaft,gt),head)`.
    pub merge_tree: String,
    /// Warnings about this solution.
    pub warnings: Vec<Warning>,
    /// Confidence in [0, 1]: how clearly this solution beats the next different one.
    pub confidence: f64,
    /// Length (mm) of fracture line with no partner on another fragment, per fragment.
    pub unmatched_line_mm: BTreeMap<String, f64>,
    /// The paper's frem (Eq. 6) over every line point, partnered or not, mm. `frem` above is
    /// taken over the partnered points only, so a missing piece is not scored as a bad fit.
    #[serde(default)]
    pub frem_all: f64,
    /// Fracture line with a partner, mm (each contact counted from both sides, halved).
    #[serde(default)]
    pub contact_mm: f64,
    /// Per fragment id (all but the reference), how far its pose may be off.
    #[serde(default)]
    pub uncertainty: BTreeMap<String, Uncertainty>,
    /// The contacts between fragments, with their estimated gaps.
    #[serde(default)]
    pub contacts: Vec<Contact>,
    /// Stretches of fracture line that no other fragment explains (see [`Stretch`]).
    #[serde(default)]
    pub unexplained_line: Vec<Stretch>,
    /// Absent for the engine's own solutions; set on a surgeon's adjustment saved as a new
    /// solution of the job.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub origin: Option<Origin>,
}

/// Where a saved adjustment came from: the solution it started from and what the surgeon did.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Origin {
    /// Always `adjustment`.
    pub kind: String,
    /// The rank of the solution the adjustment started from.
    pub from_rank: usize,
    /// Fragments whose transforms the surgeon edited.
    pub edited: Vec<String>,
    /// Fragments held fixed during the refinement (the reference fragment always is).
    pub locked: Vec<String>,
}

/// Figures about one run of the engine.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
pub struct Stats {
    /// Wall time of the engine, ms.
    pub elapsed_ms: u64,
    /// Number of pairwise reductions (Horn alignments of matching intervals) evaluated.
    pub pairwise_reductions: u64,
    /// Number of merged fracture lines computed.
    pub merges: u64,
    /// Number of fragments that took part.
    pub fragments: usize,
    /// The search mode used.
    pub search: String,
}
