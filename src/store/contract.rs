//! The `JobStore` contract as a test suite, generic over the implementation: every backend
//! runs exactly these checks, each as a test of its own (`contract_tests!(make_store)`).

use super::*;
use crate::util::{new_id, now_ms, sha256_hex};

const LEASE: Duration = Duration::from_secs(30);
const LIMITS: QueueLimits = QueueLimits {
    max_queued: 100,
    max_queued_per_tenant: 100,
};

fn case(tenant: &str) -> (CaseRecord, CaseBytes) {
    let manifest = format!("{{\"id\":\"{}\"}}", new_id("m")).into_bytes();
    let mesh = b"solid x\nendsolid x\n".to_vec();
    let rec = CaseRecord {
        id: new_id("case"),
        tenant: tenant.into(),
        created_at: now_ms(),
        fragments: vec!["a".into()],
        parameters: serde_json::json!({}),
        manifest: CaseFile {
            name: "manifest".into(),
            sha256: sha256_hex(&manifest),
            size: manifest.len() as u64,
        },
        files: vec![CaseFile {
            name: "a.stl".into(),
            sha256: sha256_hex(&mesh),
            size: mesh.len() as u64,
        }],
        labels: Labels::new(),
    };
    let bytes = CaseBytes {
        manifest,
        files: [("a.stl".to_string(), mesh)].into(),
    };
    (rec, bytes)
}

fn new_job(tenant: &str, case_id: &str) -> NewJob {
    NewJob {
        id: new_id("job"),
        tenant: tenant.into(),
        case_id: case_id.into(),
        parameters: serde_json::json!({"b_max": 5}),
        webhook: None,
        idempotency: None,
        labels: Labels::new(),
    }
}

async fn stored_case<S: JobStore>(s: &S, tenant: &str) -> CaseRecord {
    let (rec, bytes) = case(tenant);
    s.put_case(rec.clone(), bytes).await.unwrap();
    rec
}

async fn created<S: JobStore>(s: &S, job: NewJob) -> JobRecord {
    match s.create_job(job, LIMITS).await.unwrap() {
        CreateJob::Created(j) => j,
        other => panic!("expected Created, got {other:?}"),
    }
}

/// One `#[tokio::test]` per contract check, so that a failing check hides none of the others.
/// `$make` is an async fn taking the test's name and giving the store with a guard kept alive
/// for the test (its temporary directory, its scratch database), or `None` to skip (no
/// PostgreSQL server and `BONESET_REQUIRE_POSTGRES` unset). Every backend runs exactly these.
macro_rules! contract_tests {
    (@each $make:path; $($check:ident),*) => {
        $(
            #[tokio::test]
            async fn $check() {
                let Some((guard, store)) = $make(stringify!($check)).await else {
                    return;
                };
                $crate::store::contract::$check(&store).await;
                // The store first: its connections are closed before its database goes.
                drop(store);
                drop(guard);
            }
        )*
    };
    ($make:path) => {
        $crate::store::contract::contract_tests!(@each $make; cases_are_per_tenant, idempotency_replays_and_refuses_other_bodies, queue_bounds, claims_are_fifo_and_fenced, result_only_with_success, results_are_replaced_only_if_unchanged, cancel_queued_and_running, expired_leases_requeue_then_fail, release_hands_back, deletes_and_purge, dicom_deliveries, failed_dicom_pushes_are_requeued_once, webhook_deliveries, labels_are_stored_and_go_with_their_row, case_listings_page_and_filter, job_listings_page_and_filter);
    };
}
pub(crate) use contract_tests;

pub(crate) async fn cases_are_per_tenant<S: JobStore>(s: &S) {
    let (rec, bytes) = case("t1");
    s.put_case(rec.clone(), bytes.clone()).await.unwrap();
    let got = s
        .get_case("t1", &rec.id)
        .await
        .unwrap()
        .expect("own case visible");
    assert_eq!(got, rec);
    assert_eq!(s.read_case(&got).await.unwrap(), bytes);
    assert!(
        s.get_case("t2", &rec.id).await.unwrap().is_none(),
        "other tenant sees nothing"
    );
    assert_eq!(
        s.create_job(new_job("t2", &rec.id), LIMITS).await.unwrap(),
        CreateJob::CaseNotFound
    );
    assert_eq!(s.stats().await.unwrap().cases, 1);
}

pub(crate) async fn idempotency_replays_and_refuses_other_bodies<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let mut a = new_job("t1", &c.id);
    a.idempotency = Some(("k1".into(), "hash-a".into()));
    let first = created(s, a.clone()).await;
    let mut again = a.clone();
    again.id = new_id("job");
    assert_eq!(
        s.create_job(again.clone(), LIMITS).await.unwrap(),
        CreateJob::Replayed(first.clone())
    );
    again.idempotency = Some(("k1".into(), "hash-b".into()));
    assert_eq!(
        s.create_job(again.clone(), LIMITS).await.unwrap(),
        CreateJob::KeyReused
    );
    // Keys are per tenant.
    let c2 = stored_case(s, "t2").await;
    let mut other = new_job("t2", &c2.id);
    other.idempotency = Some(("k1".into(), "hash-a".into()));
    created(s, other).await;
    assert_eq!(s.stats().await.unwrap().jobs["queued"], 2);
}

pub(crate) async fn queue_bounds<S: JobStore>(s: &S) {
    let c1 = stored_case(s, "t1").await;
    let c2 = stored_case(s, "t2").await;
    let limits = QueueLimits {
        max_queued: 3,
        max_queued_per_tenant: 2,
    };
    for _ in 0..2 {
        assert!(matches!(
            s.create_job(new_job("t1", &c1.id), limits).await.unwrap(),
            CreateJob::Created(_)
        ));
    }
    assert_eq!(
        s.create_job(new_job("t1", &c1.id), limits).await.unwrap(),
        CreateJob::TenantQueueFull
    );
    assert!(matches!(
        s.create_job(new_job("t2", &c2.id), limits).await.unwrap(),
        CreateJob::Created(_)
    ));
    assert_eq!(
        s.create_job(new_job("t2", &c2.id), limits).await.unwrap(),
        CreateJob::QueueFull
    );
    // A claimed job no longer counts against the queue.
    s.claim("w", LEASE).await.unwrap().unwrap();
    assert!(matches!(
        s.create_job(new_job("t2", &c2.id), limits).await.unwrap(),
        CreateJob::Created(_)
    ));
}

pub(crate) async fn claims_are_fifo_and_fenced<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j1 = created(s, new_job("t1", &c.id)).await;
    let j2 = created(s, new_job("t1", &c.id)).await;
    let claim = s.claim("w1", LEASE).await.unwrap().unwrap();
    assert_eq!(claim.job.id, j1.id, "oldest first");
    assert_eq!(claim.attempt, 1);
    assert_eq!(claim.job.status, JobStatus::Running);
    assert!(claim.job.started_at.is_some());
    assert_eq!(
        s.heartbeat(&j1.id, 1, 0.5, Some("search"), LEASE)
            .await
            .unwrap(),
        Heartbeat::Renewed {
            cancel_requested: false
        }
    );
    let seen = s.get_job("t1", &j1.id).await.unwrap().unwrap();
    assert_eq!(
        (seen.progress, seen.stage.as_deref()),
        (0.5, Some("search"))
    );
    // A late heartbeat with less progress and no stage lowers nothing.
    s.heartbeat(&j1.id, 1, 0.3, None, LEASE).await.unwrap();
    let seen = s.get_job("t1", &j1.id).await.unwrap().unwrap();
    assert_eq!(
        (seen.progress, seen.stage.as_deref()),
        (0.5, Some("search")),
        "progress is raised, never lowered"
    );
    assert_eq!(
        s.heartbeat(&j1.id, 0, 0.6, None, LEASE).await.unwrap(),
        Heartbeat::Lost,
        "stale attempt fenced"
    );
    assert!(
        !s.finish(&j1.id, 7, Outcome::Canceled).await.unwrap(),
        "stale attempt cannot finish"
    );
    assert_eq!(s.claim("w2", LEASE).await.unwrap().unwrap().job.id, j2.id);
    assert!(s.claim("w3", LEASE).await.unwrap().is_none());
}

pub(crate) async fn result_only_with_success<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    assert!(s.get_result("t1", &j.id).await.unwrap().is_none());
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert!(s
        .finish(
            &j.id,
            claim.attempt,
            Outcome::Succeeded("{\"ok\":1}".into())
        )
        .await
        .unwrap());
    let job = s.get_job("t1", &j.id).await.unwrap().unwrap();
    assert_eq!((job.status, job.progress), (JobStatus::Succeeded, 1.0));
    assert!(job.finished_at.is_some());
    let r = s.get_result("t1", &j.id).await.unwrap().unwrap();
    assert_eq!(r.body, "{\"ok\":1}");
    assert_eq!(r.sha256, sha256_hex(b"{\"ok\":1}"));
    assert!(
        s.get_result("t2", &j.id).await.unwrap().is_none(),
        "tenant filter on results"
    );
    assert!(
        !s.finish(&j.id, claim.attempt, Outcome::Canceled)
            .await
            .unwrap(),
        "finished once"
    );

    let f = created(s, new_job("t1", &c.id)).await;
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    let problem = serde_json::json!({"type": "urn:boneset:problem:x", "status": 422});
    assert!(s
        .finish(&f.id, claim.attempt, Outcome::Failed(problem.clone()))
        .await
        .unwrap());
    let job = s.get_job("t1", &f.id).await.unwrap().unwrap();
    assert_eq!((job.status, job.error), (JobStatus::Failed, Some(problem)));
    assert!(s.get_result("t1", &f.id).await.unwrap().is_none());
}

pub(crate) async fn results_are_replaced_only_if_unchanged<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    let (v1, v2, v3) = ("{\"v\":1}", "{\"v\":2}", "{\"v\":3}");
    let old = sha256_hex(v1.as_bytes());
    assert!(
        !s.replace_result("t1", &j.id, &old, v2.into())
            .await
            .unwrap(),
        "no result yet"
    );
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert!(s
        .finish(&j.id, claim.attempt, Outcome::Succeeded(v1.into()))
        .await
        .unwrap());
    assert!(
        !s.replace_result("t2", &j.id, &old, v2.into())
            .await
            .unwrap(),
        "another tenant cannot replace it"
    );
    assert!(s
        .replace_result("t1", &j.id, &old, v2.into())
        .await
        .unwrap());
    let r = s.get_result("t1", &j.id).await.unwrap().unwrap();
    assert_eq!((r.body.as_str(), r.sha256), (v2, sha256_hex(v2.as_bytes())));
    assert!(
        !s.replace_result("t1", &j.id, &old, v3.into())
            .await
            .unwrap(),
        "a stale expected hash is refused"
    );
    assert_eq!(s.get_result("t1", &j.id).await.unwrap().unwrap().body, v2);
    assert_eq!(s.delete_job("t1", &j.id).await.unwrap(), Deleted::Yes);
}

pub(crate) async fn cancel_queued_and_running<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let running = created(s, new_job("t1", &c.id)).await;
    let queued = created(s, new_job("t1", &c.id)).await;
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(
        s.request_cancel("t2", &queued.id).await.unwrap(),
        CancelOutcome::NotFound
    );
    match s.request_cancel("t1", &queued.id).await.unwrap() {
        CancelOutcome::Canceled(j) => assert_eq!(j.status, JobStatus::Canceled),
        o => panic!("{o:?}"),
    }
    assert!(
        s.claim("w", LEASE).await.unwrap().is_none(),
        "a canceled job is never claimed"
    );
    match s.request_cancel("t1", &running.id).await.unwrap() {
        CancelOutcome::Requested(j) => {
            assert!(j.cancel_requested && j.status == JobStatus::Running)
        }
        o => panic!("{o:?}"),
    }
    assert_eq!(
        s.heartbeat(&running.id, claim.attempt, 0.1, None, LEASE)
            .await
            .unwrap(),
        Heartbeat::Renewed {
            cancel_requested: true
        }
    );
    assert!(s
        .finish(&running.id, claim.attempt, Outcome::Canceled)
        .await
        .unwrap());
    assert!(matches!(
        s.request_cancel("t1", &running.id).await.unwrap(),
        CancelOutcome::AlreadyFinished(_)
    ));
}

pub(crate) async fn expired_leases_requeue_then_fail<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    let first = s.claim("w1", Duration::ZERO).await.unwrap().unwrap();
    tokio::time::sleep(Duration::from_millis(5)).await;
    assert_eq!(
        s.requeue_expired(2).await.unwrap(),
        vec![Expired {
            job_id: j.id.clone(),
            now: JobStatus::Queued
        }]
    );
    assert_eq!(
        s.get_job("t1", &j.id).await.unwrap().unwrap().status,
        JobStatus::Queued
    );
    let second = s.claim("w2", Duration::ZERO).await.unwrap().unwrap();
    assert_eq!(second.attempt, first.attempt + 1);
    assert!(
        !s.finish(&j.id, first.attempt, Outcome::Succeeded("{}".into()))
            .await
            .unwrap(),
        "old worker fenced"
    );
    tokio::time::sleep(Duration::from_millis(5)).await;
    assert_eq!(
        s.requeue_expired(2).await.unwrap(),
        vec![Expired {
            job_id: j.id.clone(),
            now: JobStatus::Failed
        }]
    );
    let job = s.get_job("t1", &j.id).await.unwrap().unwrap();
    assert_eq!(job.status, JobStatus::Failed);
    assert!(job.error.is_some());
    // A live lease is left alone.
    created(s, new_job("t1", &c.id)).await;
    s.claim("w3", LEASE).await.unwrap().unwrap();
    assert!(s.requeue_expired(2).await.unwrap().is_empty());
}

pub(crate) async fn release_hands_back<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert!(!s.release(&j.id, claim.attempt + 1).await.unwrap());
    assert!(s.release(&j.id, claim.attempt).await.unwrap());
    let again = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(
        (again.job.id.as_str(), again.attempt),
        (j.id.as_str(), claim.attempt + 1)
    );
}

pub(crate) async fn deletes_and_purge<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    assert_eq!(s.delete_job("t1", &j.id).await.unwrap(), Deleted::InUse);
    assert_eq!(s.delete_case("t1", &c.id).await.unwrap(), Deleted::InUse);
    assert_eq!(s.delete_case("t2", &c.id).await.unwrap(), Deleted::NotFound);
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    s.finish(&j.id, claim.attempt, Outcome::Succeeded("{}".into()))
        .await
        .unwrap();
    assert_eq!(s.delete_job("t2", &j.id).await.unwrap(), Deleted::NotFound);
    assert_eq!(s.delete_job("t1", &j.id).await.unwrap(), Deleted::Yes);
    assert!(s.get_job("t1", &j.id).await.unwrap().is_none());
    assert_eq!(s.delete_case("t1", &c.id).await.unwrap(), Deleted::Yes);
    assert!(s.get_case("t1", &c.id).await.unwrap().is_none());

    let old = stored_case(s, "t1").await;
    let job = created(s, new_job("t1", &old.id)).await;
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    s.finish(&job.id, claim.attempt, Outcome::Canceled)
        .await
        .unwrap();
    assert_eq!(
        s.purge(now_ms() - 60_000).await.unwrap(),
        (0, 0),
        "nothing old enough"
    );
    assert_eq!(s.purge(now_ms() + 1).await.unwrap(), (1, 1));
    assert!(s.get_case("t1", &old.id).await.unwrap().is_none());
    assert_eq!(s.stats().await.unwrap().cases, 0);
}

pub(crate) async fn webhook_deliveries<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let mut nj = new_job("t1", &c.id);
    nj.webhook = Some(WebhookSpec {
        url: "https://example.org/hook".into(),
        secret: "s3cret-s3cret-s3cret".into(),
    });
    let j = created(s, nj).await;
    assert!(
        s.due_deliveries(10).await.unwrap().is_empty(),
        "nothing before completion"
    );
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    s.finish(&j.id, claim.attempt, Outcome::Canceled)
        .await
        .unwrap();
    let due = s.due_deliveries(10).await.unwrap();
    assert_eq!(due.len(), 1);
    assert_eq!(
        (due[0].job.id.as_str(), due[0].job.status, due[0].attempts),
        (j.id.as_str(), JobStatus::Canceled, 0)
    );
    assert_eq!(due[0].url, "https://example.org/hook");
    s.delivery_attempted(&due[0].id, false, Some(now_ms() + 60_000))
        .await
        .unwrap();
    assert!(
        s.due_deliveries(10).await.unwrap().is_empty(),
        "retry is in the future"
    );
    assert_eq!(s.stats().await.unwrap().pending_webhooks, 1);
    s.delivery_attempted(&due[0].id, true, None).await.unwrap();
    assert_eq!(s.stats().await.unwrap().pending_webhooks, 0);
}

pub(crate) async fn dicom_deliveries<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    let other = created(s, new_job("t1", &c.id)).await;
    s.add_dicom_delivery(&j.id).await.unwrap();
    s.add_dicom_delivery(&j.id).await.unwrap();
    let d = s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap();
    assert_eq!((d.state, d.attempts), (DicomDeliveryState::Pending, 0));
    assert!(
        s.get_dicom_delivery("t2", &j.id).await.unwrap().is_none(),
        "per tenant"
    );
    assert!(
        s.get_dicom_delivery("t1", &other.id)
            .await
            .unwrap()
            .is_none(),
        "opted out"
    );
    s.add_dicom_delivery("job_missing").await.unwrap();
    assert!(
        s.due_dicom_deliveries(10, LEASE).await.unwrap().is_empty(),
        "nothing before success"
    );
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(claim.job.id, j.id);
    s.finish(&j.id, claim.attempt, Outcome::Succeeded("{}".into()))
        .await
        .unwrap();
    let due = s.due_dicom_deliveries(10, LEASE).await.unwrap();
    assert_eq!(due.len(), 1);
    assert_eq!(
        (due[0].job.id.as_str(), due[0].job.status, due[0].attempts),
        (j.id.as_str(), JobStatus::Succeeded, 0)
    );
    assert!(
        s.due_dicom_deliveries(10, LEASE).await.unwrap().is_empty(),
        "claimed: hidden from other senders"
    );
    s.dicom_delivery_attempted(
        &j.id,
        DicomAttempt::Retry {
            at_ms: now_ms() - 1,
            answer: "HTTP 500".into(),
        },
    )
    .await
    .unwrap();
    let d = s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap();
    assert_eq!(
        (d.state, d.attempts, d.answer.as_deref()),
        (DicomDeliveryState::Pending, 1, Some("HTTP 500"))
    );
    let due = s.due_dicom_deliveries(10, LEASE).await.unwrap();
    assert_eq!((due.len(), due[0].attempts), (1, 1));
    let stored = StoredSeries {
        study_instance_uid: "1.2.3".into(),
        series_instance_uid: "1.2.3.4".into(),
        sop_instance_uids: vec!["1.2.3.4.5".into()],
    };
    s.dicom_delivery_attempted(
        &j.id,
        DicomAttempt::Delivered {
            stored: stored.clone(),
            answer: "HTTP 200 OK".into(),
        },
    )
    .await
    .unwrap();
    let d = s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap();
    assert_eq!(
        (d.state, d.attempts, d.stored.as_ref()),
        (DicomDeliveryState::Delivered, 2, Some(&stored))
    );
    assert!(d.attempted_at.is_some());
    assert!(s.due_dicom_deliveries(10, LEASE).await.unwrap().is_empty());
    assert_eq!(s.delete_job("t1", &j.id).await.unwrap(), Deleted::Yes);
    assert!(
        s.get_dicom_delivery("t1", &j.id).await.unwrap().is_none(),
        "deleted with the job"
    );
}

/// The push reset by one [`JobStore::requeue_dicom_delivery`] call, if any.
async fn requeued<S: JobStore>(s: &S, tenant: &str, job_id: &str) -> Option<DicomDelivery> {
    s.requeue_dicom_delivery(tenant, job_id).await.unwrap()
}

pub(crate) async fn failed_dicom_pushes_are_requeued_once<S: JobStore>(s: &S) {
    let c = stored_case(s, "t1").await;
    let j = created(s, new_job("t1", &c.id)).await;
    let queued = created(s, new_job("t1", &c.id)).await;
    let bare = created(s, new_job("t1", &c.id)).await;
    s.add_dicom_delivery(&j.id).await.unwrap();
    s.add_dicom_delivery(&queued.id).await.unwrap();
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(claim.job.id, j.id);
    s.finish(&j.id, claim.attempt, Outcome::Succeeded("{}".into()))
        .await
        .unwrap();
    assert!(
        requeued(s, "t1", &j.id).await.is_none(),
        "a pending push is left alone"
    );
    let due = s.due_dicom_deliveries(10, LEASE).await.unwrap();
    assert_eq!(due.len(), 1);
    s.dicom_delivery_attempted(
        &j.id,
        DicomAttempt::Failed {
            answer: "HTTP 401 Unauthorized".into(),
        },
    )
    .await
    .unwrap();
    let failed = s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap();
    assert_eq!(
        (failed.state, failed.attempts),
        (DicomDeliveryState::Failed, 1)
    );
    assert!(s.due_dicom_deliveries(10, LEASE).await.unwrap().is_empty());

    assert!(
        requeued(s, "t2", &j.id).await.is_none(),
        "another tenant cannot requeue it"
    );
    assert_eq!(
        s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap(),
        failed,
        "unchanged by the other tenant"
    );
    // Two callers at once: exactly one resets it.
    let before = now_ms();
    let (a, b) = tokio::join!(requeued(s, "t1", &j.id), requeued(s, "t1", &j.id));
    let reset: Vec<DicomDelivery> = [a, b].into_iter().flatten().collect();
    assert_eq!(reset.len(), 1, "reset once: {reset:?}");
    let d = &reset[0];
    assert_eq!((d.state, d.attempts), (DicomDeliveryState::Pending, 0));
    assert_eq!(
        (d.answer.as_deref(), d.attempted_at),
        (Some("HTTP 401 Unauthorized"), failed.attempted_at),
        "the last attempt is still shown until the next one"
    );
    // Due at the reset (SQLite's clock is this process's, PostgreSQL's the database's, on
    // this host in the tests: a second of slack).
    let next = d.next_at.unwrap();
    assert!(
        next >= before - 1000 && next <= now_ms() + 1000,
        "{next} vs {before}"
    );
    assert_eq!(
        &s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap(),
        d
    );
    let due = s.due_dicom_deliveries(10, LEASE).await.unwrap();
    assert_eq!(
        due.iter()
            .map(|d| (d.job.id.as_str(), d.attempts))
            .collect::<Vec<_>>(),
        [(j.id.as_str(), 0)],
        "due at once, attempts from 0"
    );
    assert!(
        requeued(s, "t1", &j.id).await.is_none(),
        "pending again: nothing to reset"
    );
    s.dicom_delivery_attempted(
        &j.id,
        DicomAttempt::Delivered {
            stored: StoredSeries {
                study_instance_uid: "1.2.3".into(),
                series_instance_uid: "1.2.3.4".into(),
                sop_instance_uids: vec!["1.2.3.4.5".into()],
            },
            answer: "HTTP 200 OK".into(),
        },
    )
    .await
    .unwrap();
    assert!(
        requeued(s, "t1", &j.id).await.is_none(),
        "a delivered push is never sent again"
    );
    let d = s.get_dicom_delivery("t1", &j.id).await.unwrap().unwrap();
    assert_eq!((d.state, d.attempts), (DicomDeliveryState::Delivered, 1));

    // Only a succeeded job's push: a failed push row of a queued job (which no sender
    // makes, but the guard must not rely on that) stays as it is.
    s.dicom_delivery_attempted(
        &queued.id,
        DicomAttempt::Failed {
            answer: "HTTP 401".into(),
        },
    )
    .await
    .unwrap();
    assert!(requeued(s, "t1", &queued.id).await.is_none());
    assert_eq!(
        s.get_dicom_delivery("t1", &queued.id)
            .await
            .unwrap()
            .unwrap()
            .state,
        DicomDeliveryState::Failed
    );
    // A job without a push, and no job at all: nothing to reset, nothing made.
    assert!(requeued(s, "t1", &bare.id).await.is_none());
    assert!(s
        .get_dicom_delivery("t1", &bare.id)
        .await
        .unwrap()
        .is_none());
    assert!(requeued(s, "t1", "job_missing").await.is_none());
}

fn labels(pairs: &[(&str, &str)]) -> Labels {
    pairs
        .iter()
        .map(|(k, v)| (k.to_string(), v.to_string()))
        .collect()
}

fn query(tenant: &str, limit: u32) -> ListQuery {
    ListQuery {
        tenant: tenant.into(),
        limit,
        ..Default::default()
    }
}

/// A case of `tenant` created at `created_at` with `labels`.
async fn case_at<S: JobStore>(s: &S, tenant: &str, created_at: i64, l: Labels) -> CaseRecord {
    let (mut rec, bytes) = case(tenant);
    rec.created_at = created_at;
    rec.labels = l;
    s.put_case(rec.clone(), bytes).await.unwrap();
    rec
}

/// Every page of a listing, following `after` from the last item of each page; `between`
/// runs after each page (to insert rows while a client pages).
async fn all_case_pages<S: JobStore>(
    s: &S,
    q: ListQuery,
    mut between: impl AsyncFnMut(),
) -> Vec<Vec<String>> {
    let mut q = q;
    let mut pages = Vec::new();
    loop {
        let page = s.list_cases(&q).await.unwrap();
        if page.is_empty() {
            return pages;
        }
        let last = page.last().unwrap();
        q.after = Some(PageAfter {
            created_at: last.created_at,
            id: last.id.clone(),
        });
        pages.push(page.into_iter().map(|c| c.id).collect());
        between().await;
    }
}

pub(crate) async fn labels_are_stored_and_go_with_their_row<S: JobStore>(s: &S) {
    let l = labels(&[("patient", "p-17"), ("ward/bed", "3: left")]);
    let c = case_at(s, "t1", now_ms(), l.clone()).await;
    assert_eq!(s.get_case("t1", &c.id).await.unwrap().unwrap().labels, l);
    let mut job = new_job("t1", &c.id);
    job.labels = labels(&[("run", "first")]);
    let j = created(s, job.clone()).await;
    assert_eq!(j.labels, job.labels, "returned by create");
    assert_eq!(
        s.get_job("t1", &j.id).await.unwrap().unwrap().labels,
        job.labels
    );
    let claim = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(claim.job.labels, job.labels, "returned by claim");
    // A job without labels has none (the column default), not a missing value.
    let bare = created(s, new_job("t1", &c.id)).await;
    assert!(s
        .get_job("t1", &bare.id)
        .await
        .unwrap()
        .unwrap()
        .labels
        .is_empty());
    // Deleted with their case and job: a filter on them finds nothing afterwards.
    assert!(s
        .finish(&j.id, claim.attempt, Outcome::Canceled)
        .await
        .unwrap());
    assert!(matches!(
        s.request_cancel("t1", &bare.id).await.unwrap(),
        CancelOutcome::Canceled(_)
    ));
    assert_eq!(s.delete_case("t1", &c.id).await.unwrap(), Deleted::Yes);
    let mut q = query("t1", 10);
    q.labels = vec![("patient".into(), "p-17".into())];
    assert!(s.list_cases(&q).await.unwrap().is_empty());
    let mut jq = JobListQuery {
        list: query("t1", 10),
        ..Default::default()
    };
    jq.list.labels = vec![("run".into(), "first".into())];
    assert!(s.list_jobs(&jq).await.unwrap().is_empty());
}

pub(crate) async fn case_listings_page_and_filter<S: JobStore>(s: &S) {
    let t0 = now_ms() - 100_000;
    // Five cases share one millisecond: the id orders them, and no page boundary between
    // them loses or repeats one.
    let mut mine = Vec::new();
    for i in 0..9 {
        let at = if i < 5 { t0 + 1000 } else { t0 + 1000 * i };
        let l = if i % 2 == 0 {
            labels(&[("site", "north"), ("study", "s1")])
        } else {
            labels(&[("site", "south")])
        };
        mine.push(case_at(s, "t1", at, l).await);
    }
    let theirs = case_at(s, "t2", t0 + 5000, labels(&[("site", "north")])).await;
    let mut expected: Vec<(i64, String)> =
        mine.iter().map(|c| (c.created_at, c.id.clone())).collect();
    expected.sort();
    expected.reverse();
    let expected: Vec<String> = expected.into_iter().map(|e| e.1).collect();

    let first = s.list_cases(&query("t1", 100)).await.unwrap();
    assert_eq!(
        first.iter().map(|c| c.id.clone()).collect::<Vec<_>>(),
        expected,
        "newest first by (created_at, id), only the tenant's own"
    );
    let summary = first.iter().find(|c| c.id == mine[0].id).unwrap();
    assert_eq!(
        (summary.created_at, &summary.fragments, &summary.labels),
        (mine[0].created_at, &mine[0].fragments, &mine[0].labels)
    );
    assert_eq!(
        s.list_cases(&query("t2", 100))
            .await
            .unwrap()
            .iter()
            .map(|c| c.id.clone())
            .collect::<Vec<_>>(),
        vec![theirs.id.clone()]
    );

    // Pages of 2 while another case is inserted after each page: every case that existed
    // when paging began comes exactly once, in order; the new ones (newer) come in none.
    let mut added = Vec::new();
    let pages = all_case_pages(s, query("t1", 2), async || {
        added.push(case_at(s, "t1", now_ms(), Labels::new()).await.id);
    })
    .await;
    assert!(pages.iter().all(|p| p.len() <= 2));
    assert_eq!(pages.concat(), expected);
    assert_eq!(added.len(), pages.len());

    // Labels: every one given must match.
    let mut q = query("t1", 100);
    q.labels = vec![("site".into(), "north".into())];
    let north: Vec<String> = s
        .list_cases(&q)
        .await
        .unwrap()
        .into_iter()
        .map(|c| c.id)
        .collect();
    let want: Vec<String> = expected
        .iter()
        .filter(|id| mine.iter().position(|c| &c.id == *id).unwrap() % 2 == 0)
        .cloned()
        .collect();
    assert_eq!(north, want);
    q.labels.push(("study".into(), "s1".into()));
    assert_eq!(s.list_cases(&q).await.unwrap().len(), want.len());
    q.labels.push(("site".into(), "south".into()));
    assert!(s.list_cases(&q).await.unwrap().is_empty(), "all must match");
    q.labels = vec![("site".into(), "nor".into())];
    assert!(
        s.list_cases(&q).await.unwrap().is_empty(),
        "values match exactly"
    );

    // Creation time: `created_after` inclusive, `created_before` exclusive.
    let mut q = query("t1", 100);
    q.created_after = Some(t0 + 1000);
    q.created_before = Some(t0 + 7000);
    let got: Vec<i64> = s
        .list_cases(&q)
        .await
        .unwrap()
        .iter()
        .map(|c| c.created_at)
        .collect();
    assert_eq!(
        got,
        vec![
            t0 + 6000,
            t0 + 5000,
            t0 + 1000,
            t0 + 1000,
            t0 + 1000,
            t0 + 1000,
            t0 + 1000
        ]
    );
    q.created_after = Some(t0 + 1001);
    assert_eq!(s.list_cases(&q).await.unwrap().len(), 2);
}

pub(crate) async fn job_listings_page_and_filter<S: JobStore>(s: &S) {
    let a = stored_case(s, "t1").await;
    let b = stored_case(s, "t1").await;
    let other = stored_case(s, "t2").await;
    // Jobs are claimed in creation order, so each is finished as it is claimed.
    let mut jobs = Vec::new();
    for i in 0..6 {
        let mut job = new_job("t1", if i < 4 { &a.id } else { &b.id });
        job.labels = labels(&[("batch", if i % 2 == 0 { "even" } else { "odd" })]);
        jobs.push(created(s, job).await);
    }
    let foreign = created(s, new_job("t2", &other.id)).await;
    let result = serde_json::json!({
        "format": "boneset-result/1",
        "warnings": [{"code": "role_inferred", "message": "x"}],
        "solutions": [
            {"rank": 1, "frem": 0.42, "warnings": [{"code": "low_margin", "message": "y"}, {"code": "uncertain_pose", "message": "z"}]},
            {"rank": 2, "frem": 0.9, "warnings": []}
        ]
    })
    .to_string();
    // jobs[0] succeeds, jobs[1] fails, jobs[2] runs, the rest stay queued.
    let c = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, jobs[0].id);
    assert!(s
        .finish(&c.job.id, c.attempt, Outcome::Succeeded(result))
        .await
        .unwrap());
    let c = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, jobs[1].id);
    let problem = serde_json::json!({"type": "urn:boneset:problem:x", "status": 422});
    assert!(s
        .finish(&c.job.id, c.attempt, Outcome::Failed(problem))
        .await
        .unwrap());
    let c = s.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, jobs[2].id);

    let jq = |f: &dyn Fn(&mut JobListQuery)| {
        let mut q = JobListQuery {
            list: query("t1", 100),
            ..Default::default()
        };
        f(&mut q);
        q
    };
    let ids = |v: Vec<JobSummary>| v.into_iter().map(|j| j.job.id).collect::<Vec<_>>();
    let mut newest_first: Vec<(i64, String)> =
        jobs.iter().map(|j| (j.created_at, j.id.clone())).collect();
    newest_first.sort();
    newest_first.reverse();
    let newest_first: Vec<String> = newest_first.into_iter().map(|e| e.1).collect();

    let all = s.list_jobs(&jq(&|_| {})).await.unwrap();
    assert_eq!(
        ids(all.clone()),
        newest_first,
        "only the tenant's own, newest first"
    );
    let by_id = |id: &str| all.iter().find(|j| j.job.id == id).unwrap().clone();
    assert_eq!(
        by_id(&jobs[0].id).best,
        Some(BestSolution {
            rank: 1,
            frem: Some(0.42),
            warnings: 3
        }),
        "the first-ranked solution, its warnings and the result's"
    );
    assert_eq!(by_id(&jobs[0].id).job.status, JobStatus::Succeeded);
    assert_eq!(by_id(&jobs[1].id).best, None, "failed: no solution");
    assert_eq!(by_id(&jobs[2].id).job.status, JobStatus::Running);
    assert_eq!(by_id(&jobs[3].id).job.labels, labels(&[("batch", "odd")]));
    assert_eq!(
        ids(s
            .list_jobs(&jq(&|q| q.list.tenant = "t2".into()))
            .await
            .unwrap()),
        vec![foreign.id.clone()]
    );

    // Status (any of), case and label filters, together.
    let got = ids(s
        .list_jobs(&jq(&|q| {
            q.statuses = vec![JobStatus::Succeeded, JobStatus::Running]
        }))
        .await
        .unwrap());
    let want: Vec<String> = newest_first
        .iter()
        .filter(|id| **id == jobs[0].id || **id == jobs[2].id)
        .cloned()
        .collect();
    assert_eq!(got, want);
    let case_b = b.id.clone();
    let got = ids(s
        .list_jobs(&jq(&|q| q.case_id = Some(case_b.clone())))
        .await
        .unwrap());
    let want: Vec<String> = newest_first
        .iter()
        .filter(|id| **id == jobs[4].id || **id == jobs[5].id)
        .cloned()
        .collect();
    assert_eq!(got, want);
    let got = ids(s
        .list_jobs(&jq(&|q| {
            q.case_id = Some(case_b.clone());
            q.list.labels = vec![("batch".into(), "even".into())];
            q.statuses = vec![JobStatus::Queued];
        }))
        .await
        .unwrap());
    assert_eq!(got, vec![jobs[4].id.clone()]);
    let foreign_case = other.id.clone();
    assert!(
        s.list_jobs(&jq(&|q| q.case_id = Some(foreign_case.clone())))
            .await
            .unwrap()
            .is_empty(),
        "another tenant's case lists nothing"
    );

    // Pages of 4 with a job created after the first page: no job twice, none missed.
    let mut q = jq(&|q| q.list.limit = 4);
    let first = s.list_jobs(&q).await.unwrap();
    assert_eq!(first.len(), 4);
    let last = &first.last().unwrap().job;
    q.list.after = Some(PageAfter {
        created_at: last.created_at,
        id: last.id.clone(),
    });
    let newer = created(s, new_job("t1", &a.id)).await;
    let second = s.list_jobs(&q).await.unwrap();
    let mut seen = ids(first);
    seen.extend(ids(second));
    assert_eq!(seen, newest_first);
    assert!(!seen.contains(&newer.id));
}
