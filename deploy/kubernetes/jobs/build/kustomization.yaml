# The sharded map build (an Indexed Job) and the rig it simulates (a ConfigMap from
# rig.json: a partial rig, `{}` is the reference rig of docs/rig.md). Apply into the
# namespace of the service, after the PVC exists; then wait for the Job and apply ../merge.
# A lab's build is an overlay of this: overlays/example/map-build.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: impactometer
    includeSelectors: false
    includeTemplates: true
resources:
  - job.yaml
configMapGenerator:
  - name: impactometer-rig
    files:
      - rig.json
    options:
      labels:
        app.kubernetes.io/name: impactometer
        app.kubernetes.io/component: map-build
