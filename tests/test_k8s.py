"""The Kubernetes manifests (deploy/k8s) validate against a pinned Kubernetes version's schemas and agree
with each other, with the services' settings and with the Ray Serve configuration they embed.

No package ships KubeRay's RayService CRD schema, so the RayService is checked in its parts: its pod
templates against Kubernetes' own PodTemplate schema, its serveConfigV2 against Ray Serve's config schema
(``ray.serve.schema.ServeDeploySchema``) and as the application it imports.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

from edge_client.settings import EdgeSettings

ROOT = Path(__file__).resolve().parents[1]
K8S = ROOT / "deploy" / "k8s"
#: the Kubernetes version the manifests are validated against
KUBERNETES_VERSION = "1.33.0"

KUSTOMIZATION = yaml.safe_load((K8S / "kustomization.yaml").read_text())
DOCS: list[tuple[str, dict[str, Any]]] = [
    (path.name, doc) for path in sorted(K8S.glob("*.yaml")) if path.name != "kustomization.yaml"
    for doc in yaml.safe_load_all(path.read_text()) if doc]


def _objects(kind: str) -> list[dict[str, Any]]:
    return [d for _, d in DOCS if d["kind"] == kind]


def _rayservice() -> dict[str, Any]:
    (rs,) = _objects("RayService")
    return rs


def _pod_templates() -> list[tuple[str, dict[str, Any]]]:
    """Every pod template, with the name of the object it belongs to."""
    out = [(d["metadata"]["name"], d["spec"]["template"]) for d in _objects("Deployment")]
    cluster = _rayservice()["spec"]["rayClusterConfig"]
    out.append(("ray-head", cluster["headGroupSpec"]["template"]))
    out += [(f"ray-{g['groupName']}", g["template"]) for g in cluster["workerGroupSpecs"]]
    return out


@pytest.mark.parametrize("name,doc", [(f, d) for f, d in DOCS if d["kind"] != "RayService"],
                         ids=lambda x: x if isinstance(x, str) else x["kind"] + "/" + x["metadata"]["name"])
def test_each_object_validates_strictly_against_the_pinned_kubernetes(name, doc):
    kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)


@pytest.mark.parametrize("owner,template", _pod_templates(), ids=lambda x: x if isinstance(x, str) else "")
def test_every_pod_template_validates_and_runs_as_a_non_root_user_with_probes_and_limits(owner, template):
    kubernetes_validate.validate({"apiVersion": "v1", "kind": "PodTemplate", "metadata": {"name": owner},
                                  "template": template}, KUBERNETES_VERSION, strict=True)
    spec = template["spec"]
    assert spec["securityContext"]["runAsNonRoot"] is True and spec["securityContext"]["runAsUser"] == 10001
    for c in spec["containers"]:
        assert c["securityContext"]["allowPrivilegeEscalation"] is False
        assert c["securityContext"]["capabilities"] == {"drop": ["ALL"]}
        assert {"cpu", "memory"} <= set(c["resources"]["limits"]) and {"cpu", "memory"} <= set(
            c["resources"]["requests"])
        ports = {p["name"] for p in c.get("ports", [])}
        for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
            if probe in c:
                port = (c[probe].get("httpGet") or c[probe].get("tcpSocket"))["port"]
                assert port in ports, f"{owner}: {probe} on a port the container does not name"
    if not owner.startswith("ray-"):  # KubeRay probes its own pods
        assert all("readinessProbe" in c and "livenessProbe" in c for c in spec["containers"])


def test_the_kustomization_lists_every_file_and_generates_every_secret_they_use():
    files = {p.name for p in K8S.glob("*.yaml")} - {"kustomization.yaml"}
    assert set(KUSTOMIZATION["resources"]) == files
    generated = {g["name"] for g in KUSTOMIZATION["secretGenerator"]}
    assert KUSTOMIZATION["secretGenerator"][0]["envs"] == ["secrets.env"]
    assert (ROOT / ".gitignore").read_text().count("deploy/k8s/secrets.env") == 1  # secrets stay out of git
    keys = set()
    for _, template in _pod_templates():
        for c in template["spec"]["containers"]:
            for e in c.get("env", []):
                ref = e.get("valueFrom", {}).get("secretKeyRef")
                if ref:
                    assert ref["name"] in generated
                    keys.add(ref["key"])
            for src in c.get("envFrom", []):
                name = src["configMapRef"]["name"]
                assert name in {m["metadata"]["name"] for m in _objects("ConfigMap")}
    assert keys == {"cloud-token", "admin-token"}  # the keys the header's command writes
    # the other secrets are files of make certs in deploy/k8s/certs (git-ignored), mounted as volumes
    assert (ROOT / ".gitignore").read_text().count("deploy/k8s/certs/") == 1
    for g in KUSTOMIZATION["secretGenerator"][1:]:
        assert all(f.startswith("certs/") for f in g["files"]) and "certs/ca.key" not in g["files"], g
    for _, template in _pod_templates():
        for v in template["spec"].get("volumes", []):
            if "secret" in v:
                assert v["secret"]["secretName"] in generated
    assert "cloud-token=" in (K8S / "kustomization.yaml").read_text()
    assert "admin-token=" in (K8S / "kustomization.yaml").read_text()
    images = {i["name"] for i in KUSTOMIZATION["images"]}
    used = {c["image"] for _, t in _pod_templates() for c in t["spec"]["containers"]}
    assert {u for u in used if u.startswith("edgecloud-")} == images


def test_services_select_the_pods_they_name_and_volumes_are_claimed():
    pods = {name: t for name, t in _pod_templates()}
    for svc in _objects("Service"):
        sel = svc["spec"]["selector"]
        matched = [n for n, t in pods.items() if sel.items() <= t["metadata"]["labels"].items()]
        assert len(matched) == 1, (svc["metadata"]["name"], matched)
        names = {p["name"] for c in pods[matched[0]]["spec"]["containers"] for p in c.get("ports", [])}
        assert all(p["targetPort"] in names for p in svc["spec"]["ports"])
    claims = {c["metadata"]["name"] for c in _objects("PersistentVolumeClaim")}
    for d in _objects("Deployment"):
        for v in d["spec"]["template"]["spec"].get("volumes", []):
            if "persistentVolumeClaim" in v:
                assert v["persistentVolumeClaim"]["claimName"] in claims


@pytest.fixture(scope="module")
def site_certs(tmp_path_factory):
    """make certs as the kustomization's header runs it, and every secret volume's files: mount path -> file."""
    import re
    import shlex

    from serving.certs import main as certs_main

    header = (K8S / "kustomization.yaml").read_text()
    args = shlex.split(re.search(r'CERT_ARGS="([^"]+)"', header.replace("\\\n#", ""))[1])
    folder = tmp_path_factory.mktemp("certs")
    assert certs_main(["--out", str(folder), "--group-readable", *args]) == 0
    files = {g["name"]: {Path(f).name: folder / Path(f).name for f in g["files"]}
             for g in KUSTOMIZATION["secretGenerator"][1:]}
    mounts = {}
    for _, template in _pod_templates():
        spec = template["spec"]
        secret_of = {v["name"]: v["secret"]["secretName"] for v in spec.get("volumes", []) if "secret" in v}
        for c in spec["containers"]:
            for m in c.get("volumeMounts", []):
                if m["name"] in secret_of:
                    for key, path in files[secret_of[m["name"]]].items():
                        assert path.is_file(), f"make certs does not make {key}"
                        mounts[f"{m['mountPath']}/{key}"] = path
    return folder, mounts


def test_the_router_runs_tls_with_the_sites_users_and_access_control(site_certs):
    from serving.router import build_parser
    from serving.zenoh_util import load_acl

    folder, mounts = site_certs
    (router,) = [d for d in _objects("Deployment") if d["metadata"]["name"].startswith("zenoh-router")]
    (c,) = router["spec"]["template"]["spec"]["containers"]
    args = build_parser().parse_args(c["args"])
    assert args.listen == ["tls/0.0.0.0:7447"] and args.multicast is False
    paths = {k: v.strip('"') for k, v in args.cfg}
    assert set(paths) == {"transport/link/tls/listen_certificate", "transport/link/tls/listen_private_key",
                          "transport/auth/usrpwd/dictionary_file"}
    for path in (*paths.values(), str(args.config)):
        assert path in mounts, f"{path} is not a file of a mounted secret"
    assert load_acl(mounts[str(args.config)])["default_permission"] == "deny"
    # the certificate names the service the edge connects to (make certs' --san in the header)
    import subprocess

    sans = subprocess.run(["openssl", "x509", "-in", str(mounts[paths["transport/link/tls/listen_certificate"]]),
                           "-noout", "-ext", "subjectAltName"], capture_output=True, text=True, check=True).stdout
    (svc,) = [s for s in _objects("Service") if s["metadata"]["name"].startswith("zenoh-router")]
    assert f"DNS:{svc['metadata']['name']}" in sans and svc["spec"]["type"] == "LoadBalancer"


def test_the_edge_settings_are_settings_fields_and_parse(monkeypatch, site_certs):
    _, mounts = site_certs
    (cm,) = _objects("ConfigMap")
    for key, value in cm["data"].items():
        assert key.startswith("EDGECLOUD_EDGE_") and key[15:].lower() in EdgeSettings.model_fields, key
        monkeypatch.setenv(key, str(mounts.get(value, value)))  # a secret's file: make certs' own
    monkeypatch.setenv("EDGECLOUD_EDGE_CLOUD_TOKEN", "t")
    s = EdgeSettings()
    assert s.zenoh_connect == ["tls/zenoh-router-site-a:7447"] and s.online_learning
    z = s.zenoh  # TLS to the router, as the site's user edge with its own password
    assert z.tls_root_ca is not None and z.tls_root_ca.name == "ca.pem" and z.user == "edge"
    assert z.password is not None and z.password.get_secret_value() in (
        mounts["/etc/edgecloud/zenoh/zenoh-edge.password"].read_text())
    # the edge calls the service KubeRay makes for the RayService, on Serve's port
    port = yaml.safe_load(_rayservice()["spec"]["serveConfigV2"])["http_options"]["port"]
    assert s.cloud_url == f"http://{_rayservice()['metadata']['name']}-serve-svc:{port}"
    assert s.state_dir is not None and any(
        m["mountPath"] == str(s.state_dir)
        for m in _objects("Deployment")[0]["spec"]["template"]["spec"]["containers"][0]["volumeMounts"])


def test_the_rayservice_embeds_the_serve_config_file_and_it_builds_the_cloud_app():
    from ray.serve.schema import ServeDeploySchema

    from cloud_server import ray_app

    embedded = yaml.safe_load(_rayservice()["spec"]["serveConfigV2"])
    assert embedded == yaml.safe_load((ROOT / "deploy" / "ray" / "serve.yaml").read_text())
    config = ServeDeploySchema.model_validate(embedded)
    (app,) = config.applications
    # Serve's schema ignores unknown keys: a misspelt one would be dropped without a word
    from ray.serve.schema import ServeApplicationSchema

    assert set(embedded) <= set(ServeDeploySchema.model_fields)
    assert set(embedded["applications"][0]) <= set(ServeApplicationSchema.model_fields)
    module, attr = app.import_path.split(":")
    assert module == ray_app.__name__
    built = getattr(ray_app, attr)(app.args)
    assert type(built).__name__ == "Application"
    cluster = _rayservice()["spec"]["rayClusterConfig"]
    import ray

    assert cluster["rayVersion"] == ray.__version__
    assert cluster["headGroupSpec"]["rayStartParams"]["num-cpus"] == "0"  # replicas go to the workers
    worker = cluster["workerGroupSpecs"][0]
    assert worker["minReplicas"] <= worker["replicas"] <= worker["maxReplicas"]
    # the workers can hold the autoscaler's largest number of replicas, one CPU each
    per_pod = int(worker["rayStartParams"]["num-cpus"])
    assert per_pod * worker["maxReplicas"] >= int(app.args["max_replicas"])


def test_every_ray_node_serves_through_haproxy():
    from cloud_server.ray_main import HA_PROXY_ENV

    for owner, template in _pod_templates():
        if owner.startswith("ray-"):
            env = {e["name"]: e.get("value") for c in template["spec"]["containers"] for e in c.get("env", [])}
            assert env.get(HA_PROXY_ENV) == "1", owner  # the controller and proxies read it on every node
