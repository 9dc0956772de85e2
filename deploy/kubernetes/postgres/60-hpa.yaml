# Reconstructions are CPU-bound and each pod runs one at a time, so CPU use follows the queue.
# (Scaling on the queue itself needs a metrics adapter for boneset_queue_depth; CPU does not.)
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: boneset
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: boneset
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    # Scale down slowly: a removed pod hands its running job back, which then starts over.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
