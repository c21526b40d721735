# The maps folder shared by every replica (read-only) and the map Jobs (read-write):
# <id>.json maps at the top, shard parts under parts/<id>/ (not loaded by the server, which
# reads only the top level's *.json).
#
# ReadWriteMany needs a storage class that offers it (NFS, CephFS, Azure Files, EFS, ...);
# most clusters' default class (a block disk) is ReadWriteOnce only and would leave this claim
# Pending. The base names no class; an overlay sets storageClassName (see overlays/example).
# The Jobs write as uid/gid 10001: the volume's root must be writable by them (fsGroup does
# this on volumes that support it; on NFS configure the provisioner, e.g. its directory mode).
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: impactometer-maps
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: maps
spec:
  accessModes:
    - ReadWriteMany
  volumeMode: Filesystem
  resources:
    requests:
      # The reference map is 3 MB; a lab map of ~160,000 scenarios is ~20 MB, its parts as
      # much again.
      storage: 1Gi
