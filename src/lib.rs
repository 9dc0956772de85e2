//! # boneset (the service)
//!
//! The HTTP service, the job queue and the command line around
//! [`boneset_engine::reconstruct`]. Layers, each using only the ones below it:
//!
//! - [`api`]: axum routes, problem documents, authentication, SSE;
//! - [`jobs`]: the scheduler, the worker on the dedicated Rayon pool, progress, cancel,
//!   webhooks;
//! - [`store`]: the [`store::JobStore`] contract and its SQLite implementation;
//! - [`export`]: the binary glTF scene of a solution.
#![warn(missing_docs)]

pub mod api;
pub mod config;
pub mod export;
pub mod jobs;
pub mod metrics;
pub mod problem;
pub mod serve;
pub mod store;
pub mod util;
