# The service: Deployment, Service, HPA, PDB, the maps PVC and the settings ConfigMap.
# Render: kubectl kustomize deploy/kubernetes/base
# The Secrets are not here (the API key, secret-api-key.template.yaml; the record's PostgreSQL
# URL, secret-record.template.yaml); the map Jobs are in ../jobs; a real setup is an overlay
# (../overlays/example).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/part-of: impactometer
    # Added to metadata and pod templates, never to selectors (those are immutable on a
    # Deployment and are written out in each manifest).
    includeSelectors: false
    includeTemplates: true
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
  - pvc.yaml
configMapGenerator:
  - name: impactometer-config
    envs:
      - config.env
    options:
      labels:
        app.kubernetes.io/name: impactometer
        app.kubernetes.io/component: server
