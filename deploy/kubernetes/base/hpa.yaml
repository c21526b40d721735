# CPU-driven scaling: identification is CPU-bound (~25 us each) and memory stays flat under
# load (~45 MB at 8,000/s), so CPU is the signal. 70 % of the 250m request is ~175m, about
# 7,000 identifications/s per pod before another is added.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: impactometer
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: impactometer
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
    # Up fast (a test campaign starts at once), down slowly: a pod removed drains for up to
    # a minute and its streams are closed (1001), so do not flap.
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 30
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
