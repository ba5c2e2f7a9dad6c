# Mutual TLS: the tls component (../tls), plus client certificates. The server takes only
# clients whose certificate client-ca.crt signed, so the probes present one too
# (docs/deploy.md, "TLS and tokens"). Turn it on in ../kustomization.yaml with
# `components: [mtls]` (not with tls as well: mtls includes it). The diffclone-tls Secret then
# holds three more keys, all mounted at /etc/diffclone/tls:
#   client-ca.crt  the CA(s) that sign client certificates: the robots' and the probes'. It
#                  may be the same file as ca.crt.
#   probe.crt      the probes' own client certificate (PEM), signed by client-ca.crt.
#   probe.key      its private key (PEM, unencrypted).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
components:
  - ../tls
patches:
  - path: deployment-patch.yaml
    target: {kind: Deployment, name: diffclone}
