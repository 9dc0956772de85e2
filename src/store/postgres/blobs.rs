//! The PostgreSQL store's blobs: manifests, meshes and result documents as `bytea` rows
//! addressed by their SHA-256, written in the transaction of the rows that reference them
//! (held with `FOR KEY SHARE` until it commits), checked against their hash on every read and
//! collected, in savepoints, when nothing references them.

use super::*;

/// Make sure a blob row exists and hold it (`FOR KEY SHARE`) until the transaction ends, so a
/// concurrent garbage collection cannot delete it between this check and the row that
/// references it. Existing blobs are not sent again.
pub(super) async fn put_blob(conn: &mut PgConnection, sha: &str, data: &[u8]) -> StoreResult<()> {
    for _ in 0..3 {
        let held: Option<i32> =
            sqlx::query_scalar("SELECT 1 FROM blobs WHERE sha256 = $1 FOR KEY SHARE")
                .bind(sha)
                .fetch_optional(&mut *conn)
                .await
                .map_err(db_err)?;
        if held.is_some() {
            return Ok(());
        }
        // Inserted rows are ours until commit; a conflict means another transaction inserted
        // it meanwhile: loop to lock that one.
        let inserted: Option<i32> = sqlx::query_scalar(
            "INSERT INTO blobs (sha256, size, data) VALUES ($1, $2, $3) ON CONFLICT (sha256) DO NOTHING RETURNING 1",
        )
        .bind(sha)
        .bind(data.len() as i64)
        .bind(data)
        .fetch_optional(&mut *conn)
        .await
        .map_err(db_err)?;
        if inserted.is_some() {
            return Ok(());
        }
    }
    Err(StoreError::Busy)
}

/// Delete the blobs among `shas` that nothing references any more, in the caller's
/// transaction. Each delete runs in a savepoint: when a concurrent upload started to
/// reference the blob (the foreign key says so), that blob stays and the rest goes on.
pub(super) async fn gc_blobs(conn: &mut PgConnection, mut shas: Vec<String>) -> StoreResult<u64> {
    // One order everywhere: two collections never wait for each other in a cycle.
    shas.sort();
    shas.dedup();
    let mut deleted = 0;
    for sha in &shas {
        let mut sp = conn.begin().await.map_err(db_err)?;
        let r = sqlx::query(
            "DELETE FROM blobs WHERE sha256 = $1 \
             AND NOT EXISTS (SELECT 1 FROM case_files WHERE sha256 = $1) \
             AND NOT EXISTS (SELECT 1 FROM cases WHERE manifest_sha256 = $1) \
             AND NOT EXISTS (SELECT 1 FROM results WHERE sha256 = $1)",
        )
        .bind(sha)
        .execute(&mut *sp)
        .await;
        match r {
            Ok(done) => {
                deleted += done.rows_affected();
                sp.commit().await.map_err(db_err)?;
            }
            Err(e) if is_fk_violation(&e) => sp.rollback().await.map_err(db_err)?,
            Err(e) => return Err(db_err(e)),
        }
    }
    Ok(deleted)
}

pub(super) async fn read_blobs(
    pool: &PgPool,
    shas: Vec<String>,
) -> StoreResult<HashMap<String, Vec<u8>>> {
    let rows: Vec<(String, Vec<u8>)> =
        sqlx::query_as("SELECT sha256, data FROM blobs WHERE sha256 = ANY($1)")
            .bind(shas)
            .fetch_all(pool)
            .await
            .map_err(db_err)?;
    let mut out = HashMap::new();
    for (sha, data) in rows {
        if sha256_hex(&data) != sha {
            return Err(StoreError::Corrupt(format!(
                "blob {sha} does not match its hash"
            )));
        }
        out.insert(sha, data);
    }
    Ok(out)
}
