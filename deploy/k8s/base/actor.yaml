# Actors: stateless physics workers. They lease work from the coordinator
# and push rollouts to the learner it names. Scale with `replicas`.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: preco-actor
  labels:
    app.kubernetes.io/component: actor
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/component: actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9093"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false # preco never calls the Kubernetes API
      enableServiceLinks: false # keep PRECO_* service env vars out of clap's way
      terminationGracePeriodSeconds: 15 # preco drains within 5 s of SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      # Spread actors over nodes when there is room (physics is CPU-bound).
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: preco
              app.kubernetes.io/component: actor
      containers:
        - name: actor
          image: preco:local
          imagePullPolicy: IfNotPresent
          env:
            # The rayon pool follows the CPU limit (rounded up), not the node.
            - name: RAYON_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: actor
                  resource: limits.cpu
                  divisor: "1"
          envFrom:
            - configMapRef:
                name: preco-config # coordinator address, TLS paths, log level
          args:
            - actor
            - --metrics=0.0.0.0:9093
            - --health-listen=0.0.0.0:50063
            - --token-file=/etc/preco/token # the bearer token it sends
          ports:
            - name: metrics
              containerPort: 9093
            - name: health
              containerPort: 50063
          # Native gRPC probes cannot speak TLS: they use the plaintext
          # health-only port.
          readinessProbe:
            grpc:
              port: 50063
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50063
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "1"
              memory: 1Gi
            limits:
              cpu: "2"
              memory: 2Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: secrets
              mountPath: /etc/preco
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: secrets
          secret:
            secretName: preco-secrets
            defaultMode: 0440 # readable by fsGroup 10001 only
        - name: tmp
          emptyDir: # stateless: scratch space only
            sizeLimit: 256Mi
