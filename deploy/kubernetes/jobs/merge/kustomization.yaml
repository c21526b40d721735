# The merge of a sharded build's parts into one map; apply after ../build has completed.
# A lab's merge is an overlay of this: overlays/example/map-merge.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: impactometer
    includeSelectors: false
    includeTemplates: true
resources:
  - job.yaml
