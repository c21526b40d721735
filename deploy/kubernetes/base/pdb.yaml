# Voluntary disruptions (node drains, cluster upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: impactometer
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: impactometer
      app.kubernetes.io/component: server
  # A pod that is not ready (crash-looping) may always be evicted: it serves nothing, and
  # must not block a node drain.
  unhealthyPodEvictionPolicy: AlwaysAllow
