# The parts of ../map-build into /maps/lab.json, which the serving replicas load within
# IMPACTOMETER_MAPS_WATCH_S (5 s in this overlay).
apiVersion: batch/v1
kind: Job
metadata:
  name: impactometer-map-merge
spec:
  template:
    spec:
      containers:
        - name: map-merge
          args:
            - map
            - merge
            - /maps/parts/lab
            - -o
            - /maps/lab.json
