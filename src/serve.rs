//! `boneset serve`: logging, the store, the job runtime, the HTTP server and graceful
//! shutdown (stop accepting and claiming, let running jobs finish or hand them back).

use crate::api::{router, AppState};
use crate::config::{Config, Mode, ServeArgs};
#[cfg(any(test, feature = "test-support"))]
use crate::jobs::failpoint::Failpoint;
use crate::jobs::webhook::WebhookConfig;
use crate::jobs::{Runtime, WorkerConfig};
use crate::metrics::Metrics;
use crate::store::JobStore;
use std::sync::Arc;
use std::time::Duration;
use tracing::{info, warn};

/// Structured JSON logs on stderr.
pub fn init_logging(filter: &str) {
    let filter = tracing_subscriber::EnvFilter::try_new(filter)
        .unwrap_or_else(|_| tracing_subscriber::EnvFilter::new("info"));
    let _ = tracing_subscriber::fmt()
        .json()
        .with_env_filter(filter)
        .with_current_span(true)
        .with_span_list(false)
        .with_writer(std::io::stderr)
        .try_init();
}

/// Run the service until SIGINT or SIGTERM.
pub async fn serve(args: ServeArgs) -> Result<(), String> {
    init_logging(&args.log);
    let cfg = Config::from_args(args)?;
    #[cfg(any(test, feature = "test-support"))]
    let failpoint = Failpoint::parse(cfg.args.failpoint.as_deref())?;
    log_mode(&cfg);
    #[cfg(any(test, feature = "test-support"))]
    if failpoint != Failpoint::None {
        warn!(failpoint = ?failpoint, "fault injection is on (tests only)");
    }
    let store = open_store(&cfg).await?;
    let engine_threads = cfg.args.engine_threads.unwrap_or_else(|| {
        std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1)
    });
    let wcfg = worker_config(
        &cfg,
        #[cfg(any(test, feature = "test-support"))]
        failpoint,
    );
    let rt = Runtime::new(store, Arc::new(Metrics::default()), wcfg, engine_threads)?;
    let listener = tokio::net::TcpListener::bind(cfg.listen)
        .await
        .map_err(|e| format!("listen on {}: {e}", cfg.listen))?;
    let local = listener.local_addr().map_err(|e| e.to_string())?;
    let cfg = Arc::new(cfg);
    let mut background = rt.start();
    spawn_waker(rt.clone());
    let app = router(AppState::new(rt.clone(), cfg.clone()));
    // Tests and scripts read this line to learn the port when listening on port 0.
    info!(addr = %local, concurrent_jobs = cfg.args.concurrent_jobs, engine_threads, engine_nice = cfg.args.engine_nice, "listening");
    let shutdown_rt = rt.clone();
    axum::serve(listener, app)
        .with_graceful_shutdown(async move {
            shutdown_signal().await;
            info!("shutdown: no new requests or claims; readiness is now false");
            shutdown_rt.shutdown();
        })
        .await
        .map_err(|e| format!("server: {e}"))?;
    while background.join_next().await.is_some() {}
    rt.store.close().await;
    info!("stopped");
    Ok(())
}

/// Says at start-up which mode the service runs in, loudly when it is development mode, which
/// is not for real patients' data.
fn log_mode(cfg: &Config) {
    match cfg.args.mode {
        Mode::Development => warn!(
            listen = %cfg.listen,
            data_dir = %cfg.args.data_dir.display(),
            auth = if cfg.keys.is_empty() { "none" } else { "api keys" },
            "DEVELOPMENT MODE: loopback only, permissive CORS; SQLite and uploads kept in the data directory on local disk. Use --mode production with API keys for real patients' data"
        ),
        Mode::Production => {
            info!(listen = %cfg.listen, data_dir = %cfg.args.data_dir.display(), tenants = cfg.keys.values().collect::<std::collections::BTreeSet<_>>().len(), "production mode")
        }
    }
}

/// The store the configuration names (PostgreSQL, or SQLite in the data directory), its
/// errors naming which one failed.
async fn open_store(cfg: &Config) -> Result<Arc<dyn JobStore>, String> {
    let backend = match cfg.args.database.as_deref() {
        Some(_) => "postgres".to_string(),
        None => format!("sqlite in {}", cfg.args.data_dir.display()),
    };
    let store = crate::store::open(
        cfg.args.database.as_deref(),
        &cfg.args.data_dir,
        cfg.args.database_max_connections,
        std::time::Duration::from_millis(cfg.args.database_timeout_ms),
    )
    .await
    .map_err(|e| format!("store ({backend}): {e}"))?;
    info!(store = %backend, "store open");
    Ok(store)
}

/// The workers' settings from the command line, with the floors that keep a zero from
/// spinning or never trying.
fn worker_config(
    cfg: &Config,
    #[cfg(any(test, feature = "test-support"))] failpoint: Failpoint,
) -> WorkerConfig {
    WorkerConfig {
        concurrent_jobs: cfg.args.concurrent_jobs,
        engine_nice: cfg.args.engine_nice,
        lease: cfg.lease(),
        max_lost_leases: cfg.args.max_lost_leases,
        poll: Duration::from_millis(cfg.args.poll_ms.max(10)),
        shutdown_grace: Duration::from_secs(cfg.args.shutdown_grace_seconds),
        retention: Duration::from_secs(cfg.args.retention_hours.saturating_mul(3600)),
        limits: cfg.limits,
        #[cfg(any(test, feature = "test-support"))]
        failpoint,
        webhooks: WebhookConfig {
            allow_private: cfg.args.webhook_allow_private,
            max_attempts: cfg.args.webhook_max_attempts.max(1),
            backoff: Duration::from_millis(cfg.args.webhook_backoff_ms),
        },
        dicomweb: crate::jobs::dicomweb::DicomwebConfig {
            endpoints: cfg.dicomweb.clone(),
            allow_private: cfg.args.dicomweb_allow_private,
            max_attempts: cfg.args.dicomweb_max_attempts.max(1),
            backoff: Duration::from_millis(cfg.args.dicomweb_backoff_ms),
            timeout: Duration::from_secs(cfg.args.dicomweb_timeout_seconds.max(1)),
        },
    }
}

/// Work queued or handed back by another replica (PostgreSQL NOTIFY) wakes this one's idle
/// workers at once; with SQLite this never fires and the poll covers the rest.
fn spawn_waker(rt: Arc<Runtime>) {
    tokio::spawn(async move {
        loop {
            rt.store.work_available().await;
            rt.wake();
        }
    });
}

async fn shutdown_signal() {
    let ctrl_c = async {
        let _ = tokio::signal::ctrl_c().await;
    };
    #[cfg(unix)]
    let term = async {
        match tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()) {
            Ok(mut s) => {
                s.recv().await;
            }
            Err(_) => std::future::pending::<()>().await,
        }
    };
    #[cfg(not(unix))]
    let term = std::future::pending::<()>();
    tokio::select! {
        _ = ctrl_c => {}
        _ = term => {}
    }
}
