# edgecloud on Kubernetes: a Zenoh router per site, an edge per site, and the cloud tier as a KubeRay
# RayService. Make the secrets first (they are never in the repository), then apply:
#   printf 'cloud-token=%s\nadmin-token=%s\n' "$(openssl rand -hex 24)" "$(openssl rand -hex 24)" \
#       > deploy/k8s/secrets.env
#   kubectl apply -k deploy/k8s
# The cloud needs the KubeRay operator (its RayService CRD) in the cluster. Images: build them with
# `docker build --target edge|cloud-ray -f deploy/Dockerfile .` and push them where the cluster pulls from;
# the `images:` block below renames them.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: edgecloud
resources:
  - namespace.yaml
  - zenoh-router.yaml
  - edge.yaml
  - cloud-rayservice.yaml
secretGenerator:
  - name: edgecloud-tokens
    envs: [secrets.env]
    options:
      disableNameSuffixHash: true
images:
  - name: edgecloud-edge
    newTag: latest
  - name: edgecloud-cloud-ray
    newTag: latest
