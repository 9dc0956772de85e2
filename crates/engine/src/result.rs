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
}

/// A fragment that did not take part in the reconstruction.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Excluded {
    /// The fragment id.
    pub id: String,
    /// Why it was excluded, in words a user can act on.
    pub reason: String,
}

/// A warning with a stable machine-readable code and a message for people.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Warning {
    /// Stable code, e.g. `incomplete_reconstruction`, `ambiguous_solution`.
    pub code: String,
    /// What it means and what the user should look at.
    pub message: String,
}

impl Warning {
    /// A warning from a code and a message.
    pub fn new(code: &str, message: impl Into<String>) -> Self {
        Warning {
            code: code.to_string(),
            message: message.into(),
        }
    }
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
