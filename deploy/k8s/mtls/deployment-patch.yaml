# JSON 6902 operations on the Deployment after ../tls's (add/replace/remove only, as
# tests/deploy/manifests_test.py applies and checks them).

# Every client must present a certificate that client-ca.crt signed.
- op: add
  path: /spec/template/spec/containers/0/args/-
  value: --tls_client_ca=/etc/diffclone/tls/client-ca.crt

# So the exec probes present the probe certificate: without it their handshake fails.
- op: add
  path: /spec/template/spec/containers/0/startupProbe/exec/command/-
  value: --tls_cert=/etc/diffclone/tls/probe.crt
- op: add
  path: /spec/template/spec/containers/0/startupProbe/exec/command/-
  value: --tls_key=/etc/diffclone/tls/probe.key
- op: add
  path: /spec/template/spec/containers/0/readinessProbe/exec/command/-
  value: --tls_cert=/etc/diffclone/tls/probe.crt
- op: add
  path: /spec/template/spec/containers/0/readinessProbe/exec/command/-
  value: --tls_key=/etc/diffclone/tls/probe.key
- op: add
  path: /spec/template/spec/containers/0/livenessProbe/exec/command/-
  value: --tls_cert=/etc/diffclone/tls/probe.crt
- op: add
  path: /spec/template/spec/containers/0/livenessProbe/exec/command/-
  value: --tls_key=/etc/diffclone/tls/probe.key
