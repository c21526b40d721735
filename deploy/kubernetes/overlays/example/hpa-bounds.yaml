# The lab's campaign traffic: three replicas at least (one per node of its three-node
# cluster), six at most.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: impactometer
spec:
  minReplicas: 3
  maxReplicas: 6
