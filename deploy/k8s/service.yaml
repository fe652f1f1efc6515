# Clients connect to canopy:50051 (canopy.<namespace>.svc). gRPC holds one long-lived
# HTTP/2 connection per client, which is fine with a single server.
apiVersion: v1
kind: Service
metadata:
  name: canopy
  labels:
    app.kubernetes.io/name: canopy
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
---
# The StatefulSet's governing service: gives the pod the stable name
# canopy-0.canopy-headless.<namespace>.svc.
apiVersion: v1
kind: Service
metadata:
  name: canopy-headless
  labels:
    app.kubernetes.io/name: canopy
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: canopy
    app.kubernetes.io/component: server
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
