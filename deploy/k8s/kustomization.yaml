# edgecloud on Kubernetes: a Zenoh router per site, an edge per site, and the cloud tier as a KubeRay
# RayService. Make the secrets first (they are never in the repository): the tokens, then the site's CA,
# the router's certificate (it must name the router's in-cluster service and the address robots reach its
# LoadBalancer by), the Zenoh users' passwords and the access control, in deploy/k8s/certs; then apply:
#   printf 'cloud-token=%s\nadmin-token=%s\n' "$(openssl rand -hex 24)" "$(openssl rand -hex 24)" \
#       > deploy/k8s/secrets.env
#   make certs CERTS_DIR=deploy/k8s/certs CERT_ARGS="--san zenoh-router-site-a --san robots.site-a.example \
#       --robot robot1 --robot robot2"
#   kubectl apply -k deploy/k8s
# A robot then connects with certs/ca.pem and its password file, as in docker-compose.yml:
#   edgecloud-robot --mode client --connect tls/robots.site-a.example:7447 --tls-root-ca ca.pem \
#       --robot robot1 --user robot1 --password-file zenoh-robot1.password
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
  - name: zenoh-router-site-a
    files: [certs/router.pem, certs/router.key, certs/zenoh-users.txt, certs/zenoh-acl.json5]
    options:
      disableNameSuffixHash: true
  - name: edge-site-a-zenoh
    files: [certs/ca.pem, certs/zenoh-edge.password]
    options:
      disableNameSuffixHash: true
images:
  - name: edgecloud-edge
    newTag: latest
  - name: edgecloud-cloud-ray
    newTag: latest
