# diffclone-headless: a headless Service (no cluster IP). Its DNS name resolves to the IP of
# every ready pod, so clients balance per call themselves, with gRPC's round_robin policy:
#   dns:///diffclone-headless.NAMESPACE.svc.cluster.local:50051
# A ClusterIP Service would not spread the load: kube-proxy balances connections (L4), and a
# gRPC client keeps one HTTP/2 connection, so each client would stay on one pod
# (docs/deploy.md, "Load balancing"). Pods that are not ready (warming up, draining) are left
# out of the DNS answer. The metrics port is here for Prometheus' endpoints discovery.
apiVersion: v1
kind: Service
metadata:
  name: diffclone-headless
  labels:
    app.kubernetes.io/name: diffclone
    app.kubernetes.io/component: policy-server
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: diffclone
    app.kubernetes.io/component: policy-server
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, protocol: TCP, appProtocol: grpc}
    - {name: metrics, port: 9090, targetPort: metrics, protocol: TCP, appProtocol: http}
