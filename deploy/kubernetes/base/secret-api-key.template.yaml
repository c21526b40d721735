# TEMPLATE ONLY - not listed in kustomization.yaml, never applied as it is.
#
# The API key required by POST /v1/maps (header X-Api-Key or Authorization: Bearer). The
# Deployment reads it from this Secret and does not start without it (on purpose: a missing
# Secret must not mean an open POST /v1/maps). Create it once per namespace with a random key,
# e.g.
#
#   kubectl -n impactometer-lab create secret generic impactometer-api-key \
#     --from-literal=api-key="$(openssl rand -hex 32)"
#
# or from this file after replacing the placeholder (keep the real value out of git; a sealed
# or external secret works the same way as long as it yields this name and key). The server
# treats an empty key as no key: never leave it empty.
apiVersion: v1
kind: Secret
metadata:
  name: impactometer-api-key
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
type: Opaque
stringData:
  api-key: REPLACE-ME-WITH-A-RANDOM-KEY-NOT-THIS-PLACEHOLDER
