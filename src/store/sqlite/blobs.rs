//! The SQLite store's blobs: manifests and meshes as content-addressed files under the data
//! directory (`blobs/<first two hex digits>/<sha256>`), written through a temporary file and a
//! rename, checked against their hash on every read, collected when no row references them.

use super::*;

impl SqliteStore {
    pub(super) fn blob_path(&self, sha: &str) -> PathBuf {
        self.blobs.join(&sha[..2]).join(sha)
    }

    /// Write a blob unless present; true when this call created it.
    pub(super) async fn put_blob(&self, sha: &str, bytes: &[u8]) -> StoreResult<bool> {
        let path = self.blob_path(sha);
        if tokio::fs::try_exists(&path).await.map_err(io_err)? {
            return Ok(false);
        }
        tokio::fs::create_dir_all(path.parent().expect("blob path has a parent"))
            .await
            .map_err(io_err)?;
        let tmp = self.tmp.join(new_id("blob"));
        let written = async {
            let mut f = tokio::fs::File::create(&tmp).await?;
            use tokio::io::AsyncWriteExt;
            f.write_all(bytes).await?;
            f.sync_all().await?;
            drop(f);
            tokio::fs::rename(&tmp, &path).await
        }
        .await;
        if let Err(e) = written {
            // A partial file on a full disk would keep it full until the next start.
            let _ = tokio::fs::remove_file(&tmp).await;
            return Err(io_err(e));
        }
        Ok(true)
    }

    pub(super) async fn read_blob(&self, sha: &str) -> StoreResult<Vec<u8>> {
        let bytes = tokio::fs::read(self.blob_path(sha)).await.map_err(io_err)?;
        if sha256_hex(&bytes) != sha {
            return Err(StoreError::Corrupt(format!(
                "blob {sha} does not match its hash"
            )));
        }
        Ok(bytes)
    }

    /// Remove the blobs among `shas` that no row references any more. Caller holds blob_lock.
    pub(super) async fn gc_blobs(&self, shas: &[String]) -> StoreResult<()> {
        for sha in shas {
            let used: Option<i64> = sqlx::query_scalar(
                "SELECT 1 FROM case_files WHERE sha256 = ?1 UNION ALL SELECT 1 FROM cases WHERE manifest_sha256 = ?1 LIMIT 1",
            )
            .bind(sha)
            .fetch_optional(&self.writer)
            .await
            .map_err(db_err)?;
            if used.is_none() {
                match tokio::fs::remove_file(self.blob_path(sha)).await {
                    Ok(()) => {}
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
                    Err(e) => return Err(io_err(e)),
                }
            }
        }
        Ok(())
    }

    /// Blobs of an upload that died before its rows were committed (a crash, `kill -9`) are
    /// referenced by no row, so retention would never delete them: patient data must not
    /// linger. Run at start-up, before any upload can race it.
    pub(super) async fn sweep_orphan_blobs(&self) -> StoreResult<usize> {
        let used: std::collections::HashSet<String> = sqlx::query_scalar(
            "SELECT manifest_sha256 FROM cases UNION SELECT sha256 FROM case_files",
        )
        .fetch_all(&self.writer)
        .await
        .map_err(db_err)?
        .into_iter()
        .collect();
        let mut removed = 0;
        let mut dirs = tokio::fs::read_dir(&self.blobs).await.map_err(io_err)?;
        while let Some(d) = dirs.next_entry().await.map_err(io_err)? {
            let Ok(mut files) = tokio::fs::read_dir(d.path()).await else {
                continue;
            };
            while let Some(f) = files.next_entry().await.map_err(io_err)? {
                if !used.contains(f.file_name().to_string_lossy().as_ref()) {
                    tokio::fs::remove_file(f.path()).await.map_err(io_err)?;
                    removed += 1;
                }
            }
        }
        Ok(removed)
    }
}
