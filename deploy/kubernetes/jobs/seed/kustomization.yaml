# Puts the image's reference map on the maps volume if it has none (see job.yaml). Applied
# with a lab's build (overlays/example/map-build) so that the lab map joins the reference
# map instead of replacing it.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: impactometer
    includeSelectors: false
    includeTemplates: true
resources:
  - job.yaml
