# Copies the image's baked-in reference map (/opt/impactometer/maps/reference.json) onto the
# maps volume, once, if the volume has none. Why: the serving replicas read only /maps. On an
# empty volume they fall back to the map embedded in the binary, but once a lab map lands
# there the folder is no longer empty and, without this copy, the reference map would no
# longer be served. Idempotent (an existing /maps/reference.json is kept, never overwritten);
# the copy is atomic (a temporary name the server does not load, then a rename).
#
# The only Job that runs a shell: it relies on /bin/sh, cp and mv of the Debian base image
# (docker/Dockerfile). Drop it from your overlay if the reference map is not wanted.
apiVersion: batch/v1
kind: Job
metadata:
  name: impactometer-maps-seed
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: maps-seed
spec:
  completions: 1
  parallelism: 1
  backoffLimit: 2
  activeDeadlineSeconds: 600
  ttlSecondsAfterFinished: 86400
  template:
    metadata:
      labels:
        app.kubernetes.io/name: impactometer
        app.kubernetes.io/component: maps-seed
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
        - name: maps-seed
          image: impactometer:0.1.0
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - |
              set -eu
              if [ -e /maps/reference.json ]; then
                echo "kept /maps/reference.json"
              else
                cp /opt/impactometer/maps/reference.json /maps/.reference.json.seed-tmp
                mv /maps/.reference.json.seed-tmp /maps/reference.json
                echo "seeded /maps/reference.json from the image"
              fi
          resources:
            requests:
              cpu: 50m
              memory: 16Mi
            limits:
              cpu: 500m
              memory: 64Mi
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
      volumes:
        - name: maps
          persistentVolumeClaim:
            claimName: impactometer-maps
