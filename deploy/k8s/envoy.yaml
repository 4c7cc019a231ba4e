# The gRPC-aware proxy in front of the replicas: point unary clients at skilldiffuser-proxy:50051.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: skilldiffuser-proxy
spec:
  replicas: 1
  selector:
    matchLabels: { app: skilldiffuser-proxy }
  template:
    metadata:
      labels: { app: skilldiffuser-proxy }
    spec:
      containers:
        - name: envoy
          image: envoyproxy/envoy:v1.32.3
          args: ["-c", "/etc/envoy/envoy-config.yaml"]
          ports:
            - { name: grpc, containerPort: 50051 }
          readinessProbe:
            tcpSocket: { port: grpc }
          resources:
            requests: { cpu: 100m, memory: 64Mi }
            limits: { cpu: "1", memory: 256Mi }
          volumeMounts:
            - { name: config, mountPath: /etc/envoy }
      volumes:
        - name: config
          configMap: { name: skilldiffuser-envoy }
---
apiVersion: v1
kind: Service
metadata:
  name: skilldiffuser-proxy
spec:
  selector: { app: skilldiffuser-proxy }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
