# The policy server on Kubernetes (docs/deploy.md). Namespace-agnostic:
#   kubectl create namespace robots
#   kubectl apply -k deploy/k8s -n robots
# Every container runs the server's image, the Dockerfile's default target (`docker build -t
# diffclone:latest .`; the simulation's image is not needed here). Point it at your registry
# with `images` below (or `kustomize edit set image`).
# TLS: uncomment `components` below (docs/deploy.md, "TLS and tokens"). tls/ serves TLS with
# exec probes; mtls/ adds client certificates (it includes tls/, so name one of the two).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
images:
  - name: diffclone
    newName: diffclone
    newTag: latest
# components:
#   - tls
