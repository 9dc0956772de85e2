//! Throw-away PostgreSQL databases for the tests of the PostgreSQL store and of replicas.
//!
//! Each test gets its own `boneset_test_<random>` database on the server named by
//! `BONESET_TEST_POSTGRES_URL` (default [`DEFAULT_ADMIN_URL`], the server this machine kind
//! runs: trust auth, database `test`), dropped again when the [`ScratchDatabase`] is dropped,
//! even when the test panicked. Where no server answers, the test is skipped and says so on
//! the terminal; with `BONESET_REQUIRE_POSTGRES=1` (CI, which starts the server) a missing
//! server is a failure instead, so a broken CI setup cannot pass by skipping.
//!
//! Compiled for the unit tests and, with the `test-support` feature (which the crate's
//! dev-dependency on itself turns on), for the integration tests under `tests/`; never into
//! the service.

use sqlx::postgres::PgConnectOptions;
use sqlx::{Connection, Executor};
use std::io::Write;
use std::str::FromStr;
use std::time::Duration;

/// The test server: local PostgreSQL, trust auth, maintenance database `test`.
pub const DEFAULT_ADMIN_URL: &str = "postgres://postgres@127.0.0.1:5432/test";

/// A fresh database, dropped on drop.
#[derive(Debug)]
pub struct ScratchDatabase {
    admin: String,
    name: String,
    url: String,
}

/// The server tests use: `BONESET_TEST_POSTGRES_URL` or [`DEFAULT_ADMIN_URL`].
pub fn admin_url() -> String {
    std::env::var("BONESET_TEST_POSTGRES_URL").unwrap_or_else(|_| DEFAULT_ADMIN_URL.to_string())
}

/// `url` with its database (path) replaced by `db`, query parameters kept.
pub fn with_database(url: &str, db: &str) -> String {
    let (base, query) = match url.split_once('?') {
        Some((b, q)) => (b, Some(q)),
        None => (url, None),
    };
    let authority = base.find("://").map(|i| i + 3).unwrap_or(0);
    let path = base[authority..]
        .find('/')
        .map(|i| authority + i)
        .unwrap_or(base.len());
    match query {
        Some(q) => format!("{}/{db}?{q}", &base[..path]),
        None => format!("{}/{db}", &base[..path]),
    }
}

fn host_port(url: &str) -> String {
    PgConnectOptions::from_str(url)
        .map(|o| format!("{}:{}", o.get_host(), o.get_port()))
        .unwrap_or_else(|_| url.to_string())
}

/// A connection to the test server's maintenance database.
pub async fn admin_connection(admin: &str) -> Result<sqlx::PgConnection, String> {
    let opts = PgConnectOptions::from_str(admin).map_err(|e| e.to_string())?;
    match tokio::time::timeout(
        Duration::from_secs(5),
        sqlx::PgConnection::connect_with(&opts),
    )
    .await
    {
        Ok(Ok(c)) => Ok(c),
        Ok(Err(e)) => Err(e.to_string()),
        Err(_) => Err("no answer within 5 s".into()),
    }
}

impl ScratchDatabase {
    /// Create a fresh database for the test `test`. `None` (after `*** SKIPPED: ... ***` on
    /// stderr) when the server cannot be reached; panics instead when
    /// `BONESET_REQUIRE_POSTGRES=1`.
    pub async fn create(test: &str) -> Option<ScratchDatabase> {
        Self::create_with(test, "").await
    }

    /// [`ScratchDatabase::create`] with `CREATE DATABASE` options (e.g. `TABLESPACE small`).
    pub async fn create_with(test: &str, options: &str) -> Option<ScratchDatabase> {
        let admin = admin_url();
        let mut conn = match admin_connection(&admin).await {
            Ok(c) => c,
            Err(e) => {
                return boneset_testkit::missing(
                    boneset_testkit::Input::Postgres,
                    format!(
                        "PostgreSQL not reachable at {} ({e}); test `{test}` did not run",
                        host_port(&admin)
                    ),
                );
            }
        };
        let name = format!("boneset_test_{}", uuid::Uuid::new_v4().simple());
        conn.execute(format!("CREATE DATABASE \"{name}\" {options}").as_str())
            .await
            .unwrap_or_else(|e| panic!("CREATE DATABASE {name}: {e}"));
        let _ = conn.close().await;
        Some(ScratchDatabase {
            url: with_database(&admin, &name),
            admin,
            name,
        })
    }

    /// The URL of the fresh database (what `boneset serve --database` takes).
    pub fn url(&self) -> &str {
        &self.url
    }

    /// The database's name.
    pub fn name(&self) -> &str {
        &self.name
    }
}

async fn drop_database(admin: &str, name: &str) -> Result<(), String> {
    let mut conn = admin_connection(admin).await?;
    // FORCE: replicas killed with kill -9 may leave sessions the server has not reaped yet.
    conn.execute(format!("DROP DATABASE IF EXISTS \"{name}\" WITH (FORCE)").as_str())
        .await
        .map_err(|e| e.to_string())?;
    let _ = conn.close().await;
    Ok(())
}

impl Drop for ScratchDatabase {
    fn drop(&mut self) {
        let (admin, name) = (self.admin.clone(), std::mem::take(&mut self.name));
        // Drop runs inside the test's runtime, which cannot be blocked on: a thread with a
        // runtime of its own does the (short) async work.
        let done = std::thread::spawn(move || {
            let rt = tokio::runtime::Builder::new_current_thread()
                .enable_all()
                .build()
                .map_err(|e| e.to_string())?;
            rt.block_on(drop_database(&admin, &name))
        })
        .join();
        if let Ok(Err(e)) = done {
            let _ = writeln!(
                std::io::stderr(),
                "warning: could not drop test database {}: {e}",
                self.url
            );
        }
    }
}

#[cfg(test)]
mod tests {
    #[test]
    fn database_is_replaced_in_urls() {
        use super::with_database;
        assert_eq!(
            with_database("postgres://postgres@127.0.0.1:5432/test", "x"),
            "postgres://postgres@127.0.0.1:5432/x"
        );
        assert_eq!(
            with_database("postgresql://u:p@h/test?sslmode=disable", "x"),
            "postgresql://u:p@h/x?sslmode=disable"
        );
        assert_eq!(with_database("postgres://h:1", "x"), "postgres://h:1/x");
    }
}
