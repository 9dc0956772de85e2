//! `boneset serve` configuration: flags and `BONESET_*` environment variables, API keys,
//! and the start-up checks (production needs keys; development listens on loopback only).

use clap::{Args, ValueEnum};
use std::collections::HashMap;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

/// How the service runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum Mode {
    /// Loopback only, no keys needed, permissive CORS; for a developer's machine.
    Development,
    /// API keys required, explicit CORS allow-list, any listen address.
    Production,
}

/// Flags of `boneset serve`; every flag has a `BONESET_*` environment variable.
#[derive(Debug, Clone, Args)]
pub struct ServeArgs {
    /// `development` (loopback, no keys) or `production` (keys required).
    #[arg(long, env = "BONESET_MODE", value_enum, default_value = "development")]
    pub mode: Mode,
    /// Listen address [default: 127.0.0.1:8080; production 0.0.0.0:8080].
    #[arg(long, env = "BONESET_LISTEN")]
    pub listen: Option<SocketAddr>,
    /// Data directory: the SQLite database and the uploaded files.
    #[arg(long, env = "BONESET_DATA_DIR", default_value = "data")]
    pub data_dir: PathBuf,
    /// Database URL: unset for the embedded SQLite store in the data directory (one process);
    /// `postgres://user:password@host:5432/db` for PostgreSQL (any number of replicas).
    #[arg(long, env = "BONESET_DATABASE_URL", hide_env_values = true)]
    pub database: Option<String>,
    /// Connections in this process's PostgreSQL pool (ignored with SQLite).
    #[arg(long, env = "BONESET_DATABASE_MAX_CONNECTIONS", default_value_t = 10)]
    pub database_max_connections: u32,
    /// Milliseconds a request waits for a PostgreSQL connection before it is answered 503
    /// with `Retry-After` (the database down or unreachable, or every connection busy).
    #[arg(long, env = "BONESET_DATABASE_TIMEOUT_MS", default_value_t = 2000)]
    pub database_timeout_ms: u64,
    /// JSON file of API keys: `{"keys": [{"tenant": "...", "sha256": "<hex of the key>"}]}`.
    #[arg(long, env = "BONESET_API_KEYS_FILE")]
    pub api_keys_file: Option<PathBuf>,
    /// API keys as `tenant:sha256hex[,tenant:sha256hex...]` (hashes, never the keys).
    #[arg(long, env = "BONESET_API_KEYS", hide_env_values = true)]
    pub api_keys: Option<String>,
    /// Origins allowed by CORS in production (comma-separated); development allows any.
    #[arg(long, env = "BONESET_CORS_ORIGINS", value_delimiter = ',')]
    pub cors_origins: Vec<String>,
    /// Jobs run at the same time in this process (0: accept jobs but run none here).
    #[arg(long, env = "BONESET_CONCURRENT_JOBS", default_value_t = 1)]
    pub concurrent_jobs: usize,
    /// Threads of the engine's Rayon pool [default: the number of cores].
    #[arg(long, env = "BONESET_ENGINE_THREADS")]
    pub engine_threads: Option<usize>,
    /// How much lower than the HTTP side the engine threads are scheduled: a nice increment
    /// (0-19) applied to each engine thread on Linux, so that polls and uploads stay fast
    /// while reconstructions keep every core busy. 0 keeps one priority for all threads.
    #[arg(long, env = "BONESET_ENGINE_NICE", default_value_t = 10,
          value_parser = clap::value_parser!(i32).range(0..=19))]
    pub engine_nice: i32,
    /// Queued jobs over all tenants; beyond it job creation answers 503.
    #[arg(long, env = "BONESET_MAX_QUEUED", default_value_t = 1000)]
    pub max_queued: u64,
    /// Queued jobs per tenant; beyond it job creation answers 429.
    #[arg(long, env = "BONESET_MAX_QUEUED_PER_TENANT", default_value_t = 100)]
    pub max_queued_per_tenant: u64,
    /// Largest request body, bytes (case uploads); beyond it the answer is 413.
    #[arg(long, env = "BONESET_MAX_BODY_BYTES", default_value_t = 512 * 1024 * 1024)]
    pub max_body_bytes: usize,
    /// Uploads received at once (each may hold up to the body limit in memory); beyond it
    /// uploads answer 503. 0: this process takes no uploads.
    #[arg(long, env = "BONESET_MAX_CONCURRENT_UPLOADS", default_value_t = 4)]
    pub max_concurrent_uploads: usize,
    /// Fragments per case.
    #[arg(long, env = "BONESET_MAX_FRAGMENTS", default_value_t = 32)]
    pub max_fragments: usize,
    /// Triangles per mesh.
    #[arg(long, env = "BONESET_MAX_TRIANGLES", default_value_t = 2_000_000)]
    pub max_triangles: usize,
    /// Points per fracture line.
    #[arg(long, env = "BONESET_MAX_LINE_POINTS", default_value_t = 100_000)]
    pub max_line_points: usize,
    /// Voxels of a labelled volume (checked on its header, before any voxel is read); the
    /// default is 512 x 512 x 1000.
    #[arg(long, env = "BONESET_MAX_VOLUME_VOXELS", default_value_t = boneset_io::DEFAULT_MAX_VOLUME_VOXELS)]
    pub max_volume_voxels: u64,
    /// Lease of a running job, seconds; a worker that stops heartbeating loses the job
    /// after this long and it runs again.
    #[arg(long, env = "BONESET_LEASE_SECONDS", default_value_t = 30)]
    pub lease_seconds: u64,
    /// Leases a job may lose (crashes, kills) before it fails.
    #[arg(long, env = "BONESET_MAX_LOST_LEASES", default_value_t = 3)]
    pub max_lost_leases: i64,
    /// Finished jobs, results and uploads are deleted this many hours after they finished.
    #[arg(long, env = "BONESET_RETENTION_HOURS", default_value_t = 72)]
    pub retention_hours: u64,
    /// Time allowed for one request (uploads included), seconds.
    #[arg(long, env = "BONESET_REQUEST_TIMEOUT_SECONDS", default_value_t = 300)]
    pub request_timeout_seconds: u64,
    /// On shutdown, running jobs get this long to finish before they are handed back.
    #[arg(long, env = "BONESET_SHUTDOWN_GRACE_SECONDS", default_value_t = 20)]
    pub shutdown_grace_seconds: u64,
    /// Allow webhooks to loopback and private addresses (refused by default).
    #[arg(long, env = "BONESET_WEBHOOK_ALLOW_PRIVATE")]
    pub webhook_allow_private: bool,
    /// Attempts per webhook delivery before giving up.
    #[arg(long, env = "BONESET_WEBHOOK_MAX_ATTEMPTS", default_value_t = 8)]
    pub webhook_max_attempts: i64,
    /// First retry delay of a webhook, ms; doubles per attempt (capped at one hour).
    #[arg(long, env = "BONESET_WEBHOOK_BACKOFF_MS", default_value_t = 2000)]
    pub webhook_backoff_ms: u64,
    /// JSON file of the tenants' DICOMweb archives (a mounted secret: it holds credentials):
    /// `{"endpoints": [{"tenant": "...", "stow_url": "https://.../dicom-web/studies",
    /// "bearer_token": "..." | "basic": {"username": "...", "password": "..."}}]}`. A succeeded
    /// job's best solution is stored there by STOW-RS unless the job opts out.
    #[arg(long, env = "BONESET_DICOMWEB_FILE")]
    pub dicomweb_file: Option<PathBuf>,
    /// Allow DICOMweb archives on loopback and private addresses (refused by default).
    #[arg(long, env = "BONESET_DICOMWEB_ALLOW_PRIVATE")]
    pub dicomweb_allow_private: bool,
    /// Attempts per DICOMweb push before giving up.
    #[arg(long, env = "BONESET_DICOMWEB_MAX_ATTEMPTS", default_value_t = 10)]
    pub dicomweb_max_attempts: i64,
    /// First retry delay of a DICOMweb push, ms; doubles per attempt (capped at one hour).
    #[arg(long, env = "BONESET_DICOMWEB_BACKOFF_MS", default_value_t = 5000)]
    pub dicomweb_backoff_ms: u64,
    /// Time allowed for one STOW-RS request, seconds.
    #[arg(long, env = "BONESET_DICOMWEB_TIMEOUT_SECONDS", default_value_t = 120)]
    pub dicomweb_timeout_seconds: u64,
    /// How often idle workers look for work queued by other processes, ms.
    #[arg(long, env = "BONESET_POLL_MS", default_value_t = 1000)]
    pub poll_ms: u64,
    /// Log filter (tracing `EnvFilter` syntax).
    #[arg(long, env = "BONESET_LOG", default_value = "info")]
    pub log: String,
    /// Fault injection for the failure tests (`NAME` or `NAME=ARG`); see `jobs::failpoint`.
    /// Test builds only: the service binary has no such flag.
    #[cfg(any(test, feature = "test-support"))]
    #[arg(long, env = "BONESET_FAILPOINT", hide = true)]
    pub failpoint: Option<String>,
}

/// A tenant id, as bound to an API key.
pub type Tenant = String;

/// The tenant of every request in development mode without keys.
pub const DEV_TENANT: &str = "dev";

/// The validated configuration the server runs with.
#[derive(Debug, Clone)]
pub struct Config {
    /// The flags as given.
    pub args: ServeArgs,
    /// Where to listen.
    pub listen: SocketAddr,
    /// SHA-256 (hex) of each API key -> tenant. Empty: no authentication (development only).
    pub keys: HashMap<String, Tenant>,
    /// Limits applied to uploads.
    pub limits: boneset_io::Limits,
    /// Each tenant's DICOMweb archive (credentials inside: never log this map).
    pub dicomweb: HashMap<Tenant, crate::jobs::dicomweb::Endpoint>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct KeysFile {
    keys: Vec<KeyEntry>,
}

#[derive(serde::Deserialize)]
#[serde(deny_unknown_fields)]
struct KeyEntry {
    tenant: String,
    sha256: String,
}

fn add_key(keys: &mut HashMap<String, Tenant>, tenant: &str, hash: &str) -> Result<(), String> {
    let hash = hash.trim().to_ascii_lowercase();
    if hash.len() != 64 || !hash.bytes().all(|b| b.is_ascii_hexdigit()) {
        return Err(format!(
            "API key of tenant `{tenant}`: expected the 64 hex digits of the key's SHA-256 (e.g. `printf %s \"$KEY\" | sha256sum`), never the key itself"
        ));
    }
    if tenant.is_empty()
        || tenant.len() > 64
        || !tenant
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b"_.-".contains(&b))
    {
        return Err(format!(
            "tenant `{tenant}`: use 1-64 characters of [A-Za-z0-9_.-]"
        ));
    }
    if keys.insert(hash, tenant.to_string()).is_some() {
        return Err(format!("API key of tenant `{tenant}` is configured twice"));
    }
    Ok(())
}

impl Config {
    /// Check the flags and load the keys. Refuses production without keys and development
    /// on a non-loopback address.
    pub fn from_args(args: ServeArgs) -> Result<Config, String> {
        let listen = args.listen.unwrap_or_else(|| match args.mode {
            Mode::Development => SocketAddr::from(([127, 0, 0, 1], 8080)),
            Mode::Production => SocketAddr::from(([0, 0, 0, 0], 8080)),
        });
        let mut keys = HashMap::new();
        if let Some(path) = &args.api_keys_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| format!("API keys file {}: {e}", path.display()))?;
            let file: KeysFile = serde_json::from_str(&text)
                .map_err(|e| format!("API keys file {}: {e}", path.display()))?;
            for k in file.keys {
                add_key(&mut keys, &k.tenant, &k.sha256)?;
            }
        }
        if let Some(list) = &args.api_keys {
            for item in list.split(',').map(str::trim).filter(|s| !s.is_empty()) {
                let (tenant, hash) = item
                    .split_once(':')
                    .ok_or("BONESET_API_KEYS: expected `tenant:sha256hex[,tenant:sha256hex...]`")?;
                add_key(&mut keys, tenant.trim(), hash)?;
            }
        }
        match args.mode {
            Mode::Production if keys.is_empty() => {
                return Err("production mode needs API keys (BONESET_API_KEYS or BONESET_API_KEYS_FILE); refusing to start without authentication".into())
            }
            Mode::Development if !listen.ip().is_loopback() => {
                return Err(format!(
                    "development mode listens on loopback only, not {listen}; use --mode production with API keys to listen on other addresses"
                ))
            }
            _ => {}
        }
        if args.database_timeout_ms < 100 || args.database_timeout_ms > 60_000 {
            return Err("--database-timeout-ms must be between 100 and 60000".into());
        }
        if args.lease_seconds == 0 {
            return Err("--lease-seconds must be at least 1".into());
        }
        if args.max_lost_leases < 1 {
            return Err("--max-lost-leases must be at least 1".into());
        }
        let limits = boneset_io::Limits {
            max_fragments: args.max_fragments,
            max_triangles_per_mesh: args.max_triangles,
            max_points_per_line: args.max_line_points,
            max_mesh_bytes: args.max_body_bytes as u64,
            max_manifest_bytes: (args.max_body_bytes as u64).min(64 * 1024 * 1024),
            max_volume_voxels: args.max_volume_voxels,
            ..boneset_io::Limits::default()
        };
        limits.validate().map_err(|e| e.to_string())?;
        let dicomweb = match &args.dicomweb_file {
            Some(path) => crate::jobs::dicomweb::load_endpoints(path, args.dicomweb_allow_private)?,
            None => HashMap::new(),
        };
        Ok(Config {
            args,
            listen,
            keys,
            limits,
            dicomweb,
        })
    }

    /// The lease of a running job.
    pub fn lease(&self) -> Duration {
        Duration::from_secs(self.args.lease_seconds)
    }
}
