# The policy server. One model thread per replica: a replica uses one core for planning and a
# little more for gRPC and the language encoder; scale out with replicas (hpa.yaml), and route
# unary Plan calls of one episode to one replica (envoy.yaml).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: skilldiffuser
spec:
  replicas: 2
  selector:
    matchLabels: { app: skilldiffuser }
  template:
    metadata:
      labels: { app: skilldiffuser }
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
    spec:
      # The server drains for SKILLDIFFUSER_SHUTDOWN_GRACE_SECS after SIGTERM; give it that and 10 s.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: server
          image: skilldiffuser-server:0.1.0
          imagePullPolicy: IfNotPresent
          ports:
            - { name: grpc, containerPort: 50051 }
            - { name: metrics, containerPort: 9090 }
          env:
            # The checkpoint comes from the image layer (/models/*); mount a volume at /models
            # to serve your own.
            - { name: SKILLDIFFUSER_CHECKPOINT, value: /models/mt10-state }
            - { name: SKILLDIFFUSER_ADDR, value: "0.0.0.0:50051" }
            - { name: SKILLDIFFUSER_METRICS_ADDR, value: "0.0.0.0:9090" }
            - { name: SKILLDIFFUSER_SHUTDOWN_GRACE_SECS, value: "20" }
            - { name: SKILLDIFFUSER_LOG_FORMAT, value: json }
            # Both cores of the limit for the planner's matrix products (`serve --threads`): on
            # loopback, 16 concurrent episodes got 1.2x the replans/s of one thread (docs/deploy.md).
            - { name: SKILLDIFFUSER_THREADS, value: "2" }
            # Behind the proxy (envoy.yaml) an episode's calls arrive over the proxy's connections,
            # so episodes cannot belong to a connection (docs/deploy.md, "Security"). Either let
            # them belong to nobody, as here (anyone who reaches the pod and names an id may step
            # it), or turn on API keys, which own episodes through any proxy: delete this entry
            # and uncomment the next, with a Secret holding one key per line under `keys`.
            - { name: SKILLDIFFUSER_EPISODE_OWNER, value: none }
            # - { name: SKILLDIFFUSER_API_KEYS_FILE, value: /etc/skilldiffuser/keys }
          # Sized from a measured run (docs/deploy.md): the model thread keeps one core busy
          # under load and its products use the second; RSS stays under 400 MiB with the default
          # limits.
          resources:
            requests: { cpu: "1", memory: 512Mi }
            limits: { cpu: "2", memory: 1Gi }
          # SERVING only once the checkpoint is loaded and warm (a few seconds).
          startupProbe:
            grpc: { port: 50051 }
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            grpc: { port: 50051 }
            periodSeconds: 5
          livenessProbe:
            grpc: { port: 50051 }
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: { drop: [ALL] }
