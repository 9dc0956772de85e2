//! # boneset-engine
//!
//! Pose-invariant reconstruction of proximal humerus fractures from the curvature of their
//! fracture lines in scale space (Vlachopoulos et al., Medical Image Analysis 2018), with the
//! departures from the paper that docs/method.md lists and explains.
//!
//! The engine is pure: no I/O, no async, no HTTP. [`reconstruct`] takes a validated
//! [`Case`], [`Params`], a [`ProgressSink`] and a [`CancelToken`] and returns a
//! [`Reconstruction`] (the result document) or an [`EngineError`].
//!
//! # The API
//!
//! - the input: [`Case`] and its parts ([`case`]), [`Params`] ([`params`]);
//! - the run: [`reconstruct`], its [`ProgressSink`] and [`CancelToken`] ([`progress`]);
//! - the fracture lines of fragments uploaded without them, found on their meshes
//!   ([`fracture_surface`]);
//! - the output: the result document [`Reconstruction`] ([`result`]);
//! - for the front ends: the surgeon's interactive adjustment ([`adjust`]), the clinical
//!   measures of a reduction ([`clinical`]), and the rigid transforms, normals and boxes the
//!   result and the exporters are made of ([`geometry`]).
//!
//! The stages of the method are private to the crate. A few are public but hidden from
//! these docs ([`#[doc(hidden)]`](https://doc.rust-lang.org/rustdoc/write-documentation/the-doc-attribute.html#hidden)),
//! for the engine's own benches, examples and stage tests only; they are no API and change
//! without notice.
//!
//! Where each section of the paper lives (files of `src/`):
//! - 2.3 fracture line resampling, orientation, sign vector: `fracture_line.rs`
//! - 2.4 scale-space curvature (Eq. 1-3): `scale_space.rs`
//! - 2.5 peaks, matching intervals, pairwise reduction (Eq. 4-5): `matching.rs`
//! - 2.6 merged fracture line: `merge.rs`
//! - 2.7 merge-order search, frem (Eq. 6), warnings: `search.rs`, `assembly.rs`
//! - beyond the paper, the outer cortex and the fragment's other side: `surface.rs`; the
//!   oriented contact ranking: `contacts.rs`; the final refinement over all contacts:
//!   `refine.rs`; bone lost along the lines: `bone_loss.rs`
//! - 3.2 fragment filtering and the reference fragment: `fragments.rs`
//! - beyond the paper, for fragments uploaded without lines, the lines found on the mesh:
//!   [`fracture_surface`]
//! - the order of the stages: `pipeline/mod.rs`; the ranking of the refined assemblies:
//!   `pipeline/ranking.rs`; the solutions with their bounds and warnings: `pipeline/solutions.rs`

#![warn(missing_docs)]

// The API.
pub mod adjust;
pub mod case;
pub mod clinical;
pub mod fracture_surface;
pub mod geometry;
pub mod params;
pub mod progress;
pub mod result;

// Stages the engine's benches, examples and stage tests (crates/engine/{benches,examples,
// tests}) reach into; no API.
#[doc(hidden)]
pub mod assembly;
#[doc(hidden)]
pub mod fracture_line;
#[doc(hidden)]
pub mod fragments;
#[doc(hidden)]
pub mod matching;
#[doc(hidden)]
pub mod merge;
#[doc(hidden)]
pub mod scale_space;
#[doc(hidden)]
pub mod search;

// Stages nothing outside the crate uses.
mod bone_loss;
mod contacts;
mod pipeline;
mod refine;
mod surface;

pub use case::{Case, FractureLineInput, Fragment, Mesh, Role};
pub use params::{Orientation, Params, Ranking, SearchMode, SignVector};
pub use progress::{CancelToken, NoProgress, ProgressSink, Stage};
pub use result::{
    BoneLoss, BoneLossSource, Contact, CoordinateFrame, Excluded, FragmentLines, FrameSource,
    LineDoc, LineSource, LinesDocument, Reconstruction, Solution, Stats, Stretch, Uncertainty,
    Warning, WarningCode, RESULT_FORMAT,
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
