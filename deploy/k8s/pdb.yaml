# Voluntary disruptions (node drains, upgrades) keep at least one replica serving. Episodes on an
# evicted replica are lost: the client gets NOT_FOUND and starts them again (docs/deploy.md).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: skilldiffuser
spec:
  minAvailable: 1
  selector:
    matchLabels: { app: skilldiffuser }
