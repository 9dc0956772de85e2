//! The SQLite store's cases: the case row and its file rows in one transaction after the blobs,
//! reads filtered by tenant, deletion with the case's finished jobs and its blobs.

use super::*;

pub(super) async fn put_case(
    s: &SqliteStore,
    case: CaseRecord,
    bytes: CaseBytes,
) -> StoreResult<()> {
    let _guard = s.blob_lock.lock().await;
    let mut created = Vec::new();
    let result: StoreResult<()> = async {
        if s.put_blob(&case.manifest.sha256, &bytes.manifest).await? {
            created.push(case.manifest.sha256.clone());
        }
        for f in &case.files {
            let data = bytes
                .files
                .get(&f.name)
                .ok_or_else(|| StoreError::Corrupt(format!("no bytes for part {}", f.name)))?;
            if s.put_blob(&f.sha256, data).await? {
                created.push(f.sha256.clone());
            }
        }
        let mut tx = s.writer.begin().await.map_err(db_err)?;
        sqlx::query(
            "INSERT INTO cases (id, tenant, created_at, fragments, parameters, manifest_sha256, manifest_size, labels) VALUES (?, ?, ?, ?, ?, ?, ?, ?)",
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
        listing::insert_labels(&mut tx, "case_labels", "case_id", &case.id, &case.labels)
            .await?;
        for f in &case.files {
            sqlx::query("INSERT INTO case_files (case_id, name, sha256, size) VALUES (?, ?, ?, ?)")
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
    .await;
    if result.is_err() {
        // Nothing of a failed upload stays on disk.
        let _ = s.gc_blobs(&created).await;
    }
    result
}

pub(super) async fn get_case(
    s: &SqliteStore,
    tenant: &str,
    id: &str,
) -> StoreResult<Option<CaseRecord>> {
    let Some(row) = sqlx::query_as::<_, CaseRow>(&format!(
        "SELECT {CASE_COLS} FROM cases WHERE tenant = ? AND id = ?"
    ))
    .bind(tenant)
    .bind(id)
    .fetch_optional(&s.reader)
    .await
    .map_err(db_err)?
    else {
        return Ok(None);
    };
    let files = s.case_files(id).await?;
    CaseRecord::try_from((row, files)).map(Some)
}

pub(super) async fn read_case(s: &SqliteStore, case: &CaseRecord) -> StoreResult<CaseBytes> {
    let manifest = s.read_blob(&case.manifest.sha256).await?;
    let mut files = BTreeMap::new();
    for f in &case.files {
        files.insert(f.name.clone(), s.read_blob(&f.sha256).await?);
    }
    Ok(CaseBytes { manifest, files })
}

pub(super) async fn delete_case(s: &SqliteStore, tenant: &str, id: &str) -> StoreResult<Deleted> {
    let _guard = s.blob_lock.lock().await;
    let mut tx = s.writer.begin().await.map_err(db_err)?;
    let exists: Option<i64> = sqlx::query_scalar("SELECT 1 FROM cases WHERE tenant = ? AND id = ?")
        .bind(tenant)
        .bind(id)
        .fetch_optional(&mut *tx)
        .await
        .map_err(db_err)?;
    if exists.is_none() {
        return Ok(Deleted::NotFound);
    }
    let busy: Option<i64> = sqlx::query_scalar(&format!(
        "SELECT 1 FROM jobs WHERE case_id = ? AND status IN ({}) LIMIT 1",
        sql::statuses(false)
    ))
    .bind(id)
    .fetch_optional(&mut *tx)
    .await
    .map_err(db_err)?;
    if busy.is_some() {
        return Ok(Deleted::InUse);
    }
    let shas = SqliteStore::case_shas(&mut tx, id).await?;
    sqlx::query("DELETE FROM jobs WHERE case_id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    sqlx::query("DELETE FROM cases WHERE id = ?")
        .bind(id)
        .execute(&mut *tx)
        .await
        .map_err(db_err)?;
    tx.commit().await.map_err(db_err)?;
    s.gc_blobs(&shas).await?;
    Ok(Deleted::Yes)
}

impl SqliteStore {
    /// The file rows of a case, in name order.
    pub(super) async fn case_files(&self, case_id: &str) -> StoreResult<Vec<CaseFileRow>> {
        sqlx::query_as("SELECT name, sha256, size FROM case_files WHERE case_id = ? ORDER BY name")
            .bind(case_id)
            .fetch_all(&self.reader)
            .await
            .map_err(db_err)
    }

    /// Blob hashes of one case (manifest and meshes), read inside a transaction.
    pub(super) async fn case_shas(
        tx: &mut sqlx::SqliteConnection,
        case_id: &str,
    ) -> StoreResult<Vec<String>> {
        sqlx::query_scalar(
            "SELECT manifest_sha256 FROM cases WHERE id = ?1 UNION SELECT sha256 FROM case_files WHERE case_id = ?1",
        )
        .bind(case_id)
        .fetch_all(tx)
        .await
        .map_err(db_err)
    }
}
