# The lab's namespace. Pod Security Admission "restricted": every pod of the service and the
# map Jobs meets it (non-root, no privilege escalation, no capabilities, RuntimeDefault
# seccomp), and the cluster then refuses any pod that does not.
apiVersion: v1
kind: Namespace
metadata:
  name: impactometer-lab
  labels:
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/warn-version: latest
