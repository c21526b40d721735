# Joins the parts written by ../build into one map, after the build Job has completed:
#
#   kubectl wait --for=condition=complete job/impactometer-map-build... && kubectl apply -k ...
#
# `map merge` checks that the parts belong together (same settings, rig and extractor, every
# shard exactly once) and writes the map atomically, so the serving replicas, which poll
# /maps every IMPACTOMETER_MAPS_WATCH_S seconds, never read half a file. Applied too early it
# fails, naming the missing shards, and changes nothing.
apiVersion: batch/v1
kind: Job
metadata:
  name: impactometer-map-merge
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: map-merge
spec:
  completions: 1
  parallelism: 1
  # A merge that fails on its input fails again: one retry, for a lost node.
  backoffLimit: 1
  activeDeadlineSeconds: 1800
  # A replacement pod starts only once the pod it replaces has fully terminated (not while
  # it is still shutting down on a lost node): never two pods writing the same file on the
  # shared volume.
  podReplacementPolicy: Failed
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: impactometer
        app.kubernetes.io/component: map-merge
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: map-merge
          image: impactometer:0.1.0
          imagePullPolicy: IfNotPresent
          # A folder argument: every *.part.json in it. The output is at the top of /maps,
          # where the server loads it from.
          args:
            - map
            - merge
            - /maps/parts/custom
            - -o
            - /maps/custom.json
          # Reads every part and writes the whole map: memory for both.
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            runAsNonRoot: true
            runAsUser: 10001
            runAsGroup: 10001
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: maps
              mountPath: /maps
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: maps
          persistentVolumeClaim:
            claimName: impactometer-maps
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
