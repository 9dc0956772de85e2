# Non-secret configuration, as environment variables (docs/operating.md lists every setting).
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
  BONESET_CORS_ORIGINS: https://planner.example.org
  # One reconstruction per pod with as many engine threads as the CPU limit: the HPA then
  # scales pods with the work.
  BONESET_CONCURRENT_JOBS: "1"
  BONESET_ENGINE_THREADS: "2"
  BONESET_DATABASE_MAX_CONNECTIONS: "10"
  BONESET_LEASE_SECONDS: "30"
  BONESET_MAX_QUEUED: "1000"
  BONESET_MAX_QUEUED_PER_TENANT: "100"
  BONESET_RETENTION_HOURS: "72"
  BONESET_SHUTDOWN_GRACE_SECONDS: "20"
  BONESET_LOG: info
