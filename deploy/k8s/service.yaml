# `skilldiffuser`: one address for PlanStream clients (a stream stays on the replica it opened
# on) and for the proxy. `skilldiffuser-replicas`: headless, every pod's address, which the
# proxy's consistent hash spreads episodes over.
apiVersion: v1
kind: Service
metadata:
  name: skilldiffuser
spec:
  selector: { app: skilldiffuser }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
    - { name: metrics, port: 9090, targetPort: metrics }
---
apiVersion: v1
kind: Service
metadata:
  name: skilldiffuser-replicas
spec:
  clusterIP: None
  selector: { app: skilldiffuser }
  ports:
    - { name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc }
