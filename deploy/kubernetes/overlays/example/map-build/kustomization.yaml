# Step 1 of the lab map (after the service overlay, ../, which creates the namespace and the
# PVC): the lab rig's ConfigMap, the sharded build of the map `lab` into
# /maps/parts/lab/, and the seed of the reference map (../../../jobs/seed).
#
#   kubectl apply -k deploy/kubernetes/overlays/example/map-build
#   kubectl -n impactometer-lab wait --for=condition=complete --timeout=1h \
#     job/impactometer-map-build-lab
#
# then step 2: ../map-merge.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: impactometer-lab
# impactometer-map-build-lab, impactometer-rig-lab-<hash>: one lab's Jobs beside another's.
nameSuffix: -lab
labels:
  - pairs:
      lab.example.org/site: vibration-lab
    includeSelectors: false
    includeTemplates: true
resources:
  - ../../../jobs/build
  - ../../../jobs/seed
images:
  - name: impactometer
    newName: registry.example.org/vibration-lab/impactometer
    newTag: 0.1.0
configMapGenerator:
  - name: impactometer-rig
    behavior: replace
    files:
      - rig.json
patches:
  - path: map-build-lab.yaml
