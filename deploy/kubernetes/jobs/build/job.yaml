# A sharded map build: one Indexed Job, one pod per shard. Pod K (JOB_COMPLETION_INDEX=K,
# set by the Job controller) computes its deterministic share of the grid and writes
# parts/<id>/shard-K.part.json on the maps volume; ../merge joins the parts into <id>.json.
#
# completions, parallelism and IMPACTOMETER_SHARD_COUNT must be equal (the validation script
# checks it): the shard count is read by the binary, the completions by Kubernetes.
#
# Jobs are immutable: to build again, delete the finished Job first (or wait for
# ttlSecondsAfterFinished), then apply.
apiVersion: batch/v1
kind: Job
metadata:
  name: impactometer-map-build
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: map-build
spec:
  completionMode: Indexed
  completions: 7
  parallelism: 7
  # Each shard is retried on its own (a node lost mid-build costs one shard, not the
  # build); a shard failing 3 times fails the Job at once (maxFailedIndexes 0), since the
  # merge needs every shard.
  backoffLimitPerIndex: 2
  maxFailedIndexes: 0
  activeDeadlineSeconds: 3600
  # A replacement pod starts only once the pod it replaces has fully terminated (not while
  # it is still shutting down on a lost node): never two pods writing the same file on the
  # shared volume.
  podReplacementPolicy: Failed
  # Deleted a day after it finished; the parts stay on the volume.
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: impactometer
        app.kubernetes.io/component: map-build
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        # Makes the volume writable by the Jobs where the volume type supports fsGroup.
        fsGroup: 10001
        fsGroupChangePolicy: OnRootMismatch
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: map-build
          image: impactometer:0.1.0
          imagePullPolicy: IfNotPresent
          # Without grid flags: the reference grid (the pressure nodes, masses and drop
          # heights of maps/reference.json) on the rig of the ConfigMap. Overlays replace the
          # whole list (see overlays/example/map-build).
          args:
            - map
            - build
            - --id
            - custom
            - --rig
            - /config/rig.json
            - -o
            - /maps/parts/custom/shard-$(JOB_COMPLETION_INDEX).part.json
          env:
            - name: IMPACTOMETER_SHARD_COUNT
              value: "7"
          # A build is CPU-bound, one core per shard (the limit makes the binary see one
          # core, so the pod runs one simulation thread); memory is what the build keeps
          # per node of its share (features and two channels of the peak-to-peak subset).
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
            - name: rig
              mountPath: /config
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: maps
          persistentVolumeClaim:
            claimName: impactometer-maps
        - name: rig
          configMap:
            name: impactometer-rig
            items:
              - key: rig.json
                path: rig.json
        - name: tmp
          emptyDir:
            sizeLimit: 64Mi
