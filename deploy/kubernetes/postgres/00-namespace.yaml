# The scale-out variant: several stateless replicas on PostgreSQL.
# `kubectl apply -f deploy/kubernetes/postgres/` (files apply in name order).
apiVersion: v1
kind: Namespace
metadata:
  name: boneset
  labels:
    app.kubernetes.io/part-of: boneset
    # Pods here must meet the "restricted" Pod Security Standard.
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
