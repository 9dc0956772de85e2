//! `POST /v1/jobs/{id}/solutions/{rank}/adjust`: the surgeon's interactive adjustment, a thin
//! handler over `boneset_engine::adjust` (on the engine pool), optionally saved as a new
//! solution of the job.

use super::artifacts::{job_params, load_solution, with_case, Loaded};
use super::auth::Caller;
use super::extract::{ApiJson, ApiPath};
use super::AppState;
use crate::jobs::Runtime;
use crate::problem::Problem;
use crate::util::lock;
use axum::extract::State;
use axum::http::StatusCode;
use axum::Json;
use boneset_engine::adjust::{adjust_prepared, Adjustment, PreparedCase};
use boneset_engine::clinical::{measure, ClinicalMeasures};
use boneset_engine::result::Matrix4Rows;
use boneset_engine::{Case, EngineError, Params, Reconstruction};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeMap, BTreeSet};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

/// Cases kept prepared for adjustment, at most: each holds its meshes and their analysis in
/// memory.
const SESSIONS: usize = 4;
/// A prepared case not adjusted for this long is dropped (patient data does not linger in
/// memory after the surgeon has moved on).
const SESSION_IDLE: Duration = Duration::from_secs(600);

/// A case parsed and prepared for adjustment ([`PreparedCase`]): the surgeon's next nudges
/// of the same job skip reading the meshes and the per-fragment analysis, most of an
/// adjustment's time (benchmark `adjust`: 272 ms cold, 12.8 ms prepared, 5 fragments).
struct Session {
    case: Case,
    prepared: PreparedCase,
}

/// The prepared cases of this process, most recently used last; bounded in number and idle
/// time, dropped when their case is deleted here. Another replica prepares its own.
#[derive(Default)]
pub struct Sessions {
    inner: Mutex<Vec<Entry>>,
}

/// A session's key, its case id, when it was last used, and the session.
type Entry = (String, String, Instant, Arc<Session>);

impl Sessions {
    fn get(&self, key: &str) -> Option<Arc<Session>> {
        let mut v = lock(&self.inner);
        v.retain(|e| e.2.elapsed() < SESSION_IDLE);
        let i = v.iter().position(|e| e.0 == key)?;
        let mut e = v.remove(i);
        e.2 = Instant::now();
        let s = e.3.clone();
        v.push(e);
        Some(s)
    }

    fn put(&self, key: String, case_id: String, s: Arc<Session>) {
        let mut v = lock(&self.inner);
        v.retain(|e| e.0 != key && e.2.elapsed() < SESSION_IDLE);
        if v.len() >= SESSIONS {
            v.remove(0);
        }
        v.push((key, case_id, Instant::now(), s));
    }

    /// Drop the prepared copies of a deleted case.
    pub fn forget_case(&self, case_id: &str) {
        let mut v = lock(&self.inner);
        v.retain(|e| e.1 != case_id);
    }
}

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
    let from = l.solution.rank;
    let AdjustBody {
        transforms,
        locked,
        save,
    } = body;
    let session = session_for(&st, &caller.tenant, &l, &params).await?;
    let (adjustment, measures) = run_adjustment(
        st.rt.clone(),
        session,
        params,
        l.result.clone(),
        from,
        transforms,
        locked,
    )
    .await?;
    if save {
        return save_adjustment(&st, &caller.tenant, &id, &l, adjustment, measures).await;
    }
    Ok(Json(AdjustDocument {
        saved: false,
        adjustment,
        measures,
    }))
}

/// The prepared case to adjust: this process's session for the same case and parameters when
/// it has one (the surgeon's next nudge skips reading and analysing the meshes), otherwise a
/// new one, kept for the next.
async fn session_for(
    st: &AppState,
    tenant: &str,
    l: &Loaded,
    params: &Params,
) -> Result<Arc<Session>, Problem> {
    // The case and the parameters decide the preparation (the tenant keeps tenants apart
    // even where ids could meet).
    let key = serde_json::json!([tenant, l.case.id, l.case.manifest.sha256, params]).to_string();
    if let Some(s) = st.adjust_sessions.get(&key) {
        return Ok(s);
    }
    let (rt, params, result) = (st.rt.clone(), params.clone(), l.result.clone());
    let s = with_case(st, &l.case, move |case| {
        let prepared = rt
            .run_blocking_on_pool(|| PreparedCase::new(&case, &params, &result))?
            .map_err(|e| adjust_problem(&e))?;
        Ok(Arc::new(Session { case, prepared }))
    })
    .await?;
    st.adjust_sessions.put(key, l.case.id.clone(), s.clone());
    Ok(s)
}

/// The adjustment and its clinical measures, computed on the engine pool off the async
/// threads.
async fn run_adjustment(
    rt: Arc<Runtime>,
    session: Arc<Session>,
    params: Params,
    result: Reconstruction,
    from: usize,
    transforms: BTreeMap<String, Matrix4Rows>,
    locked: BTreeSet<String>,
) -> Result<(Adjustment, ClinicalMeasures), Problem> {
    tokio::task::spawn_blocking(move || {
        let s = &*session;
        let a = rt
            .run_blocking_on_pool(|| {
                adjust_prepared(
                    &s.prepared,
                    &s.case,
                    &params,
                    &result,
                    from,
                    &transforms,
                    &locked,
                )
            })?
            .map_err(|e| adjust_problem(&e))?;
        let m = measure(&s.case, &params, &a.solution.transforms)
            .map_err(|e| crate::jobs::engine_problem(&e))?;
        Ok::<_, Problem>((a, m))
    })
    .await
    .map_err(|_| Problem::internal())?
}

/// Appends the adjustment to the job's result as its next rank. The store replaces the result
/// only if it is still the one read, so concurrent saves each get their own rank: a save that
/// lost the race re-reads and appends after the winner, a few times before answering busy.
async fn save_adjustment(
    st: &AppState,
    tenant: &str,
    id: &str,
    l: &Loaded,
    mut adjustment: Adjustment,
    measures: ClinicalMeasures,
) -> Result<Json<AdjustDocument>, Problem> {
    let from = l.solution.rank;
    let mut stored = l.stored.clone();
    let mut doc = l.result.clone();
    for _ in 0..SAVE_ATTEMPTS {
        adjustment.solution.rank = doc.solutions.iter().map(|s| s.rank).max().unwrap_or(0) + 1;
        doc.solutions.push(adjustment.solution.clone());
        let text = serde_json::to_string(&doc).map_err(|_| Problem::internal())?;
        if st
            .rt
            .store
            .replace_result(tenant, id, &stored.sha256, text)
            .await?
        {
            tracing::info!(target: "audit", action = "solution.saved", job_id = %id, tenant = %tenant, rank = adjustment.solution.rank, from_rank = from, "adjustment saved");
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
            .get_result(tenant, id)
            .await?
            .ok_or_else(|| Problem::not_found("job", id))?;
        doc = serde_json::from_str(&stored.body).map_err(|_| Problem::internal())?;
    }
    Err(Problem::unavailable(
        "busy",
        "other adjustments of this job are being saved at the same time; retry",
        1,
    ))
}
