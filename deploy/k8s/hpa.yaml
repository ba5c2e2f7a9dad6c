# Scales the Deployment on CPU: a replica's batcher keeps its CPU busy while it has work, so CPU
# tracks load. 70% of the request, 2 to 8 replicas; scale down slowly, one pod a minute after
# 5 minutes of lower load, since each removed pod ends its robots' Control streams.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: diffclone
  labels:
    app.kubernetes.io/name: diffclone
    app.kubernetes.io/component: policy-server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: diffclone
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - {type: Pods, value: 1, periodSeconds: 60}
