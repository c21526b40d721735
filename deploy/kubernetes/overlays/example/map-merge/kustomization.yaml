# Step 2 of the lab map, once the build Job of ../map-build has completed:
#
#   kubectl apply -k deploy/kubernetes/overlays/example/map-merge
#   kubectl -n impactometer-lab wait --for=condition=complete --timeout=30m \
#     job/impactometer-map-merge-lab
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: impactometer-lab
nameSuffix: -lab
labels:
  - pairs:
      lab.example.org/site: vibration-lab
    includeSelectors: false
    includeTemplates: true
resources:
  - ../../../jobs/merge
images:
  - name: impactometer
    newName: registry.example.org/vibration-lab/impactometer
    newTag: 0.1.0
patches:
  - path: map-merge-lab.yaml
