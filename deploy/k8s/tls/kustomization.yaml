# TLS for the policy server (docs/deploy.md, "TLS and tokens"): a kustomize Component on the
# Deployment of ../. It turns the certificate flags on, makes the diffclone-tls Secret
# required, and swaps the probes for exec probes. Turn it on in ../kustomization.yaml with
# `components: [tls]`, then `kubectl apply -k deploy/k8s -n robots`. It is a Component, not an
# overlay with `resources: [../]`, because kustomize refuses a base that contains its overlay.
#
# The Secret, mounted at /etc/diffclone/tls:
#   kubectl -n robots create secret generic diffclone-tls \
#       --from-file=tls.crt=server.crt --from-file=tls.key=server.key --from-file=ca.crt=ca.crt
#   tls.crt  the server's certificate chain (PEM). Its subjectAltName must hold
#            diffclone-headless (the probes' --tls_server_name) and every name clients dial,
#            such as diffclone-headless.robots.svc.cluster.local.
#   tls.key  its private key (PEM, unencrypted).
#   ca.crt   the CA that signed tls.crt: the probes verify the server with it.
# A cert-manager Certificate writes these same keys (ca.crt where its issuer is a CA), so its
# Secret works as it is.
# Mutual TLS: use ../mtls instead, which includes this component.
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
patches:
  - path: deployment-patch.yaml
    target: {kind: Deployment, name: diffclone}
