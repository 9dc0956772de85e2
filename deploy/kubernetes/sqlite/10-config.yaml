# Non-secret configuration, as environment variables (docs/operating.md lists every setting).
# No BONESET_DATABASE_URL: SQLite (WAL) and the uploads live in BONESET_DATA_DIR.
apiVersion: v1
kind: ConfigMap
metadata:
  name: boneset-config
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
data:
  BONESET_MODE: production
  BONESET_LISTEN: 0.0.0.0:8080
  BONESET_DATA_DIR: /var/lib/boneset
  BONESET_CORS_ORIGINS: https://planner.example.org
  # One pod does all the work: run as many jobs as its CPU limit allows.
  BONESET_CONCURRENT_JOBS: "2"
  BONESET_ENGINE_THREADS: "4"
  BONESET_LEASE_SECONDS: "30"
  BONESET_MAX_QUEUED: "1000"
  BONESET_MAX_QUEUED_PER_TENANT: "100"
  BONESET_RETENTION_HOURS: "72"
  BONESET_SHUTDOWN_GRACE_SECONDS: "20"
  BONESET_LOG: info
