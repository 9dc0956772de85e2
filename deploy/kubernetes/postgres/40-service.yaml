# Any replica answers any request (SSE progress streams included), so plain round-robin.
apiVersion: v1
kind: Service
metadata:
  name: boneset
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: boneset
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
