# diffclone_server replicas. The HorizontalPodAutoscaler (hpa.yaml) owns the replica count, 2 to
# 8: a `replicas` field here would reset it on every `kubectl apply`, so there is none.
#
# - Model: /models/pour.bin, the image's built-in default, copied into the `models` volume by
#   the init container. To serve your own files, make `models` a PersistentVolumeClaim (or any
#   volume) holding them and change --weights (docs/deploy.md, "Your own models").
# - Probes: Kubernetes' native gRPC probes on grpc.health.v1. The server reports NOT_SERVING
#   until every model is loaded and warmed up, and again as soon as it starts draining. With
#   TLS (the tls/ component) they are exec probes running diffclone_client health.
# - Shutdown: preStop waits 5 s so the endpoint leaves the Service's DNS before the server
#   drains; SIGTERM then gives calls in flight --grace_period (20 s) to finish.
#   terminationGracePeriodSeconds (40) covers both with a margin.
# - Discovery: --max_connection_age makes round-robin clients re-resolve the headless Service
#   (service.yaml) regularly, so replicas the autoscaler adds are found.
# - CPU: --threads equals the CPU limit; the server would otherwise start one compute thread
#   per CPU of the node.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: diffclone
  labels:
    app.kubernetes.io/name: diffclone
    app.kubernetes.io/component: policy-server
spec:
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: diffclone
      app.kubernetes.io/component: policy-server
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: diffclone
        app.kubernetes.io/component: policy-server
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 40
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      initContainers:
        - name: default-model
          image: diffclone:latest
          imagePullPolicy: IfNotPresent
          # Seeds the models volume, mounted here on /seed, with the image's own /models/pour.bin;
          # leaves files already there alone.
          command: ["/bin/cp", "-n", "/models/pour.bin", "/seed/"]
          resources:
            requests: {cpu: 100m, memory: 64Mi}
            limits: {cpu: 500m, memory: 64Mi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /seed}
      containers:
        - name: server
          image: diffclone:latest
          imagePullPolicy: IfNotPresent
          args:
            - --weights=/models/pour.bin
            - --port=50051
            - --metrics_port=9090
            - --grace_period=20s
            - --threads=2
            # Clients reconnect, and so resolve the headless Service again, at least this often:
            # new replicas get calls within about 2 minutes of becoming ready. Control streams
            # are not cut (--max_connection_age_grace is infinite by default).
            - --max_connection_age=2m
            # TLS: not here, but with the tls/ (or mtls/) component in kustomization.yaml. It
            # adds --tls_cert and --tls_key (the diffclone-tls Secret, mounted below), makes
            # that Secret required, and swaps the probes below for exec probes, since kubelet's
            # gRPC probes have no TLS (docs/deploy.md, "TLS and tokens").
            # Bearer tokens (the diffclone-tokens Secret, key `tokens`); health stays open to the
            # probes. Flag names as in `diffclone_server --help`:
            # - --auth_tokens=/etc/diffclone/tokens/tokens
          env:
            # oneDNN's OpenMP threads sleep instead of spinning between calls, which would burn
            # the CPU limit (docs/benchmarks.md).
            - {name: OMP_WAIT_POLICY, value: passive}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: metrics, containerPort: 9090, protocol: TCP}
          resources:
            requests: {cpu: "2", memory: 512Mi}
            limits: {cpu: "2", memory: 2Gi}
          # Warm-up (every encoder batch shape) takes seconds: up to 120 s before liveness counts.
          startupProbe:
            grpc: {port: 50051, service: diffclone.v1.Policy}
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 60
          # Ready: the policy service is SERVING. Not ready while draining, so no new calls.
          readinessProbe:
            grpc: {port: 50051, service: diffclone.v1.Policy}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          # Alive: the server as a whole (the empty service name) answers SERVING.
          livenessProbe:
            grpc: {port: 50051}
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            preStop:
              exec:
                command: ["/bin/sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: models, mountPath: /models, readOnly: true}
            - {name: tmp, mountPath: /tmp}
            - {name: tls, mountPath: /etc/diffclone/tls, readOnly: true}
            - {name: tokens, mountPath: /etc/diffclone/tokens, readOnly: true}
      volumes:
        - name: models
          emptyDir: {sizeLimit: 2Gi}
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
        # Optional Secrets: the pods start without them. The tls/ component makes `tls`
        # required (volumes/2 in its patch); --auth_tokens above turns `tokens` on.
        - name: tls
          secret: {secretName: diffclone-tls, optional: true, defaultMode: 0440}
        - name: tokens
          secret: {secretName: diffclone-tokens, optional: true, defaultMode: 0440}
