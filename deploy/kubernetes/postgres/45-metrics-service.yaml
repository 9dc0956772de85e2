# Headless: its DNS name resolves to every ready replica's address, so Prometheus scrapes each
# replica (deploy/prometheus/prometheus.yml, dns_sd_configs), not one behind the round-robin.
apiVersion: v1
kind: Service
metadata:
  name: boneset-metrics
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
    app.kubernetes.io/component: metrics
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: boneset
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
