//! Temporary: the pipeline is being written.
use crate::*;

pub(crate) fn run(
    case: &Case,
    params: &Params,
    _progress: &dyn ProgressSink,
    cancel: &CancelToken,
) -> Result<Reconstruction, EngineError> {
    params.validate().map_err(EngineError::BadParameters)?;
    if cancel.is_cancelled() {
        return Err(EngineError::Cancelled);
    }
    Err(EngineError::TooFewFragments(format!("case {}: engine under construction", case.id)))
}
