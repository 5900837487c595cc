# Two Services over the same pods.
#
# detarnet: ClusterIP, for HTTP (and for gRPC clients behind an L7 proxy / service mesh that
#   balances per request). kube-proxy balances per *connection*: a gRPC client keeps one
#   HTTP/2 connection and multiplexes every call on it, so through a plain ClusterIP all of one
#   client's calls land on one pod, whatever the HPA adds. See docker/README.md.
# detarnet-grpc-headless: no virtual IP; DNS returns every ready pod, for gRPC clients that
#   balance themselves (e.g. grpc-go/grpc-java `dns:///detarnet-grpc-headless:50051` with the
#   round_robin policy, or an Envoy/Linkerd/Istio sidecar).
apiVersion: v1
kind: Service
metadata:
  name: detarnet
  labels:
    app.kubernetes.io/name: detarnet
    app.kubernetes.io/component: registration
spec:
  type: ClusterIP
  selector:
    app.kubernetes.io/name: detarnet
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
      appProtocol: http
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      # gRPC is HTTP/2 over cleartext (h2c). Gateway API implementations and recent meshes read
      # this standard value; the port name `grpc` covers meshes that go by name (Istio).
      appProtocol: kubernetes.io/h2c
---
apiVersion: v1
kind: Service
metadata:
  name: detarnet-grpc-headless
  labels:
    app.kubernetes.io/name: detarnet
    app.kubernetes.io/component: registration
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: detarnet
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      protocol: TCP
      appProtocol: kubernetes.io/h2c
