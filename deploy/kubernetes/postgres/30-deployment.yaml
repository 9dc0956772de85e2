apiVersion: apps/v1
kind: Deployment
metadata:
  name: boneset
  namespace: boneset
  labels:
    app.kubernetes.io/name: boneset
    app.kubernetes.io/component: api
spec:
  # The HPA owns the replica count once applied; this is the starting point.
  replicas: 3
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: boneset
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Replicas are stateless: surge one, never drop below the wanted count.
      maxSurge: 1
      maxUnavailable: 0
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
      # (20) to finish, then are handed back to the queue; 60 s leaves room for all of it.
      terminationGracePeriodSeconds: 60
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: boneset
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
            - name: BONESET_DATABASE_URL
              valueFrom:
                secretKeyRef:
                  name: boneset-secrets
                  key: database-url
            - name: BONESET_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: boneset-secrets
                  key: api-keys
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 4Gi
          # Start-up waits for the database (up to ~30 s) and migrates it.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 45
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # Ready while the database answers and the pod is not draining.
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
            - name: tmp
              mountPath: /tmp
      volumes:
        # Nothing is kept locally (PostgreSQL holds uploads and results); /tmp is only for
        # libraries that insist on a writable temporary directory.
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
