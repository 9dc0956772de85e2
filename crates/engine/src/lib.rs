//! # boneset-engine
//!
//! Pose-invariant reconstruction of proximal humerus fractures from the curvature of their
//! fracture lines in scale space (Vlachopoulos et al., Medical Image Analysis 2018), with the
//! improvements of `shared/design/method-notes.md`.
//!
//! The engine is pure: no I/O, no async, no HTTP. [`reconstruct`] takes a validated
//! [`Case`], [`Params`], a [`ProgressSink`] and a [`CancelToken`] and returns a
//! [`Reconstruction`] (the result document) or an [`EngineError`].
//!
//! Where each section of the paper lives:
//! - 2.3 fracture line resampling, orientation, sign vector: [`fracture_line`]
//! - 2.4 scale-space curvature (Eq. 1-3): [`scale_space`]
//! - 2.5 peaks, matching intervals, pairwise reduction (Eq. 4-5): [`matching`]
//! - 2.6 merged fracture line: [`merge`]
//! - 2.7 merge-order search, frem (Eq. 6), warnings: [`search`]
//! - beyond the paper, the final refinement over all contacts: [`refine`]; bone lost along
//!   the lines: [`bone_loss`]
//! - 3.2 fragment filtering and the reference fragment: [`fragments`]
//! - for the front ends: the surgeon's interactive adjustment [`adjust`] and the clinical
//!   measures of a reduction [`clinical`]

#![warn(missing_docs)]

pub mod adjust;
pub mod assembly;
pub mod bone_loss;
pub mod case;
pub mod clinical;
pub mod contacts;
pub mod fracture_line;
pub mod fragments;
pub mod geometry;
pub mod matching;
pub mod merge;
pub mod params;
pub mod progress;
pub mod refine;
pub mod result;
pub mod scale_space;
pub mod search;
pub mod surface;

pub use case::{Case, FractureLineInput, Fragment, Mesh, Role};
pub use params::{Orientation, Params, Ranking, SearchMode, SignVector};
pub use progress::{CancelToken, NoProgress, ProgressSink, Stage};
pub use result::{
    BoneLoss, BoneLossSource, Contact, CoordinateFrame, Excluded, FrameSource, Reconstruction,
    Solution, Stats, Stretch, Uncertainty, Warning, WarningCode, RESULT_FORMAT,
};
pub use surface::MeshKind;

/// Why a reconstruction could not produce a result.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum EngineError {
    /// The caller cancelled the run.
    #[error("the reconstruction was cancelled")]
    Cancelled,
    /// Fewer than two fragments remain after filtering by area.
    #[error("{0}")]
    TooFewFragments(String),
    /// More fragments take part than the search handles.
    #[error("{0}")]
    TooManyFragments(String),
    /// No pairwise reduction matched: nothing could be reconstructed.
    #[error("{0}")]
    NoMatch(String),
    /// A fragment's geometry cannot be used (for example a fracture line that collapses).
    #[error("fragment `{fragment}`: {message}")]
    BadFragment {
        /// The fragment id.
        fragment: String,
        /// What is wrong and what to do.
        message: String,
    },
    /// The parameters are out of range.
    #[error("{0}")]
    BadParameters(String),
}

/// Reconstruct a fractured bone: the engine's one entry point (used by the CLI, the service
/// and the evaluation alike).
///
/// The result does not depend on the number of Rayon threads, nor on where the fragments lie.
pub fn reconstruct(
    case: &Case,
    params: &Params,
    progress: &dyn ProgressSink,
    cancel: &CancelToken,
) -> Result<Reconstruction, EngineError> {
    pipeline::run(case, params, progress, cancel)
}

mod pipeline;
