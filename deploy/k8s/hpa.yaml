# Scales on CPU: the engine is CPU-bound (ONNX Runtime on the pod's cores).
# Scale-down is slow so that replicas holding long generations are not churned.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pmg
  labels:
    app.kubernetes.io/name: pmg
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: pmg
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 60
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
