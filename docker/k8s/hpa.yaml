# Scales on CPU: inference is CPU-bound (onnxruntime + SVD), so CPU utilisation relative to the
# pod's request tracks load. Requests (not limits) are the 100 % mark: with a 1-CPU request
# and a 2-CPU limit, 70 % means 0.7 CPU per pod on average.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: detarnet
  labels:
    app.kubernetes.io/name: detarnet
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: detarnet
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      # Pods are cheap to start (the model loads in well under a second) but scale-down kills
      # in-flight work only after a drain; still, avoid flapping.
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
