# Voluntary disruptions (node drains, upgrades) take one replica at a time; its running job
# is handed back on SIGTERM and another replica claims it.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: boneset
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: boneset
