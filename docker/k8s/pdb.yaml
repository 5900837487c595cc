# Keeps at least one pod serving through node drains and cluster upgrades.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: detarnet
  labels:
    app.kubernetes.io/name: detarnet
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: detarnet
