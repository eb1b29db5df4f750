"""The container manifests in deploy/ (compose, Kubernetes): they parse, and every gcrl
command in them is one `gcrl` accepts with the cluster configs it mounts.

What is checked here without containers: the YAML, the commands and configs, and the shell
that turns a StatefulSet pod name into an actor id. tests/test_container_manifests.py checks
them against their schemas; deploy/container_check.sh runs them with podman.
"""

from __future__ import annotations

import os
import re
import shlex
import subprocess
from pathlib import Path

import pytest
import yaml

from deploy.cli import build_parser
from protocol.config import SystemConfig
from protocol.config_loading import config_from_args

ROOT = Path(__file__).resolve().parent.parent
DEPLOY = ROOT / "deploy"
K8S = sorted((DEPLOY / "k8s").glob("*.yaml"))


def documents(path: Path) -> list[dict]:
    return [d for d in yaml.safe_load_all(path.read_text()) if d is not None]


def containers(doc: dict) -> list[dict]:
    return doc.get("spec", {}).get("template", {}).get("spec", {}).get("containers", [])


def init_containers(doc: dict) -> list[dict]:
    return doc.get("spec", {}).get("template", {}).get("spec", {}).get("initContainers", [])


def container_command(spec: dict, compose: bool = False) -> list[str]:
    """What a container runs: the image's entry point is ``gcrl``; compose's ``entrypoint`` /
    ``command`` and Kubernetes' ``command`` / ``args`` replace it and its arguments."""
    if compose:
        entrypoint, args = spec.get("entrypoint", ["gcrl"]), spec["command"]
    else:
        entrypoint, args = spec.get("command", ["gcrl"]), spec.get("args", [])
    return [*entrypoint, *args]


def gcrl_argv(command: list[str]) -> list[str]:
    """The gcrl arguments of a container command, as a pod named gcrl-actor-3 would run them."""
    if command[:2] == ["sh", "-c"]:
        script = re.sub(r"\$\( .*? \)", "", command[2])  # the optional --resume test
        script = script.replace('"${HOSTNAME##*-}"', "3")
        command = shlex.split(script)
        assert command[0] == "exec", script
        command = command[1:]
    assert command[0] == "gcrl", command
    return [a.replace("/config/", str(DEPLOY / "configs/cluster") + "/") for a in command[1:]]


def check_gcrl_command(command: list[str]) -> SystemConfig:
    argv = gcrl_argv(command)
    args = build_parser(only=argv[0]).parse_args(argv)
    config = config_from_args(SystemConfig, args)
    if argv[0] == "actor":
        assert args.connect and all(e.startswith("tls/") for e in args.connect)
    return config


def test_compose_file_parses_and_its_commands_run_gcrl() -> None:
    compose = documents(DEPLOY / "compose.yaml")[0]
    services = compose["services"]
    assert {"gcrl-router", "learner", "detector", "actor0", "actor1", "config-check"} <= set(services)
    ids = []
    for name, service in services.items():
        config = check_gcrl_command(container_command(service, compose=True))
        if name.startswith("actor"):
            ids.append(service["command"][service["command"].index("--id") + 1])
        elif name not in ("gcrl-router", "config-check"):
            assert config.zenoh.connect == ["tls/gcrl-router:7447"], name
            assert config.zenoh.mode == "client"
    assert len(ids) == len(set(ids)), f"actors share an id: {ids}"
    assert "7447:7447" in services["gcrl-router"]["ports"]
    gpu_services = documents(DEPLOY / "compose.gpu.yaml")[0]["services"]
    gpu = gpu_services["learner"]["deploy"]["resources"]["reservations"]["devices"][0]
    assert gpu["capabilities"] == ["gpu"]


def test_kubernetes_manifests_parse_and_name_what_they_need() -> None:
    kinds: dict[str, dict] = {}
    for path in K8S:
        for doc in documents(path):
            assert {"apiVersion", "kind", "metadata"} <= set(doc), path
            kinds[f"{doc['kind']}/{doc['metadata']['name']}"] = doc
            for container in containers(doc) + init_containers(doc):
                check_gcrl_command(container_command(container))
    assert {"Deployment/gcrl-router", "Service/gcrl-router", "Deployment/gcrl-learner",
            "StatefulSet/gcrl-actor"} <= set(kinds)
    router_port = kinds["Service/gcrl-router"]["spec"]["ports"][0]["port"]
    assert router_port == 7447
    learner = {c["name"]: c for c in containers(kinds["Deployment/gcrl-learner"])}
    assert learner["learner"]["resources"]["limits"]["nvidia.com/gpu"] == 1
    assert "detector" in learner
    actors = kinds["StatefulSet/gcrl-actor"]
    assert actors["spec"]["replicas"] >= 1
    # Every pod's selector labels match its template, or the controller owns nothing.
    for doc in kinds.values():
        if doc["kind"] in ("Deployment", "StatefulSet"):
            assert doc["spec"]["selector"]["matchLabels"].items() <= doc["spec"]["template"]["metadata"]["labels"].items()
    for volume in ("gcrl-config",):
        assert any(v.get("configMap", {}).get("name") == volume
                   for v in actors["spec"]["template"]["spec"]["volumes"])


@pytest.mark.parametrize("pod, actor_id", [("gcrl-actor-0", "0"), ("gcrl-actor-12", "12")])
def test_statefulset_pod_ordinal_becomes_the_actor_id(pod: str, actor_id: str) -> None:
    actors = next(d for d in documents(DEPLOY / "k8s/actors.yaml") if d["kind"] == "StatefulSet")
    script = containers(actors)[0]["command"][2].replace("exec gcrl actor", "echo")
    out = subprocess.run(["sh", "-c", script], env=dict(os.environ, HOSTNAME=pod), capture_output=True,
                         text=True, check=True).stdout.split()
    assert out[out.index("--id") + 1] == actor_id
