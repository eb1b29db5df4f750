"""The container image's recipe and the manifests that run it (issue 31), checked without
containers: the Kubernetes manifests and compose files against their schemas, TLS on every
link, secrets only as files or environment variables, image tags, no restart loop on a
configuration error, and the password read from a file or the environment.

deploy/container_check.sh runs all of it with podman (from .ci/run, where podman installs).
"""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import tomllib
import yaml

from protocol.config import ZenohConfig
from protocol.config_loading import ConfigError
from protocol.session import PASSWORD_ENV, zenoh_config, zenoh_password

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
K8S = sorted((DEPLOY / "k8s").glob("*.yaml"))
COMPOSE = [DEPLOY / "compose.yaml", DEPLOY / "compose.gpu.yaml"]
BIN = Path(sys.executable).parent
VERSION = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"]


def tool(name: str) -> str:
    path = BIN / name
    if not path.exists():
        pytest.skip(f"{name} is not installed (bash deploy/setup.sh dev installs it)")
    return str(path)


def documents(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def pod_specs() -> list[dict]:
    return [d["spec"]["template"]["spec"] for p in K8S for d in documents(p) if d["kind"] in ("Deployment", "StatefulSet")]


def k8s_containers() -> list[dict]:
    return [c for s in pod_specs() for c in s.get("initContainers", []) + s["containers"]]


def compose_services() -> dict[str, dict]:
    return documents(DEPLOY / "compose.yaml")[0]["services"]


def test_kubernetes_manifests_pass_kubernetes_validate_strict() -> None:
    out = subprocess.run([tool("kubernetes-validate"), "--strict", *map(str, K8S)], capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    assert out.stdout.count("passed") == sum(len(documents(p)) for p in K8S), out.stdout


def test_compose_files_pass_the_compose_spec_schema() -> None:
    out = subprocess.run([tool("check-jsonschema"), "--builtin-schema", "vendor.compose-spec", *map(str, COMPOSE)],
                         capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr


def test_images_are_tagged_with_the_version_never_latest() -> None:
    images = [c["image"] for c in k8s_containers()]
    images += [s["image"] for s in compose_services().values()]
    assert images
    for image in images:
        assert not image.endswith(":latest") and ":" in image, image
        assert re.search(rf"gcrl(-router)?:{re.escape(VERSION)}(-gpu)?\}}?$", image), image
    # the router runs the small router image; Kubernetes pulls only what is not there already
    assert all(c["image"].startswith("gcrl-router:") == (c["name"] == "router") for c in k8s_containers())
    assert all(c["imagePullPolicy"] == "IfNotPresent" for c in k8s_containers())


def all_endpoints() -> list[str]:
    text = "\n".join(p.read_text() for p in [*K8S, *COMPOSE, *(DEPLOY / "configs/cluster").glob("*.toml")])
    return re.findall(r"\b(?:tcp|tls|udp|quic|ws)/[\w.-]+:\d+", text)


def test_every_link_is_tls() -> None:
    endpoints = all_endpoints()
    assert endpoints
    assert all(e.startswith("tls/") for e in endpoints), endpoints


def test_the_cluster_config_is_the_multihost_run_with_tls_and_a_password_file() -> None:
    cluster = tomllib.loads((DEPLOY / "configs/cluster/run.toml").read_text())
    multihost = tomllib.loads((DEPLOY / "configs/multihost/run.toml").read_text())
    assert {k: v for k, v in cluster.items() if k != "zenoh"} == {k: v for k, v in multihost.items() if k != "zenoh"}
    zenoh = cluster["zenoh"]
    assert zenoh["connect"] == ["tls/gcrl-router:7447"] and zenoh["mode"] == "client"
    assert zenoh["password_file"].startswith("/etc/gcrl/secrets/") and "password" not in zenoh
    assert zenoh["tls_root_ca"].startswith("/etc/gcrl/secrets/")
    router = tomllib.loads((DEPLOY / "configs/cluster/router.toml").read_text())["zenoh"]
    assert all(router[k].startswith("/etc/gcrl/secrets/") for k in ("auth_dictionary_file", "tls_cert", "tls_key"))


def test_secrets_are_files_from_a_secret_never_arguments_or_plain_env() -> None:
    for path in [*K8S, *COMPOSE]:
        text = path.read_text()
        assert "zenoh.password" not in text and "GCRL_ZENOH_PASSWORD" not in text, path
    for spec in pod_specs():
        assert spec["automountServiceAccountToken"] is False
        assert spec["securityContext"]["runAsNonRoot"] is True
        secrets = [v for v in spec["volumes"] if "secret" in v]
        assert [v["secret"]["secretName"] for v in secrets] == ["gcrl-secrets"]
        for c in spec["containers"]:
            mounts = {m["name"]: m for m in c["volumeMounts"]}
            assert mounts["secrets"]["mountPath"] == "/etc/gcrl/secrets" and mounts["secrets"]["readOnly"]
    # each side gets only its keys: the router its key and the users file, clients the password
    keys = {c["name"]: {i["key"] for v in s["volumes"] if "secret" in v for i in v["secret"]["items"]}
            for s in pod_specs() for c in s["containers"]}
    assert keys["router"] == {"zenoh_users", "tls_ca.pem", "tls_router.pem", "tls_router.key"}
    assert keys["actor"] == keys["learner"] == keys["detector"] == {"zenoh_password", "tls_ca.pem"}
    compose = documents(DEPLOY / "compose.yaml")[0]
    assert set(compose["secrets"]) == {"zenoh_password", "zenoh_users", "tls_ca", "tls_router_cert", "tls_router_key"}
    for name, service in compose["services"].items():
        targets = {s["target"] for s in service.get("secrets", [])}
        if name == "gcrl-router":
            assert "/etc/gcrl/secrets/tls_router.key" in targets and "/etc/gcrl/secrets/zenoh_password" not in targets
        elif name != "config-check":
            assert targets == {"/etc/gcrl/secrets/zenoh_password", "/etc/gcrl/secrets/tls_ca.pem"}, name


def test_a_configuration_error_is_not_restarted_in_a_loop() -> None:
    services = compose_services()
    assert services["config-check"]["command"][0] == "config" and services["config-check"]["restart"] == "no"
    for name, service in services.items():
        if name in ("config-check",):
            continue
        assert service["restart"] not in ("always", "on-failure", "unless-stopped"), name  # bounded: on-failure:N
        if name != "gcrl-router":
            assert service["depends_on"]["config-check"] == {"condition": "service_completed_successfully"}, name
    learner = next(d for d in documents(DEPLOY / "k8s/learner-detector.yaml") if d["kind"] == "Deployment")
    init = learner["spec"]["template"]["spec"]["initContainers"]
    assert init[0]["args"] == ["config", "/config/run.toml"]


def test_dockerfile_builds_small_non_root_images_with_gcrl_as_entry_point() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert re.search(r"^ARG BASE=python:3\.\d+-slim", text, re.M)
    assert all(f"FROM ${{BASE}} AS {s}" in text for s in ("build", "router-build", "runtime-base"))
    assert "ARG VARIANT=cpu" in text and '"[detector]"' in text and "+cpu" in text
    assert 'ENTRYPOINT ["gcrl"]' in text
    stages = re.split(r"^FROM ", text, flags=re.M)[1:]
    final = {s.split()[2]: s for s in stages}
    for name in ("router", "gcrl"):
        assert re.findall(r"^USER (\S+)", final[name], re.M)[-1] == "10001", name
        assert "COPY --from=" in final[name]  # only the built environment, not the build tools
    assert stages[-1].split()[2] == "gcrl"  # the default target: every role
    ignore = (ROOT / ".dockerignore").read_text().split()
    assert ignore[ignore.index("*") if "*" in ignore else 0] == "*" and "deploy/secrets/" in ignore


def test_the_image_copies_every_package_the_project_installs() -> None:
    # A package added to pyproject.toml but not to the Dockerfile's COPY lines and the
    # .dockerignore's allow-list builds here and fails in `podman build` (it did, once).
    pyproject = tomllib.loads((ROOT / "pyproject.toml").read_text())
    packages = {p.rstrip("*") for p in pyproject["tool"]["setuptools"]["packages"]["find"]["include"]}
    dockerfile = (ROOT / "Dockerfile").read_text()
    copied = set(re.findall(r"^COPY (\w+) /src/\1$", dockerfile, re.M))
    allowed = {line[1:].rstrip("/") for line in (ROOT / ".dockerignore").read_text().splitlines() if line.startswith("!")}
    assert packages <= copied, f"the Dockerfile copies none of {sorted(packages - copied)}: add COPY lines"
    assert packages <= allowed, f".dockerignore keeps out {sorted(packages - allowed)}: add '!<package>/' lines"


def test_password_from_a_file_or_the_environment(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    secret = tmp_path / "zenoh_password"
    secret.write_text("from-the-file\n")
    monkeypatch.setenv(PASSWORD_ENV, "from-the-env")
    assert zenoh_password(ZenohConfig(user="u", password_file=str(secret))) == "from-the-file"
    assert zenoh_password(ZenohConfig(user="u", password="given", password_file=str(secret))) == "given"
    assert zenoh_password(ZenohConfig(user="u")) == "from-the-env"
    zenoh_config(ZenohConfig(user="u", password_file=str(secret)))  # opens no session
    with pytest.raises(ConfigError, match="password_file"):
        zenoh_config(ZenohConfig(user="u", password_file=str(tmp_path / "missing")))
    monkeypatch.delenv(PASSWORD_ENV)
    with pytest.raises(ConfigError, match="no password"):
        zenoh_config(ZenohConfig(user="u"))


def test_password_file_authenticates_over_loopback(tmp_path: Path) -> None:
    from protocol.session import free_port, open_session

    port = free_port()
    (tmp_path / "users").write_text("gcrl:s3cret-from-file\n")
    (tmp_path / "pw").write_text("s3cret-from-file\n")
    router = open_session(ZenohConfig(mode="router", listen=[f"tcp/127.0.0.1:{port}"],
                                      auth_dictionary_file=str(tmp_path / "users")))
    try:
        client = open_session(ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user="gcrl",
                                          password_file=str(tmp_path / "pw")))
        client.close()
        (tmp_path / "pw").write_text("wrong\n")
        with pytest.raises(RuntimeError):
            open_session(ZenohConfig(mode="client", connect=[f"tcp/127.0.0.1:{port}"], user="gcrl",
                                     password_file=str(tmp_path / "pw"))).close()
    finally:
        router.close()


def test_make_secrets_makes_a_ca_a_router_certificate_and_a_users_file(tmp_path: Path) -> None:
    if shutil.which("openssl") is None:
        pytest.skip("needs openssl")
    out = tmp_path / "secrets"
    subprocess.run(["bash", str(DEPLOY / "make_secrets.sh"), str(out), "router.lab", "10.0.0.5"], check=True,
                   capture_output=True)
    password = (out / "zenoh_password").read_text().strip()
    assert len(password) >= 32 and (out / "zenoh_users").read_text() == f"gcrl:{password}\n"
    assert {p.name for p in out.iterdir() if p.is_file()} == {
        "zenoh_password", "zenoh_users", "tls_ca.pem", "tls_router.pem", "tls_router.key"}
    text = subprocess.run(["openssl", "x509", "-in", str(out / "tls_router.pem"), "-noout", "-text"],
                          check=True, capture_output=True, text=True).stdout
    assert "DNS:gcrl-router" in text and "DNS:router.lab" in text and "IP Address:10.0.0.5" in text
    subprocess.run(["openssl", "verify", "-CAfile", str(out / "tls_ca.pem"), str(out / "tls_router.pem")], check=True,
                   capture_output=True)
    assert oct(out.stat().st_mode & 0o777) == "0o700"


def test_kube_play_transform_names_pods_as_the_statefulset_would(tmp_path: Path) -> None:
    secrets = tmp_path / "s"
    secrets.mkdir()
    (secrets / "zenoh_password").write_text("x\n")
    from deploy import container_check

    container_check.write_config(tmp_path / "config", 1024)
    container_check.kube(tmp_path / "kube", secrets, tmp_path / "config", "gcrl:t", "gcrl-router:t", 2)
    pods = documents(tmp_path / "kube/30-actors.yaml")
    names = [d["metadata"]["name"] for d in pods if d["kind"] == "Pod"]
    assert names == ["gcrl-actor-0", "gcrl-actor-1"]
    learner = documents(tmp_path / "kube/20-learner-detector.yaml")[0]["spec"]["template"]["spec"]
    assert all("limits" not in c.get("resources", {}) for c in learner["containers"])
    assert {c["image"] for c in learner["containers"]} == {"gcrl:t"}
    secret = json.loads((tmp_path / "kube/secret.yaml").read_text())
    assert secret["data"]["zenoh_password"] == "eAo="  # base64, as Kubernetes and podman >= 4.4 decode it
    # podman 4.3 mounts a Secret's data without decoding it: the values go in as they are.
    container_check.kube(tmp_path / "kube43", secrets, tmp_path / "config", "gcrl:t", "gcrl-router:t", 2,
                         decoded_secrets=False)
    assert json.loads((tmp_path / "kube43/secret.yaml").read_text())["data"]["zenoh_password"] == "x\n"
