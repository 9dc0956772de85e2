//! The PostgreSQL store's cases: blobs and rows in one transaction, reads filtered by tenant,
//! deletion (locked against a job being created for the case) with the case's finished jobs,
//! their results and the blobs nothing references any more.

use super::*;

pub(super) async fn put_case(s: &PgStore, case: CaseRecord, bytes: CaseBytes) -> StoreResult<()> {
    // Blobs and rows in one transaction: a failed upload leaves nothing behind.
    let mut blobs: BTreeMap<&str, &[u8]> = BTreeMap::new();
    blobs.insert(&case.manifest.sha256, &bytes.manifest);
    for f in &case.files {
        let data = bytes
            .files
            .get(&f.name)
            .ok_or_else(|| StoreError::Corrupt(format!("no bytes for part {}", f.name)))?;
        blobs.insert(&f.sha256, data);
    }
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    // BTreeMap order: uploads sharing blobs lock them in the same order (no deadlock).
    for (sha, data) in &blobs {
        put_blob(&mut tx, sha, data).await?;
    }
    sqlx::query(
        "INSERT INTO cases (id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels) VALUES ($1, $2, $3, $4, $5, $6, $7, $8)",
    )
    .bind(&case.id)
    .bind(&case.tenant)
    .bind(case.created_at)
    .bind(serde_json::to_string(&case.fragments).expect("strings serialise"))
    .bind(case.parameters.to_string())
    .bind(&case.manifest.sha256)
    .bind(case.manifest.size as i64)
    .bind(labels_json(&case.labels))
    .execute(&mut *tx)
    .await
    .map_err(db_err)?;
    listing::insert_labels(&mut tx, "case_labels", "case_id", &case.id, &case.labels).await?;
    for f in &case.files {
        sqlx::query("INSERT INTO case_files (case_id, name, sha256, size) VALUES ($1, $2, $3, $4)")
            .bind(&case.id)
            .bind(&f.name)
            .bind(&f.sha256)
            .bind(f.size as i64)
            .execute(&mut *tx)
            .await
            .map_err(db_err)?;
    }
    tx.commit().await.map_err(db_err)
}

pub(super) async fn get_case(
    s: &PgStore,
    tenant: &str,
    id: &str,
) -> StoreResult<Option<CaseRecord>> {
    let Some(row) = sqlx::query_as::<_, CaseRow>(&format!(
        "SELECT {CASE_COLS} FROM cases WHERE tenant = $1 AND id = $2"
    ))
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.pool)
    .await
    .map_err(db_err)?
    else {
        return Ok(None);
    };
    let files: Vec<CaseFileRow> = sqlx::query_as(
        "SELECT name, sha256, size FROM case_files WHERE case_id = $1 ORDER BY name",
    )
    .bind(id)
    .fetch_all(&s.pool)
    .await
    .map_err(db_err)?;
    CaseRecord::try_from((row, files)).map(Some)
}

pub(super) async fn read_case(s: &PgStore, case: &CaseRecord) -> StoreResult<CaseBytes> {
    let mut shas: Vec<String> = case.files.iter().map(|f| f.sha256.clone()).collect();
    shas.push(case.manifest.sha256.clone());
    let blobs = read_blobs(&s.pool, shas).await?;
    let get = |sha: &str| {
        blobs
            .get(sha)
            .cloned()
            .ok_or_else(|| StoreError::Corrupt(format!("blob {sha} is missing")))
    };
    let manifest = get(&case.manifest.sha256)?;
    let mut files = BTreeMap::new();
    for f in &case.files {
        files.insert(f.name.clone(), get(&f.sha256)?);
    }
    Ok(CaseBytes { manifest, files })
}

pub(super) async fn delete_case(s: &PgStore, tenant: &str, id: &str) -> StoreResult<Deleted> {
    let mut tx = s.pool.begin().await.map_err(db_err)?;
    // FOR UPDATE: a job being created for this case (FOR KEY SHARE) waits, then finds no
    // case; a job created before is seen by the check below.
    let exists: Option<i32> =
        sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = $1 AND id = $2 FOR UPDATE")
            .bind(tenant)
            .bind(id)
            .fetch_optional(&mut *tx)
            .await
            .map_err(db_err)?;
    if exists.is_none() {
        return Ok(Deleted::NotFound);
    }
    let busy: Option<i32> = sqlx::query_scalar(&format!(
        "SELECT 1 FROM jobs WHERE case_id = $1 AND status IN ({}) LIMIT 1",
        sql::statuses(false)
    ))
    .bind(id)
    .fetch_optional(&mut *tx)
    .await
    .map_err(db_err)?;
    if busy.is_some() {
        return Ok(Deleted::InUse);
    }
    let mut shas = case_shas(&mut tx, id).await?;
    let result_shas: Vec<String> = sqlx::query_scalar(
        "SELECT r.sha256 FROM results r JOIN jobs j ON j.id = r.job_id WHERE j.case_id = $1",
    )
    .bind(id)
    .fetch_all(&mut *tx)
    .await
    .map_err(db_err)?;
    shas.extend(result_shas);
    sqlx::query("DELETE FROM jobs WHERE case_id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    sqlx::query("DELETE FROM cases WHERE id = $1")
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    gc_blobs(&mut tx, shas).await?;
    tx.commit().await.map_err(db_err)?;
    Ok(Deleted::Yes)
}

/// Blob hashes of one case (manifest and meshes).
pub(super) async fn case_shas(conn: &mut PgConnection, case_id: &str) -> StoreResult<Vec<String>> {
    sqlx::query_scalar(
        "SELECT manifest_sha256 FROM cases WHERE id = $1 UNION SELECT sha256 FROM case_files WHERE case_id = $1",
    )
    .bind(case_id)
    .fetch_all(conn)
    .await
    .map_err(db_err)
}
