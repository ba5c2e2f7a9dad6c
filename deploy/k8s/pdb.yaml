# Voluntary disruptions (node drains, cluster upgrades) take down one replica at a time, so the
# others keep serving while it drains.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: diffclone
  labels:
    app.kubernetes.io/name: diffclone
    app.kubernetes.io/component: policy-server
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: diffclone
      app.kubernetes.io/component: policy-server
