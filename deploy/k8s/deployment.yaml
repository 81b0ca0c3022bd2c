# The pmg service: HTTP (JSON, SSE, /metrics) on 8080, gRPC on 50051.
# The image (see the Dockerfile) carries the model bundle at /opt/pmg/bundle
# and the ONNX Runtime library (ORT_DYLIB_PATH is set in the image).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: pmg
  labels:
    app.kubernetes.io/name: pmg
    app.kubernetes.io/component: server
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: pmg
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # Never go below the current capacity during a rollout: a new pod must
      # be ready (model loaded) before an old one is drained.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: pmg
        app.kubernetes.io/component: server
      annotations:
        # For Prometheus setups that discover pods by annotation.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Drain budget: preStop sleep (5 s) + PMG_DRAIN_TIMEOUT (30 s) + margin.
      # SIGTERM makes the service report not ready, refuse new work with 503
      # and wait for in-flight requests up to PMG_DRAIN_TIMEOUT.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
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
              app.kubernetes.io/name: pmg
      containers:
        - name: pmg
          image: pmg:0.1.0 # set to your registry's image (docker build -t ... .)
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: PMG_BUNDLE
              value: /opt/pmg/bundle
            - name: PMG_HOST
              value: 0.0.0.0
            - name: PMG_PORT
              value: "8080"
            - name: PMG_GRPC_PORT
              value: "50051"
            - name: PMG_QUEUE_CAPACITY
              value: "64"
            - name: PMG_MAX_BATCH
              value: "8"
            - name: PMG_REQUEST_TIMEOUT
              value: "300"
            - name: PMG_DRAIN_TIMEOUT
              value: "30"
            # One engine worker with one ONNX Runtime intra-op thread: a pod uses
            # about one core (the CPU request below); scale out with replicas
            # (hpa.yaml), not workers or threads. Without PMG_WORKERS the server
            # would start one worker per core of its CPU limit (2).
            - name: PMG_WORKERS
              value: "1"
            - name: PMG_THREADS
              value: "1"
            - name: PMG_LOG_FORMAT
              value: json
            - name: RUST_LOG
              value: info
          resources:
            # The request is what the engine thread can use (one core), so the
            # HPA's 70% target is reached when the engine is busy; the limit
            # leaves room for HTTP/gRPC and JSON work beside it.
            requests:
              cpu: "1"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          # Liveness answers as soon as the ports are bound; readiness only
          # once the model is loaded (and goes false again on SIGTERM).
          startupProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            # Up to 5 minutes to load and warm the model.
            failureThreshold: 60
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
            timeoutSeconds: 2
            failureThreshold: 2
            successThreshold: 1
          lifecycle:
            preStop:
              # Let endpoints and load balancers drop this pod before the
              # server stops taking connections.
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            sizeLimit: 256Mi
