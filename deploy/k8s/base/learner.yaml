# The learner: the PPO update. A StatefulSet so that it keeps its data
# volume and a stable DNS name, preco-learner-0.preco-learner.<ns>.svc, which
# it advertises to the coordinator; actors push rollouts there.
apiVersion: v1
kind: Service
metadata:
  name: preco-learner
  labels:
    app.kubernetes.io/component: learner
spec:
  clusterIP: None # headless: one DNS record per pod, no load balancing
  # The learner registers with the coordinator itself; its name must resolve
  # as soon as it does, not only once the readiness probe passes.
  publishNotReadyAddresses: true
  selector:
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50052
      targetPort: grpc
    - name: metrics
      port: 9092
      targetPort: metrics
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: preco-learner
  labels:
    app.kubernetes.io/component: learner
spec:
  serviceName: preco-learner # the headless Service above gives the pod DNS names
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9092"
        prometheus.io/path: /metrics
    spec:
      automountServiceAccountToken: false # preco never calls the Kubernetes API
      enableServiceLinks: false # keep PRECO_* service env vars out of clap's way
      terminationGracePeriodSeconds: 15 # preco drains within 5 s of SIGTERM
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001 # the data volume is writable by uid 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: learner
          image: preco:local
          imagePullPolicy: IfNotPresent
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: POD_NAMESPACE
              valueFrom:
                fieldRef:
                  fieldPath: metadata.namespace
            # The rayon pool follows the CPU limit (rounded up), not the node.
            - name: RAYON_NUM_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: learner
                  resource: limits.cpu
                  divisor: "1"
          envFrom:
            - configMapRef:
                name: preco-config # coordinator address, TLS paths, log level
          args:
            - learner
            - --listen=0.0.0.0:50052
            # The stable name (POD_NAME + headless Service), not the pod IP,
            # which changes on restart; https:// since the port speaks TLS.
            # The certificate needs a SAN *.preco-learner.<ns>.svc.
            - --advertise=https://$(POD_NAME).preco-learner.$(POD_NAMESPACE).svc:50052
            - --learner-id=$(POD_NAME) # same id across restarts
            - --data=/data
            - --metrics=0.0.0.0:9092
            - --health-listen=0.0.0.0:50062
            - --token-file=/etc/preco/token # the bearer token it sends
          ports:
            - name: grpc
              containerPort: 50052
            - name: metrics
              containerPort: 9092
            - name: health
              containerPort: 50062
          # Native gRPC probes cannot speak TLS: they use the plaintext
          # health-only port.
          readinessProbe:
            grpc:
              port: 50062
            periodSeconds: 5
          livenessProbe:
            grpc:
              port: 50062
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
          resources:
            requests:
              cpu: "2"
              memory: 4Gi
            limits:
              cpu: "4"
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: data
              mountPath: /data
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
          emptyDir:
            sizeLimit: 1Gi
  volumeClaimTemplates:
    # Checkpoints and outputs of each job; kept across pod restarts and
    # reschedules (PVC preco-learner-data-preco-learner-0).
    - metadata:
        name: data
        labels:
          app.kubernetes.io/name: preco
          app.kubernetes.io/component: learner
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests:
            storage: 20Gi
