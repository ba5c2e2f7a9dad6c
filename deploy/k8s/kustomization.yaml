# The policy server on Kubernetes (docs/deploy.md). Namespace-agnostic:
#   kubectl create namespace robots
#   kubectl apply -k deploy/k8s -n robots
# Point the image at your registry with `images` below (or `kustomize edit set image`).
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
