# TEMPLATE ONLY - not listed in kustomization.yaml, never applied as it is.
#
# The impact record's database: every replica records each identification into this one
# PostgreSQL database (GET /v1/impacts lists them), read by the Deployment as
# IMPACTOMETER_RECORD. The replicas share the maps volume, but not an SQLite file on it: one
# database file on a network volume with several writers is not safe, and the replicas mount
# /maps read-only. The pods do not start without this Secret. Create it once per namespace,
# e.g.
#
#   kubectl -n impactometer-lab create secret generic impactometer-record \
#     --from-literal=url='postgres://impactometer:PASSWORD@postgres.databases.svc:5432/impactometer'
#
# or from this file after replacing the placeholder (keep the real value out of git; a sealed
# or external secret works the same way as long as it yields this name and key).
#
# The database and its user must exist; the server creates and migrates its tables at startup
# (under an advisory lock: replicas starting together migrate once), so the user must be
# allowed to create tables (the database's owner, or CREATE on its schema: PostgreSQL 15 no
# longer grants it on `public` to every user), the first time and on each upgrade that adds
# a migration. Plain TCP, no TLS (the server has no TLS client, so no sslmode=require): use a
# PostgreSQL on the cluster's network. Percent-encode reserved characters of the password
# (@ : / ? #). `off` instead of a URL runs the service without a record.
apiVersion: v1
kind: Secret
metadata:
  name: impactometer-record
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
type: Opaque
stringData:
  url: postgres://impactometer:REPLACE-ME@postgres.databases.svc:5432/impactometer
