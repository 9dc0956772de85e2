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
    let mut ch: Option<Arc<JobChannel>> = st.rt.hub.get(&job.id);
    let mut doc = job_document(&job);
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
        // A run that started (or restarted) here since: follow its log from the start.
        match st.rt.hub.get(&job.id) {
            Some(now) if !ch.as_ref().is_some_and(|c| Arc::ptr_eq(c, &now)) => {
                ch = Some(now);
                cursor = 0;
            }
            Some(_) => {}
            // The run here ended without a terminal event (handed back): follow the store.
            None if ch.as_ref().is_some_and(|c| c.last_seq() <= cursor) => ch = None,
            None => {}
        }
        match &ch {
            Some(c) => {
                for (seq, e) in c.events_after(cursor) {
                    cursor = seq;
                    match e {
                        HubEvent::Progress(step) => {
                            let v = json!({"status": "running", "done": step.done, "total": step.total, "stage": step.stage, "progress": step.progress});
                            if !send(progress_event(Some(seq), v)).await {
                                return;
                            }
                        }
                        HubEvent::Terminal => {
                            terminal(&st, &tenant, &job.id, Some(seq), &send).await;
                            return;
                        }
                    }
                }
                c.wait_after(cursor, Duration::from_secs(2)).await;
                // The run may have been taken over elsewhere (lost lease): the store decides.
                if c.last_seq() == cursor && store_terminal(&st, &tenant, &job.id).await {
                    terminal(&st, &tenant, &job.id, Some(cursor), &send).await;
                    return;
                }
            }
            None => {
                tokio::time::sleep(POLL).await;
                if tx.is_closed() {
                    return;
                }
                // The run may have started here during the sleep (and even finished: the hub
                // keeps its log a while); replay its log rather than skip to the store's end.
                if st.rt.hub.get(&job.id).is_some() {
                    continue;
                }
                match st.rt.store.get_job(&tenant, &job.id).await {
                    Ok(Some(j)) if j.status.is_terminal() => {
                        let doc = job_document(&j);
                        let _ = send(Event::default().event("terminal").data(data(&doc))).await;
                        return;
                    }
                    Ok(Some(j)) => {
                        if j.progress != last_progress && st.rt.hub.get(&job.id).is_none() {
                            last_progress = j.progress;
                            let v = json!({"status": j.status, "progress": j.progress, "stage": j.stage});
                            if !send(progress_event(None, v)).await {
                                return;
                            }
                        }
                    }
                    Ok(None) => return,
                    Err(e) => tracing::warn!(error = %e, "SSE: reading the job failed"),
                }
            }
        }
    }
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
