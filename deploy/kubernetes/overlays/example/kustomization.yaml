# A lab's deployment of the service: its namespace, its registry's image, three to six
# replicas, an RWX storage class, and settings tuned for NFS.
#
#   kubectl apply -k deploy/kubernetes/overlays/example
#
# The lab map is built by the two kustomizations beside this file, applied in order after
# this one: map-build/ (then wait for the Job), map-merge/. See deploy/kubernetes/README.md.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: impactometer-lab
labels:
  - pairs:
      lab.example.org/site: vibration-lab
    includeSelectors: false
    includeTemplates: true
resources:
  - namespace.yaml
  - ../../base
images:
  - name: impactometer
    newName: registry.example.org/vibration-lab/impactometer
    newTag: 0.1.0
# Equal to the HPA's minReplicas below (see the base's deployment.yaml).
replicas:
  - name: impactometer
    count: 3
patches:
  - path: hpa-bounds.yaml
  - path: pvc-storage.yaml
configMapGenerator:
  - name: impactometer-config
    behavior: merge
    literals:
      # NFS caches file attributes for seconds: polling faster than that finds nothing new.
      - IMPACTOMETER_MAPS_WATCH_S=5
      # The lab's DAQ streams from at most a few rigs; fewer open streams per pod.
      - IMPACTOMETER_MAX_STREAMS=32
