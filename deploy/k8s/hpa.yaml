# Planning is CPU-bound on the model thread; add replicas when it stays busy.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: skilldiffuser
spec:
  scaleTargetRef: { apiVersion: apps/v1, kind: Deployment, name: skilldiffuser }
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: { type: Utilization, averageUtilization: 70 }
  behavior:
    # Scaling in ends the episodes of the removed replica: do it slowly.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies: [{ type: Pods, value: 1, periodSeconds: 300 }]
