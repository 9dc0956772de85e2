//! `POST /v1/jobs/{id}/solutions/{rank}/adjust`: the surgeon's interactive adjustment, a thin
//! handler over `boneset_engine::adjust` (on the engine pool), optionally saved as a new
//! solution of the job.

use super::artifacts::{job_params, load_solution, with_case};
use super::auth::Caller;
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::problem::Problem;
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use boneset_engine::adjust::{adjust, Adjustment};
use boneset_engine::clinical::{measure, ClinicalMeasures};
use boneset_engine::result::Matrix4Rows;
use boneset_engine::EngineError;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};

/// Saving retries when another save of the same job came first.
const SAVE_ATTEMPTS: usize = 5;

/// The body of an adjustment.
#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct AdjustBody {
    /// Edited transforms (row-major 4x4, fragment input to the reconstructed frame) of the
    /// fragments the surgeon moved.
    #[serde(default)]
    pub transforms: BTreeMap<String, Matrix4Rows>,
    /// Fragments held where they are (edited or not).
    #[serde(default)]
    pub locked: BTreeSet<String>,
    /// Keep the adjustment as a new solution of the job.
    #[serde(default)]
    pub save: bool,
}

/// The answer to an adjustment.
#[derive(Debug, Serialize)]
pub struct AdjustDocument {
    /// Whether the adjustment was saved; its `solution.rank` is then its rank in the job.
    pub saved: bool,
    /// The refined transforms and solution figures, contacts and uncertainty.
    #[serde(flatten)]
    pub adjustment: Adjustment,
    /// The clinical measures of the adjusted solution.
    pub measures: ClinicalMeasures,
}

fn adjust_problem(e: &EngineError) -> Problem {
    let p = Problem::new(
        StatusCode::UNPROCESSABLE_ENTITY,
        "invalid-adjustment",
        "The adjustment cannot be made",
        e.to_string(),
    );
    match e {
        EngineError::BadFragment { fragment, .. } => p.with("fragment", fragment.as_str()),
        _ => p,
    }
}

/// `POST /v1/jobs/{id}/solutions/{rank}/adjust`.
pub async fn adjust_solution(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath((id, rank)): ApiPath<(String, String)>,
    ApiJson(body): ApiJson<AdjustBody>,
) -> Result<Json<AdjustDocument>, Problem> {
    // Fragment ids are at most 64 characters and a case has at most max_fragments of them:
    // anything longer names no fragment, refused before any work.
    let max = st.cfg.limits.max_fragments;
    if body.transforms.len() > max || body.locked.len() > max {
        return Err(Problem::invalid(
            "transforms",
            format!("a case has at most {max} fragments"),
        ));
    }
    let l = load_solution(&st, &caller.tenant, &id, &rank).await?;
    let params = job_params(&l)?;
    let rt = st.rt.clone();
    let result = l.result.clone();
    let from = l.solution.rank;
    let AdjustBody {
        transforms,
        locked,
        save,
    } = body;
    let (mut adjustment, measures) = with_case(&st, &l.case, move |case| {
        let a = rt
            .run_blocking_on_pool(|| adjust(&case, &params, &result, from, &transforms, &locked))?
            .map_err(|e| adjust_problem(&e))?;
        let m = measure(&case, &params, &a.solution.transforms)
            .map_err(|e| crate::jobs::engine_problem(&e))?;
        Ok((a, m))
    })
    .await?;
    if save {
        let mut stored = l.stored.clone();
        let mut doc = l.result.clone();
        for _ in 0..SAVE_ATTEMPTS {
            adjustment.solution.rank = doc.solutions.iter().map(|s| s.rank).max().unwrap_or(0) + 1;
            doc.solutions.push(adjustment.solution.clone());
            let text = serde_json::to_string(&doc).map_err(|_| Problem::internal())?;
            if st
                .rt
                .store
                .replace_result(&caller.tenant, &id, &stored.sha256, text)
                .await?
            {
                tracing::info!(target: "audit", action = "solution.saved", job_id = %id, tenant = %caller.tenant, rank = adjustment.solution.rank, from_rank = from, "adjustment saved");
                return Ok(Json(AdjustDocument {
                    saved: true,
                    adjustment,
                    measures,
                }));
            }
            // Another save came first: append after it.
            stored = st
                .rt
                .store
                .get_result(&caller.tenant, &id)
                .await?
                .ok_or_else(|| Problem::not_found("job", &id))?;
            doc = serde_json::from_str(&stored.body).map_err(|_| Problem::internal())?;
        }
        return Err(Problem::unavailable(
            "busy",
            "other adjustments of this job are being saved at the same time; retry",
            1,
        ));
    }
    Ok(Json(AdjustDocument {
        saved: false,
        adjustment,
        measures,
    }))
}
