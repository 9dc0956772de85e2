# Secrets: the database URL (with its password) and the API key hashes. The values here are
# placeholders: create the real Secret out of band (kubectl create secret generic, an external
# secrets operator, sealed secrets) and never commit it.
apiVersion: v1
kind: Secret
metadata:
  name: boneset-secrets
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
type: Opaque
stringData:
  # verify-full: TLS to the database, certificate and host name checked.
  database-url: postgres://boneset:CHANGE-ME@postgres.boneset.svc:5432/boneset?sslmode=verify-full
  # tenant:sha256hex[,tenant:sha256hex...] of the keys (hashes, never the keys themselves).
  api-keys: radiology:0000000000000000000000000000000000000000000000000000000000000000
