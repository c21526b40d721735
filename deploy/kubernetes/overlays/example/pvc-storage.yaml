# A ReadWriteMany class of this cluster (here the NFS CSI driver's class; EFS, Azure Files or
# CephFS classes work the same way), and room for several lab maps and their parts.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: impactometer-maps
spec:
  storageClassName: nfs-csi
  resources:
    requests:
      storage: 5Gi
