apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cddm
  labels: {app: cddm}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app: cddm}
