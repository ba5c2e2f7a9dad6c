# JSON 6902 operations on the base Deployment (../deployment.yaml), add/replace/remove only:
# tests/deploy/manifests_test.py applies them itself where kubectl is missing, and checks the
# result (the indices included: containers/0 is the server, volumes/2 the tls Secret).
#
# kubelet's gRPC probes cannot speak TLS, and the server refuses plaintext once it has a
# certificate. So the three probes become exec probes: the image's own diffclone_client, run
# inside the container, checks grpc.health.v1 over TLS on localhost. It verifies the server with
# ca.crt and asks for the name on the certificate (--tls_server_name), since localhost is not
# on it. Its --timeout stays a second below timeoutSeconds, for the process to start (the probe
# runs in the container's CPU quota).

# Serve TLS only, with the Secret's certificate.
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls_cert=/etc/diffclone/tls/tls.crt
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls_key=/etc/diffclone/tls/tls.key

# A TLS pod must not start without its certificate: the pod waits for the Secret instead.
- op: replace
  path: /spec/template/spec/volumes/2/secret/optional
  value: false

# Warm-up takes seconds: up to 120 s before liveness counts.
- op: replace
  path: /spec/template/spec/containers/0/startupProbe
  value:
    exec:
      command:
        - /opt/diffclone/bin/diffclone_client
        - health
        - --target=localhost:50051
        - --service=diffclone.v1.Policy
        - --tls_ca=/etc/diffclone/tls/ca.crt
        - --tls_server_name=diffclone-headless
        - --timeout=2s
    periodSeconds: 2
    timeoutSeconds: 3
    failureThreshold: 60

# Ready: the policy service is SERVING. Not ready while draining, so no new calls.
- op: replace
  path: /spec/template/spec/containers/0/readinessProbe
  value:
    exec:
      command:
        - /opt/diffclone/bin/diffclone_client
        - health
        - --target=localhost:50051
        - --service=diffclone.v1.Policy
        - --tls_ca=/etc/diffclone/tls/ca.crt
        - --tls_server_name=diffclone-headless
        - --timeout=2s
    periodSeconds: 5
    timeoutSeconds: 3
    failureThreshold: 2

# Alive: the server as a whole (the empty service name) answers SERVING.
- op: replace
  path: /spec/template/spec/containers/0/livenessProbe
  value:
    exec:
      command:
        - /opt/diffclone/bin/diffclone_client
        - health
        - --target=localhost:50051
        - --service=
        - --tls_ca=/etc/diffclone/tls/ca.crt
        - --tls_server_name=diffclone-headless
        - --timeout=4s
    periodSeconds: 10
    timeoutSeconds: 5
    failureThreshold: 3
