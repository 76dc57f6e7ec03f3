# The coordinator: job API and cluster protocol (TLS, 50051), Prometheus
# metrics (9091), plaintext grpc.health.v1 for the kubelet's probes (50061).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: preco-coordinator-store
  labels:
    app.kubernetes.io/component: coordinator
spec:
  accessModes: [ReadWriteOnce]
  resources:
    requests:
      storage: 10Gi # jobs.redb is small; job artifacts live here too
---
apiVersion: v1
kind: Service
metadata:
  name: preco-coordinator
  labels:
    app.kubernetes.io/component: coordinator
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/component: coordinator
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
    - name: metrics
      port: 9091
      targetPort: metrics
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: preco-coordinator
  labels:
    app.kubernetes.io/component: coordinator
spec:
  replicas: 1 # one writer of the redb store
  strategy:
    type: Recreate # the old pod must let go of jobs.redb (and the RWO volume) first
  selector:
    matchLabels:
      app.kubernetes.io/component: coordinator
  template:
    metadata:
      labels:
        app.kubernetes.io/component: coordinator
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9091"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false # preco never calls the Kubernetes API
      enableServiceLinks: false # keep PRECO_COORDINATOR_* service env vars out of clap's way
      terminationGracePeriodSeconds: 15 # preco drains within 5 s of SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001 # the PVC is writable by uid 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: coordinator
          image: preco:local
          imagePullPolicy: IfNotPresent
          args:
            - coordinator
            - --listen=0.0.0.0:50051
            - --store=/data/jobs.redb
            - --artifacts=/data/artifacts
            - --metrics=0.0.0.0:9091
            - --health-listen=0.0.0.0:50061
            - --token-file=/etc/preco/tokens # accepted bearer tokens, one per line
          envFrom:
            - configMapRef:
                name: preco-config # TLS paths, lease, log level
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9091
            - name: health
              containerPort: 50061
          # Native gRPC probes cannot speak TLS: they use the plaintext
          # health-only port.
          readinessProbe:
            grpc:
              port: 50061
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50061
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              cpu: 500m
              memory: 512Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: store
              mountPath: /data
            - name: secrets
              mountPath: /etc/preco
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: store
          persistentVolumeClaim:
            claimName: preco-coordinator-store
        - name: secrets
          secret:
            secretName: preco-secrets
            defaultMode: 0440 # readable by fsGroup 10001 only
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
