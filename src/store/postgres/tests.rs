//! The PostgreSQL store: the shared contract suite (each check on a fresh database), plus
//! what only a shared database can get wrong: concurrent claimers in several stores,
//! wake-ups across stores, blobs shared between cases, replicas migrating at once.

use super::scratch::{self, ScratchDatabase};
use super::*;
use crate::store::contract;
use crate::util::now_ms;

const LEASE: Duration = Duration::from_secs(30);
const LIMITS: QueueLimits = QueueLimits {
    max_queued: 1000,
    max_queued_per_tenant: 1000,
};

async fn store(db: &ScratchDatabase) -> PgStore {
    PgStore::connect(db.url(), 4, std::time::Duration::from_secs(2))
        .await
        .expect("connect")
}

fn case_with_mesh(tenant: &str, mesh: &[u8]) -> (CaseRecord, CaseBytes) {
    let manifest = format!("{{\"id\":\"{}\"}}", new_id("m")).into_bytes();
    let file = |name: &str, b: &[u8]| CaseFile {
        name: name.into(),
        sha256: sha256_hex(b),
        size: b.len() as u64,
    };
    let rec = CaseRecord {
        id: new_id("case"),
        tenant: tenant.into(),
        created_at: now_ms(),
        fragments: vec!["a".into()],
        parameters: serde_json::json!({}),
        manifest: file("manifest", &manifest),
        files: vec![file("a.stl", mesh)],
        labels: Labels::new(),
    };
    let bytes = CaseBytes {
        manifest,
        files: [("a.stl".to_string(), mesh.to_vec())].into(),
    };
    (rec, bytes)
}

fn new_job(case_id: &str) -> NewJob {
    NewJob {
        id: new_id("job"),
        tenant: "t1".into(),
        case_id: case_id.into(),
        parameters: serde_json::json!({}),
        webhook: None,
        idempotency: None,
        labels: Labels::new(),
    }
}

async fn count(s: &PgStore, table: &str) -> i64 {
    sqlx::query_scalar(&format!("SELECT COUNT(*) FROM {table}"))
        .fetch_one(s.pool())
        .await
        .unwrap()
}

/// The contract suite, each check on a fresh database (skipped, loudly, without a server).
mod meets_the_contract {
    use super::*;

    async fn fresh(test: &str) -> Option<(ScratchDatabase, PgStore)> {
        let db = ScratchDatabase::create(test).await?;
        let store = store(&db).await;
        Some((db, store))
    }

    contract::contract_tests!(fresh);
}

/// Four stores standing for four replicas (separate pools, one database), and a case of
/// tenant `t1` stored through the first.
async fn replica_stores(db: &ScratchDatabase) -> (Vec<Arc<PgStore>>, CaseRecord) {
    let mut stores = Vec::new();
    for _ in 0..4 {
        stores.push(Arc::new(store(db).await));
    }
    let (rec, bytes) = case_with_mesh("t1", b"mesh");
    stores[0].put_case(rec.clone(), bytes).await.unwrap();
    (stores, rec)
}

#[tokio::test]
async fn concurrent_claimers_in_several_stores_take_each_job_once() {
    let Some(db) = ScratchDatabase::create("concurrent_claimers").await else {
        return;
    };
    let (stores, rec) = replica_stores(&db).await;
    let mut ids = Vec::new();
    for i in 0..60 {
        match stores[i % 4]
            .create_job(new_job(&rec.id), LIMITS)
            .await
            .unwrap()
        {
            CreateJob::Created(j) => ids.push(j.id),
            o => panic!("{o:?}"),
        }
    }
    let mut workers = tokio::task::JoinSet::new();
    for w in 0..8 {
        let s = stores[w % 4].clone();
        workers.spawn(async move {
            let mut mine = Vec::new();
            while let Some(c) = s.claim(&format!("w{w}"), LEASE).await.unwrap() {
                assert_eq!(c.attempt, 1, "claimed once");
                let body = format!("{{\"job\":\"{}\"}}", c.job.id);
                assert!(s
                    .finish(&c.job.id, c.attempt, Outcome::Succeeded(body))
                    .await
                    .unwrap());
                mine.push(c.job.id);
            }
            mine
        });
    }
    let mut claimed = Vec::new();
    while let Some(r) = workers.join_next().await {
        claimed.extend(r.unwrap());
    }
    claimed.sort();
    ids.sort();
    assert_eq!(claimed, ids, "every job claimed exactly once");
    assert_eq!(count(&stores[0], "results").await, 60);
    let st = stores[1].stats().await.unwrap();
    assert_eq!(st.jobs["succeeded"], 60);
    for id in &ids {
        let r = stores[3].get_result("t1", id).await.unwrap().unwrap();
        assert_eq!(r.body, format!("{{\"job\":\"{id}\"}}"));
    }
    drop(stores);
}

#[tokio::test]
async fn concurrent_requeues_in_several_stores_reset_a_failed_push_once() {
    let Some(db) = ScratchDatabase::create("concurrent_requeues").await else {
        return;
    };
    // Each store asked twice at once, round after round.
    let (stores, rec) = replica_stores(&db).await;
    let CreateJob::Created(job) = stores[0]
        .create_job(new_job(&rec.id), LIMITS)
        .await
        .unwrap()
    else {
        panic!("created")
    };
    stores[0].add_dicom_delivery(&job.id).await.unwrap();
    let c = stores[1].claim("w", LEASE).await.unwrap().unwrap();
    assert!(stores[1]
        .finish(&job.id, c.attempt, Outcome::Succeeded("{}".into()))
        .await
        .unwrap());
    for round in 0..10 {
        stores[round % 4]
            .dicom_delivery_attempted(
                &job.id,
                DicomAttempt::Failed {
                    answer: format!("HTTP 503 (round {round})"),
                },
            )
            .await
            .unwrap();
        let mut callers = tokio::task::JoinSet::new();
        for i in 0..8 {
            let s = stores[i % 4].clone();
            let id = job.id.clone();
            callers.spawn(async move { s.requeue_dicom_delivery("t1", &id).await.unwrap() });
        }
        let mut reset = 0;
        while let Some(r) = callers.join_next().await {
            if let Some(d) = r.unwrap() {
                assert_eq!((d.state, d.attempts), (DicomDeliveryState::Pending, 0));
                reset += 1;
            }
        }
        assert_eq!(reset, 1, "round {round}: one of eight callers resets it");
        let due = stores[(round + 1) % 4]
            .due_dicom_deliveries(10, LEASE)
            .await
            .unwrap();
        assert_eq!(due.len(), 1, "round {round}: due once");
    }
    drop(stores);
}

#[tokio::test]
async fn notify_wakes_the_other_stores() {
    let Some(db) = ScratchDatabase::create("notify_wakes").await else {
        return;
    };
    let a = store(&db).await;
    let b = store(&db).await;
    let within = Duration::from_secs(5);
    // The listener wakes once when it starts listening: from then on nothing is missed.
    tokio::time::timeout(within, b.work_available())
        .await
        .expect("listener up");
    assert!(
        tokio::time::timeout(Duration::from_millis(300), b.work_available())
            .await
            .is_err(),
        "no work, no wake-up"
    );
    let (rec, bytes) = case_with_mesh("t1", b"mesh");
    a.put_case(rec.clone(), bytes).await.unwrap();
    let CreateJob::Created(job) = a.create_job(new_job(&rec.id), LIMITS).await.unwrap() else {
        panic!("created")
    };
    tokio::time::timeout(within, b.work_available())
        .await
        .expect("a job queued by another store wakes this one");
    // Wake-ups are one stored permit at most: drain `a` (its own NOTIFY came back to it).
    while tokio::time::timeout(Duration::from_millis(300), a.work_available())
        .await
        .is_ok()
    {}
    // A hand-back wakes the others.
    let c = b.claim("w", LEASE).await.unwrap().unwrap();
    assert_eq!(c.job.id, job.id);
    assert!(b.release(&job.id, c.attempt).await.unwrap());
    tokio::time::timeout(within, a.work_available())
        .await
        .expect("a hand-back wakes the others");
    // And so does an expired lease put back in the queue.
    b.claim("w", Duration::ZERO).await.unwrap().unwrap();
    tokio::time::sleep(Duration::from_millis(5)).await;
    while tokio::time::timeout(Duration::from_millis(300), a.work_available())
        .await
        .is_ok()
    {}
    assert_eq!(b.requeue_expired(5).await.unwrap().len(), 1);
    tokio::time::timeout(within, a.work_available())
        .await
        .expect("a requeued job wakes the others");
}

#[tokio::test]
async fn blobs_are_shared_by_content_and_collected_with_their_last_reference() {
    let Some(db) = ScratchDatabase::create("blobs_shared").await else {
        return;
    };
    let s = store(&db).await;
    let (c1, b1) = case_with_mesh("t1", b"the same mesh");
    let (c2, b2) = case_with_mesh("t2", b"the same mesh");
    s.put_case(c1.clone(), b1.clone()).await.unwrap();
    s.put_case(c2.clone(), b2.clone()).await.unwrap();
    assert_eq!(count(&s, "blobs").await, 3, "two manifests, one mesh");
    assert_eq!(s.read_case(&c2).await.unwrap(), b2);
    let CreateJob::Created(j) = s.create_job(new_job(&c1.id), LIMITS).await.unwrap() else {
        panic!("created")
    };
    let c = s.claim("w", LEASE).await.unwrap().unwrap();
    assert!(s
        .finish(&j.id, c.attempt, Outcome::Succeeded("{\"r\":1}".into()))
        .await
        .unwrap());
    assert_eq!(count(&s, "blobs").await, 4, "the result is a blob too");
    // The case goes with its finished job and that job's result; the shared mesh stays.
    assert_eq!(s.delete_case("t1", &c1.id).await.unwrap(), Deleted::Yes);
    assert_eq!(count(&s, "blobs").await, 2);
    assert_eq!(s.read_case(&c2).await.unwrap(), b2, "the other case intact");
    assert_eq!(s.delete_case("t2", &c2.id).await.unwrap(), Deleted::Yes);
    assert_eq!(count(&s, "blobs").await, 0, "no patient data left behind");
}

#[tokio::test]
async fn a_failed_upload_leaves_no_blob() {
    let Some(db) = ScratchDatabase::create("failed_upload").await else {
        return;
    };
    let s = store(&db).await;
    let (mut rec, bytes) = case_with_mesh("t1", b"mesh");
    // The same part twice violates the primary key after the blobs were written.
    rec.files.push(rec.files[0].clone());
    assert!(s.put_case(rec, bytes).await.is_err());
    assert_eq!(count(&s, "blobs").await, 0);
    assert_eq!(count(&s, "cases").await, 0);
}

#[tokio::test]
async fn replicas_starting_together_migrate_once() {
    let Some(db) = ScratchDatabase::create("migrate_together").await else {
        return;
    };
    let (a, b, c) = tokio::join!(store(&db), store(&db), store(&db));
    let versions: Vec<i64> =
        sqlx::query_scalar("SELECT version FROM schema_migrations ORDER BY version")
            .fetch_all(a.pool())
            .await
            .unwrap();
    let all: Vec<i64> = super::migrations::MIGRATIONS.iter().map(|m| m.0).collect();
    assert_eq!(versions, all, "each migration applied once");
    // A restart finds the schema current and changes nothing.
    drop((a, b, c));
    let again = store(&db).await;
    assert_eq!(count(&again, "schema_migrations").await, all.len() as i64);
}

#[tokio::test]
async fn unsupported_database_urls_are_refused_without_echoing_them() {
    let dir = tempfile::tempdir().unwrap();
    let err = match crate::store::open(
        Some("mysql://u:secret@h/db"),
        dir.path(),
        2,
        std::time::Duration::from_secs(2),
    )
    .await
    {
        Err(e) => e.to_string(),
        Ok(_) => panic!("mysql is not a backend"),
    };
    assert!(err.contains("`mysql`") && !err.contains("secret"), "{err}");
}

/// A tablespace on a small tmpfs (the disk-full test), dropped and unmounted on drop.
struct TinyTablespace {
    name: String,
    dir: std::path::PathBuf,
    mounted: bool,
}

/// The full-disk test cannot make its tablespace here: skipped loudly, a failure under
/// `BONESET_REQUIRE_TMPFS=1`.
fn skip(why: &str) {
    boneset_testkit::skip(
        boneset_testkit::Input::Tmpfs,
        format!("PostgreSQL full-disk test: {why}"),
    );
}

impl TinyTablespace {
    async fn create(size: &str) -> Option<TinyTablespace> {
        let admin = scratch::admin_url();
        let host = PgConnectOptions::from_str(&admin)
            .map(|o| o.get_host().to_string())
            .unwrap_or_default();
        // The server must see the directory mounted here: only a server on this machine.
        if !(host == "127.0.0.1" || host == "localhost" || host.starts_with('/')) {
            skip(&format!("the server at {host} is not on this machine"));
            return None;
        }
        let name = format!("boneset_test_ts_{}", uuid::Uuid::new_v4().simple());
        let mut ts = TinyTablespace {
            dir: std::env::temp_dir().join(&name),
            name,
            mounted: false,
        };
        std::fs::create_dir_all(&ts.dir).ok()?;
        let run = |cmd: &mut std::process::Command| {
            cmd.output()
                .map_err(|e| e.to_string())
                .and_then(|o| match o.status.success() {
                    true => Ok(()),
                    false => Err(String::from_utf8_lossy(&o.stderr).trim().to_string()),
                })
        };
        if let Err(e) = run(std::process::Command::new("mount")
            .args([
                "-t",
                "tmpfs",
                "-o",
                &format!("size={size},mode=0700"),
                "tmpfs",
            ])
            .arg(&ts.dir))
        {
            skip(&format!("cannot mount a tmpfs ({e})"));
            return None;
        }
        ts.mounted = true;
        if let Err(e) = run(std::process::Command::new("chown")
            .arg("postgres:postgres")
            .arg(&ts.dir))
        {
            skip(&format!("cannot give the tmpfs to the postgres user ({e})"));
            return None;
        }
        let mut conn = scratch::admin_connection(&admin).await.ok()?;
        let sql = format!(
            "CREATE TABLESPACE \"{}\" LOCATION '{}'",
            ts.name,
            ts.dir.display()
        );
        if let Err(e) = sqlx::Executor::execute(&mut conn, sql.as_str()).await {
            skip(&format!("CREATE TABLESPACE refused ({e})"));
            return None;
        }
        Some(ts)
    }
}

impl Drop for TinyTablespace {
    fn drop(&mut self) {
        let name = self.name.clone();
        let _ = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .unwrap();
            rt.block_on(async {
                if let Ok(mut c) = scratch::admin_connection(&scratch::admin_url()).await {
                    let sql = format!("DROP TABLESPACE IF EXISTS \"{name}\"");
                    let _ = sqlx::Executor::execute(&mut c, sql.as_str()).await;
                }
            })
        })
        .join();
        if self.mounted {
            let _ = std::process::Command::new("umount")
                .arg("-l")
                .arg(&self.dir)
                .status();
        }
        let _ = std::fs::remove_dir(&self.dir);
    }
}

#[tokio::test]
async fn a_full_disk_is_storage_full_and_harms_nothing_stored() {
    let Some(probe) = ScratchDatabase::create("full_disk").await else {
        return;
    };
    drop(probe);
    // template1 (about 8 MB) is copied into the tablespace; a few MB stay free.
    let Some(ts) = TinyTablespace::create("16m").await else {
        return;
    };
    let db = ScratchDatabase::create_with("full_disk", &format!("TABLESPACE \"{}\"", ts.name))
        .await
        .expect("database in the small tablespace");
    let s = store(&db).await;
    let (small, small_bytes) = case_with_mesh("t1", b"a small mesh");
    s.put_case(small.clone(), small_bytes.clone())
        .await
        .unwrap();
    // Incompressible bytes (bytea is compressed), more than the tablespace holds.
    let mut x: u64 = 0x9e37_79b9_7f4a_7c15;
    let big: Vec<u8> = (0..32 << 20)
        .map(|_| {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            x as u8
        })
        .collect();
    let (rec, bytes) = case_with_mesh("t1", &big);
    match s.put_case(rec.clone(), bytes).await {
        Err(StoreError::Full(_)) => {}
        other => panic!("expected StoreError::Full, got {other:?}"),
    }
    assert!(
        s.get_case("t1", &rec.id).await.unwrap().is_none(),
        "nothing half-stored"
    );
    assert_eq!(
        s.read_case(&small).await.unwrap(),
        small_bytes,
        "what was stored is intact"
    );
    // Space added (the tmpfs grown in place), writes on the same pool work again and are
    // really committed (no connection left inside a transaction that never ends): a fresh
    // store sees every job just created.
    let grown = std::process::Command::new("mount")
        .args(["-o", "remount,size=64m"])
        .arg(&ts.dir)
        .status()
        .unwrap();
    assert!(grown.success());
    let mut ids = Vec::new();
    for _ in 0..8 {
        match s.create_job(new_job(&small.id), LIMITS).await.unwrap() {
            CreateJob::Created(j) => ids.push(j.id),
            other => panic!("{other:?}"),
        }
    }
    let fresh = store(&db).await;
    for id in &ids {
        assert!(
            fresh.get_job("t1", id).await.unwrap().is_some(),
            "job {id} committed"
        );
    }
    drop(fresh);
    drop(s);
    drop(db);
    drop(ts);
}
