# The SQLite database and the content-addressed uploads and results: patient data. Back it up
# (docs/operating.md) and size it for BONESET_RETENTION_HOURS of uploads.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: boneset-data
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 50Gi
