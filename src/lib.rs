//! # boneset (the service)
//!
//! The HTTP service, the job queue and the command line around
//! [`boneset_engine::reconstruct`]. Layers, each using only the ones below it:
//!
//! - [`api`]: axum routes, problem documents, authentication, SSE;
//! - [`cases`]: a case assembled and validated from its bytes (the upload and the worker);
//! - [`jobs`]: the scheduler, the worker on the dedicated Rayon pool, progress, cancel,
//!   webhooks;
//! - [`store`]: the [`store::JobStore`] contract and its SQLite and PostgreSQL
//!   implementations;
//! - [`lifecycle`]: the job state machine (which status a job goes to on which event), pure:
//!   the stores persist what it decides;
//! - [`export`]: a solution as a binary glTF scene, reduced STL/PLY models and DICOM
//!   (Encapsulated STL);
//! - [`config`], [`metrics`], [`problem`] (RFC 9457 documents), [`serve`] (start-up and
//!   shutdown), [`util`].
#![warn(missing_docs)]

pub mod api;
pub mod cases;
pub mod config;
pub mod export;
pub mod jobs;
pub mod lifecycle;
pub mod metrics;
pub mod problem;
pub mod serve;
pub mod store;
pub mod util;
