# One replica, always: SQLite is one process's database. No HPA and no PodDisruptionBudget
# (a budget for a single pod either blocks every node drain or allows the eviction anyway);
# use the PostgreSQL variant when one pod is not enough or downtime during drains is not
# acceptable.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: boneset
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
    app.kubernetes.io/component: api
spec:
  replicas: 1
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: boneset
  # Recreate: the old pod releases the volume (and the database) before the new one starts;
  # never two processes on one SQLite file.
  strategy:
    type: Recreate
  template:
    metadata:
      labels:
        app.kubernetes.io/name: boneset
        app.kubernetes.io/component: api
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false
      # SIGTERM: stop claiming, readiness false, running jobs get BONESET_SHUTDOWN_GRACE_SECONDS
      # (20) to finish, then go back to the queue (on the volume) for the next pod.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # The volume is made writable for the service's group.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: boneset
          image: registry.example.org/boneset:0.1.0
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: boneset-config
          env:
            - name: BONESET_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: boneset-secrets
                  key: api-keys
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "4"
              memory: 8Gi
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 30
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 3
            failureThreshold: 2
          securityContext:
            allowPrivilegeEscalation: false
            privileged: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: data
              mountPath: /var/lib/boneset
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: data
          persistentVolumeClaim:
            claimName: boneset-data
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
