# In-cluster access: http://impactometer.<namespace>.svc/ (port 80) -> the pods' port 8080.
# The selector names the component: the map Jobs' pods carry app.kubernetes.io/name too and
# must never receive traffic (the validation script checks that no Job pod matches).
apiVersion: v1
kind: Service
metadata:
  name: impactometer
  labels:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: impactometer
    app.kubernetes.io/component: server
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
      appProtocol: http
