//! `GET /v1/jobs/{id}/events`: Server-Sent Events. A `snapshot` (the job) first, then one
//! `progress` event per engine step, then one `terminal` event (the finished job), then the
//! stream ends. Event ids are the job's step numbers: reconnecting with `Last-Event-ID`
//! replays the steps missed since, after a fresh snapshot.

use super::auth::Caller;
use super::extract::ApiPath;
use super::AppState;
use crate::jobs::doc::job_document;
use crate::jobs::hub::{Event as HubEvent, JobChannel};
use crate::problem::Problem;
use crate::store::JobRecord;
use axum::extract::State;
use axum::http::HeaderMap;
use axum::response::sse::{Event, KeepAlive, Sse};
use futures_util::Stream;
use serde_json::{json, Value};
use std::convert::Infallible;
use std::sync::Arc;
use std::time::Duration;
use tokio::sync::mpsc;

/// How often a stream of a job not running here re-reads the store.
const POLL: Duration = Duration::from_millis(250);

/// `GET /v1/jobs/{id}/events`.
pub async fn stream(
    State(st): State<AppState>,
    caller: Caller,
    ApiPath(id): ApiPath<String>,
    headers: HeaderMap,
) -> Result<Sse<impl Stream<Item = Result<Event, Infallible>>>, Problem> {
    let job = st
        .rt
        .store
        .get_job(&caller.tenant, &id)
        .await?
        .ok_or_else(|| Problem::not_found("job", &id))?;
    let last_id = headers
        .get("last-event-id")
        .and_then(|v| v.to_str().ok())
        .and_then(|s| s.trim().parse::<u64>().ok());
    let (tx, rx) = mpsc::channel::<Event>(64);
    tokio::spawn(produce(st, caller.tenant, job, last_id, tx));
    let events =
        futures_util::stream::unfold(
            rx,
            |mut rx| async move { rx.recv().await.map(|e| (Ok(e), rx)) },
        );
    Ok(Sse::new(events).keep_alive(KeepAlive::new().interval(Duration::from_secs(15))))
}

fn data(v: &Value) -> String {
    v.to_string()
}

fn progress_event(seq: Option<u64>, v: Value) -> Event {
    let e = Event::default().event("progress").data(data(&v));
    match seq {
        Some(s) => e.id(s.to_string()),
        None => e,
    }
}

/// Whether a stream goes on after one round of following the job.
enum Flow {
    /// Keep following.
    Go,
    /// The stream is over: terminal event sent, job gone, or client gone.
    Stop,
}

/// Feed one client's stream; returns when the job is terminal or the client went away.
async fn produce(
    st: AppState,
    tenant: String,
    job: JobRecord,
    last_id: Option<u64>,
    tx: mpsc::Sender<Event>,
) {
    let send = |e: Event| {
        let tx = tx.clone();
        async move { tx.send(e).await.is_ok() }
    };
    let (mut ch, mut cursor, doc) = opening(&st, &job, last_id);
    if !send(
        Event::default()
            .event("snapshot")
            .id(cursor.to_string())
            .data(data(&doc)),
    )
    .await
    {
        return;
    }
    if job.status.is_terminal() {
        let _ = send(
            Event::default()
                .event("terminal")
                .id(cursor.to_string())
                .data(data(&doc)),
        )
        .await;
        return;
    }
    let mut last_progress = job.progress;
    loop {
        // Shutdown ends the streams so the server can drain; clients reconnect elsewhere.
        if st.rt.is_draining() || tx.is_closed() {
            return;
        }
        rebind_channel(&st, &job.id, &mut ch, &mut cursor);
        let flow = match &ch {
            Some(c) => follow_hub(&st, &tenant, &job.id, c, &mut cursor, &send).await,
            None => poll_store(&st, &tenant, &job.id, &tx, &mut last_progress, &send).await,
        };
        if let Flow::Stop = flow {
            return;
        }
    }
}

/// The snapshot a stream opens with and where it resumes: the job as stored, with the live
/// step of a run here, and the cursor no later than the client's `Last-Event-ID`.
fn opening(
    st: &AppState,
    job: &JobRecord,
    last_id: Option<u64>,
) -> (Option<Arc<JobChannel>>, u64, Value) {
    let ch: Option<Arc<JobChannel>> = st.rt.hub.get(&job.id);
    let mut doc = job_document(job);
    let mut cursor = 0;
    if let Some(c) = &ch {
        cursor = c.last_seq();
        if let (false, Some(s)) = (job.status.is_terminal(), c.last_step()) {
            doc["progress"] = json!(s.progress);
            doc["stage"] = json!(s.stage);
        }
    }
    if let Some(l) = last_id {
        cursor = cursor.min(l);
    }
    (ch, cursor, doc)
}

/// Keeps the stream on the run that is live here now: a run that started (or restarted)
/// here since is followed from the start of its log, and a run that ended here without a
/// terminal event (handed back) leaves the stream to follow the store.
fn rebind_channel(st: &AppState, id: &str, ch: &mut Option<Arc<JobChannel>>, cursor: &mut u64) {
    match st.rt.hub.get(id) {
        Some(now) if !ch.as_ref().is_some_and(|c| Arc::ptr_eq(c, &now)) => {
            *ch = Some(now);
            *cursor = 0;
        }
        Some(_) => {}
        None if ch.as_ref().is_some_and(|c| c.last_seq() <= *cursor) => *ch = None,
        None => {}
    }
}

/// One round of following a run here: send its log after `cursor`, then wait for more; the
/// store has the last word when the run went quiet (it may have been taken over elsewhere).
async fn follow_hub<F, Fut>(
    st: &AppState,
    tenant: &str,
    id: &str,
    c: &JobChannel,
    cursor: &mut u64,
    send: &F,
) -> Flow
where
    F: Fn(Event) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    for (seq, e) in c.events_after(*cursor) {
        *cursor = seq;
        match e {
            HubEvent::Progress(step) => {
                let v = json!({"status": "running", "done": step.done, "total": step.total, "stage": step.stage, "progress": step.progress});
                if !send(progress_event(Some(seq), v)).await {
                    return Flow::Stop;
                }
            }
            HubEvent::Terminal => {
                terminal(st, tenant, id, Some(seq), send).await;
                return Flow::Stop;
            }
        }
    }
    c.wait_after(*cursor, Duration::from_secs(2)).await;
    // The run may have been taken over elsewhere (lost lease): the store decides.
    if c.last_seq() == *cursor && store_terminal(st, tenant, id).await {
        terminal(st, tenant, id, Some(*cursor), send).await;
        return Flow::Stop;
    }
    Flow::Go
}

/// One round of following a job that runs on another replica (or waits): re-read the store
/// after a pause and pass on a changed progress or the terminal job.
async fn poll_store<F, Fut>(
    st: &AppState,
    tenant: &str,
    id: &str,
    tx: &mpsc::Sender<Event>,
    last_progress: &mut f64,
    send: &F,
) -> Flow
where
    F: Fn(Event) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    tokio::time::sleep(POLL).await;
    if tx.is_closed() {
        return Flow::Stop;
    }
    // The run may have started here during the sleep (and even finished: the hub
    // keeps its log a while); replay its log rather than skip to the store's end.
    if st.rt.hub.get(id).is_some() {
        return Flow::Go;
    }
    match st.rt.store.get_job(tenant, id).await {
        Ok(Some(j)) if j.status.is_terminal() => {
            let doc = job_document(&j);
            let _ = send(Event::default().event("terminal").data(data(&doc))).await;
            return Flow::Stop;
        }
        Ok(Some(j)) => {
            if j.progress != *last_progress && st.rt.hub.get(id).is_none() {
                *last_progress = j.progress;
                let v = json!({"status": j.status, "progress": j.progress, "stage": j.stage});
                if !send(progress_event(None, v)).await {
                    return Flow::Stop;
                }
            }
        }
        Ok(None) => return Flow::Stop,
        Err(e) => tracing::warn!(error = %e, "SSE: reading the job failed"),
    }
    Flow::Go
}

async fn store_terminal(st: &AppState, tenant: &str, id: &str) -> bool {
    matches!(st.rt.store.get_job(tenant, id).await, Ok(Some(j)) if j.status.is_terminal())
}

async fn terminal<F, Fut>(st: &AppState, tenant: &str, id: &str, seq: Option<u64>, send: &F)
where
    F: Fn(Event) -> Fut,
    Fut: std::future::Future<Output = bool>,
{
    // The store is written before the hub's terminal event, so this read is final.
    let doc = match st.rt.store.get_job(tenant, id).await {
        Ok(Some(j)) => job_document(&j),
        _ => json!({"id": id}),
    };
    let mut e = Event::default().event("terminal").data(data(&doc));
    if let Some(s) = seq {
        e = e.id(s.to_string());
    }
    let _ = send(e).await;
}
