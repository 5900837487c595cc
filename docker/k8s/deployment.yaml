# detarnet Deployment. `kubectl apply -k docker/k8s` (see kustomization.yaml for the image).
#
# Shutdown sequence of a pod (rolling update, scale-down, node drain):
#   1. the pod is marked Terminating; endpoints controllers start removing it from the Service
#      and kube-proxies / meshes / ingresses catch up over the next seconds;
#   2. preStop sleeps 5 s meanwhile, so requests routed in that window are still served;
#   3. SIGTERM reaches detarnet (PID 1, exec-form entrypoint): it stops accepting, /ready turns
#      503, in-flight registrations finish, then it exits 0;
#   4. SIGKILL only if all of that exceeds terminationGracePeriodSeconds (30 s).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: detarnet
  labels:
    app.kubernetes.io/name: detarnet
    app.kubernetes.io/component: registration
spec:
  replicas: 2                   # the HPA owns the count from here on
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: detarnet
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: detarnet
        app.kubernetes.io/component: registration
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 30
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: detarnet
      containers:
        - name: detarnet
          image: detarnet           # kustomization.yaml sets name and tag
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
            - name: grpc
              containerPort: 50051
              protocol: TCP
          env:
            - name: RUST_LOG
              value: info
            # Worker and intra-op thread counts default to the CPUs the pod may use: Rust's
            # available_parallelism reads the CFS quota that limits.cpu sets (rounded down,
            # at least 1). Keep a CPU limit (or set DETARNET_WORKERS and
            # DETARNET_INTRA_OP_THREADS here): without one the server sizes itself to the
            # node's cores and gets throttled.
            - name: DETARNET_LOG_FORMAT
              value: json
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "2"
              memory: 1Gi
          startupProbe:
            httpGet: { path: /health, port: http }
            periodSeconds: 1
            failureThreshold: 60
          readinessProbe:
            httpGet: { path: /ready, port: http }
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: { path: /health, port: http }
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: [ALL]
          volumeMounts:
            - name: tmp
              mountPath: /tmp
      volumes:
        - name: tmp
          emptyDir:
            medium: Memory
            sizeLimit: 64Mi
