//! How a backend's [`JobStore`](super::JobStore) implementation is put together: each backend
//! keeps its operations in modules by concern (`cases`, `jobs`, `deliveries`, `dicom`,
//! `listing`, housekeeping in its `mod.rs`), as free functions taking the store first, and
//! `impl_job_store!` writes the one `impl JobStore` that calls them. The trait's signatures
//! are thus written once for both backends, and this table says where each operation lives.

/// `impl JobStore for $store`, each method calling the function of the same name in the
/// module of its concern, resolved where the macro is invoked (the backend's `mod.rs`): a
/// missing function is a compile error, never a silent fallback. The methods the trait gives a
/// default for (`work_available`, `close`) are written by the backend, after the type, when it
/// has its own.
macro_rules! impl_job_store {
    ($store:ty $(, $($own:tt)*)?) => {
        #[async_trait::async_trait]
        impl JobStore for $store {
            async fn ping(&self) -> StoreResult<()> {
                ping(self).await
            }

            async fn put_case(&self, case: CaseRecord, bytes: CaseBytes) -> StoreResult<()> {
                cases::put_case(self, case, bytes).await
            }

            async fn get_case(&self, tenant: &str, id: &str) -> StoreResult<Option<CaseRecord>> {
                cases::get_case(self, tenant, id).await
            }

            async fn read_case(&self, case: &CaseRecord) -> StoreResult<CaseBytes> {
                cases::read_case(self, case).await
            }

            async fn delete_case(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
                cases::delete_case(self, tenant, id).await
            }

            async fn create_job(&self, job: NewJob, limits: QueueLimits) -> StoreResult<CreateJob> {
                jobs::create_job(self, job, limits).await
            }

            async fn get_job(&self, tenant: &str, id: &str) -> StoreResult<Option<JobRecord>> {
                jobs::get_job(self, tenant, id).await
            }

            async fn delete_job(&self, tenant: &str, id: &str) -> StoreResult<Deleted> {
                jobs::delete_job(self, tenant, id).await
            }

            async fn get_result(&self, tenant: &str, id: &str) -> StoreResult<Option<ResultRecord>> {
                jobs::get_result(self, tenant, id).await
            }

            async fn replace_result(
                &self,
                tenant: &str,
                id: &str,
                expected_sha256: &str,
                body: String,
            ) -> StoreResult<bool> {
                jobs::replace_result(self, tenant, id, expected_sha256, body).await
            }

            async fn claim(&self, worker: &str, lease: Duration) -> StoreResult<Option<Claim>> {
                jobs::claim(self, worker, lease).await
            }

            async fn heartbeat(
                &self,
                job_id: &str,
                attempt: i64,
                progress: f64,
                stage: Option<&str>,
                lease: Duration,
            ) -> StoreResult<Heartbeat> {
                jobs::heartbeat(self, job_id, attempt, progress, stage, lease).await
            }

            async fn finish(&self, job_id: &str, attempt: i64, outcome: Outcome) -> StoreResult<bool> {
                jobs::finish(self, job_id, attempt, outcome).await
            }

            async fn release(&self, job_id: &str, attempt: i64) -> StoreResult<bool> {
                jobs::release(self, job_id, attempt).await
            }

            async fn request_cancel(&self, tenant: &str, id: &str) -> StoreResult<CancelOutcome> {
                jobs::request_cancel(self, tenant, id).await
            }

            async fn requeue_expired(&self, max_lost: i64) -> StoreResult<Vec<Expired>> {
                jobs::requeue_expired(self, max_lost).await
            }

            async fn purge(&self, cutoff_ms: i64) -> StoreResult<(u64, u64)> {
                purge(self, cutoff_ms).await
            }

            async fn stats(&self) -> StoreResult<StoreStats> {
                stats(self).await
            }

            async fn due_deliveries(&self, limit: i64) -> StoreResult<Vec<Delivery>> {
                deliveries::due_deliveries(self, limit).await
            }

            async fn delivery_attempted(
                &self,
                id: &str,
                delivered: bool,
                retry_at_ms: Option<i64>,
            ) -> StoreResult<()> {
                deliveries::delivery_attempted(self, id, delivered, retry_at_ms).await
            }

            async fn add_dicom_delivery(&self, job_id: &str) -> StoreResult<()> {
                dicom::add(self, job_id).await
            }

            async fn get_dicom_delivery(
                &self,
                tenant: &str,
                job_id: &str,
            ) -> StoreResult<Option<DicomDelivery>> {
                dicom::get(self, tenant, job_id).await
            }

            async fn due_dicom_deliveries(
                &self,
                limit: i64,
                claim: Duration,
            ) -> StoreResult<Vec<DueDicomDelivery>> {
                dicom::due(self, limit, claim).await
            }

            async fn dicom_delivery_attempted(
                &self,
                job_id: &str,
                attempt: DicomAttempt,
            ) -> StoreResult<()> {
                dicom::attempted(self, job_id, attempt).await
            }

            async fn requeue_dicom_delivery(
                &self,
                tenant: &str,
                job_id: &str,
            ) -> StoreResult<Option<DicomDelivery>> {
                dicom::requeue(self, tenant, job_id).await
            }

            async fn list_cases(&self, q: &ListQuery) -> StoreResult<Vec<CaseSummary>> {
                listing::list_cases(self, q).await
            }

            async fn list_jobs(&self, q: &JobListQuery) -> StoreResult<Vec<JobSummary>> {
                listing::list_jobs(self, q).await
            }

            $($($own)*)?
        }
    };
}
