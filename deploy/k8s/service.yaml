# ClusterIP Service for REST (HTTP/1.1 requests balance per connection well enough).
apiVersion: v1
kind: Service
metadata:
  name: cddm
  labels: {app: cddm}
spec:
  selector: {app: cddm}
  ports:
    - {name: http, port: 8000, targetPort: http}
    - {name: grpc, port: 50051, targetPort: grpc}
---
# Headless Service for gRPC: HTTP/2 keeps one long-lived connection, so a
# ClusterIP would pin each client to one pod. Clients resolve every pod with
# dns:///cddm-grpc.<namespace>.svc.cluster.local:50051 and use the
# round_robin load-balancing policy (or run behind a service mesh).
apiVersion: v1
kind: Service
metadata:
  name: cddm-grpc
  labels: {app: cddm}
spec:
  clusterIP: None
  selector: {app: cddm}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
