"""Helpers of deploy/container_check.sh (run with its tools venv: PyYAML, the stock mcap reader).

    python deploy/container_check.py config DIR                write the check's small run config to DIR
    python deploy/container_check.py kube OUT --secrets DIR --config DIR --image IMG --router-image IMG
                                                               the Kubernetes manifests as podman kube play runs them
    python deploy/container_check.py hosts FILE... --router-ip IP   give the pods of FILEs gcrl-router's address
    python deploy/container_check.py archive DIR...            open every .mcap under DIR with mcap's reader
    python deploy/container_check.py leaks SECRET_FILE PATH... the password in none of the files under PATHs

Standard library, PyYAML and mcap only: nothing of gcrl is imported.
"""

from __future__ import annotations

import argparse
import base64
import copy
import json
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
K8S = ROOT / "deploy" / "k8s"
CLUSTER = ROOT / "deploy" / "configs" / "cluster"

# The shipped cluster config (TLS, password from the mounted secret) made small: a CPU run of
# two short updates, ground-truth masks from the detector service, every episode archived.
CHECK_RUN = """\
# deploy/container_check.sh: deploy/configs/cluster/run.toml (here cluster.toml) made small.
extends = "cluster.toml"
[run]
total_steps = {steps}
[env]
n_objects = 3
image_size = 64
detector_size = 256
control = "ee_delta"
max_steps = 50
[actors]
envs_per_actor = 1
chunk_steps = 64
[detector]
backend = "oracle"
model_dir = ""
device = "cpu"
[learner]
device = "cpu"
torch_threads = 1
steps_per_update = 512
minibatch_size = 128
epochs = 2
hidden = 64
checkpoint_interval_s = 60
[archive]
every_k_episodes = 1
"""


def write_config(out: Path, steps: int) -> None:
    out.mkdir(parents=True, exist_ok=True)
    shutil.copy(CLUSTER / "run.toml", out / "cluster.toml")
    shutil.copy(CLUSTER / "router.toml", out / "router.toml")
    (out / "run.toml").write_text(CHECK_RUN.format(steps=steps))


def load_all(path: Path) -> list[dict]:
    import yaml

    return [d for d in yaml.safe_load_all(path.read_text()) if d]


def dump_all(docs: list[dict], path: Path) -> None:
    import yaml

    path.write_text(yaml.safe_dump_all(docs, sort_keys=False))


def pod_spec(doc: dict) -> dict:
    return doc["spec"]["template"]["spec"] if doc["kind"] in ("Deployment", "StatefulSet") else doc["spec"]


def for_podman(spec: dict, image: str, router_image: str) -> None:
    """What podman cannot take from a pod spec: the GPU limits (no device plugin), the image
    tags of a registry (the locally built ones instead), a secret volume without defaultMode."""
    for v in spec.get("volumes", []):
        if "secret" in v:  # podman 4.3 dereferences defaultMode and optional unset (and has no fsGroup)
            v["secret"].setdefault("defaultMode", 0o444)
            v["secret"].setdefault("optional", False)
    # podman 4.3 removes a finished init container while it still runs ("failed to remove once
    # init container"): the config check it does is compose's config-check, already run.
    spec.pop("initContainers", None)
    for c in spec.get("initContainers", []) + spec.get("containers", []):
        c["image"] = router_image if c["image"].startswith("gcrl-router") else image
        limits = c.get("resources", {}).get("limits", {})
        limits.pop("nvidia.com/gpu", None)
        if not limits:
            c.get("resources", {}).pop("limits", None)


def podman_decodes_secret_data() -> bool:
    """Whether this podman base64-decodes a Secret's ``data`` when it mounts it. 4.3 writes the
    encoded text into the file as it is (podman issue 16625, fixed in 4.4): the router then
    reads its users file as 'invalid format'."""
    try:
        version = subprocess.run(["podman", "version", "--format", "{{.Client.Version}}"], capture_output=True,
                                 text=True, timeout=30).stdout.strip()
        major, minor = (int(part) for part in version.split(".")[:2])
    except (OSError, ValueError, subprocess.SubprocessError):
        return True  # unknown: what Kubernetes and later podman do
    return (major, minor) >= (4, 4)


def kube(out: Path, secrets: Path, config: Path, image: str, router_image: str, actors: int,
         decoded_secrets: bool = True) -> None:
    """The manifests of deploy/k8s as podman kube play takes them, one file per step:
    00-config (the claims; the ConfigMap and Secret kubectl would make from the files apart),
    10-router, 20-learner-detector, 30-actors (the StatefulSet's pods, as it would name them).
    Services are left out: podman has none (the pods get gcrl-router's address by hostAliases)."""
    out.mkdir(parents=True, exist_ok=True)
    config_map = {"apiVersion": "v1", "kind": "ConfigMap", "metadata": {"name": "gcrl-config"},
                  "data": {p.name: p.read_text() for p in sorted(config.glob("*.toml"))}}
    def value(path: Path) -> str:  # what `kubectl create secret --from-file` writes, or what podman 4.3 mounts as it is
        return base64.b64encode(path.read_bytes()).decode() if decoded_secrets else path.read_text()

    secret = {"apiVersion": "v1", "kind": "Secret", "metadata": {"name": "gcrl-secrets"}, "type": "Opaque",
              "data": {p.name: value(p) for p in sorted(secrets.iterdir()) if p.is_file()}}
    claims = load_all(K8S / "config.yaml")
    (out / "secret.yaml").write_text(json.dumps(secret))  # podman secret create: kube play's secret volumes
    dump_all([config_map], out / "configmap.yaml")  # podman kube play --configmap
    dump_all(claims, out / "00-config.yaml")
    for name, source in (("10-router", "router.yaml"), ("20-learner-detector", "learner-detector.yaml")):
        docs = [d for d in load_all(K8S / source) if d["kind"] != "Service"]
        for d in docs:
            for_podman(pod_spec(d), image, router_image)
        dump_all(docs, out / f"{name}.yaml")
    statefulset = next(d for d in load_all(K8S / "actors.yaml") if d["kind"] == "StatefulSet")
    docs = []
    for i in range(actors):
        name = f"{statefulset['metadata']['name']}-{i}"
        spec = copy.deepcopy(statefulset["spec"]["template"]["spec"])
        for_podman(spec, image, router_image)
        for template in statefulset["spec"]["volumeClaimTemplates"]:
            claim = f"{template['metadata']['name']}-{name}"  # the claim a StatefulSet makes for pod N
            docs.append({"apiVersion": "v1", "kind": "PersistentVolumeClaim", "metadata": {"name": claim},
                         "spec": template["spec"]})
            spec.setdefault("volumes", []).append(
                {"name": template["metadata"]["name"], "persistentVolumeClaim": {"claimName": claim}})
        spec["hostname"] = name
        spec["restartPolicy"] = "Never"  # a StatefulSet's Always would start a finished actor again
        docs.append({"apiVersion": "v1", "kind": "Pod",
                     "metadata": {"name": name, "labels": statefulset["spec"]["template"]["metadata"]["labels"]},
                     "spec": spec})
    dump_all(docs, out / "30-actors.yaml")


def hosts(files: list[Path], router_ip: str) -> None:
    for path in files:
        docs = load_all(path)
        for d in docs:
            if d["kind"] in ("Deployment", "StatefulSet", "Pod"):
                pod_spec(d)["hostAliases"] = [{"ip": router_ip, "hostnames": ["gcrl-router"]}]
        dump_all(docs, path)


def archive(dirs: list[Path]) -> int:
    """Every .mcap under ``dirs`` opened with the stock reader: its summary and every message."""
    from mcap.reader import make_reader

    files = sorted(p for d in dirs for p in d.rglob("*.mcap"))
    if not files:
        print(f"archive: no .mcap file under {', '.join(map(str, dirs))}")
        return 1
    for path in files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            n = sum(1 for _ in reader.iter_messages())
        topics = sorted({c.topic for c in summary.channels.values()}) if summary else []
        print(f"archive: {path.name}: {n} messages on {len(topics)} channels, readable by mcap's reader")
        if n == 0:
            return 1
    return 0


def leaks(secret_file: Path, paths: list[Path]) -> int:
    secret = secret_file.read_text().strip().encode()
    found, scanned = [], 0
    for root in paths:
        for p in [root] if root.is_file() else root.rglob("*"):
            if p.is_file() and p.resolve() != secret_file.resolve():
                scanned += 1
                if secret in p.read_bytes():
                    found.append(str(p))
    print(f"leaks: scanned {scanned} files for the password: {'found in ' + ', '.join(found) if found else 'in none'}")
    return 1 if found else 0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="container_check.py")
    sub = parser.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("config")
    p.add_argument("out", type=Path)
    p.add_argument("--steps", type=int, default=1024)
    p = sub.add_parser("kube")
    p.add_argument("out", type=Path)
    p.add_argument("--secrets", type=Path, required=True)
    p.add_argument("--config", type=Path, required=True)
    p.add_argument("--image", required=True)
    p.add_argument("--router-image", required=True)
    p.add_argument("--actors", type=int, default=2)
    p = sub.add_parser("hosts")
    p.add_argument("files", type=Path, nargs="+")
    p.add_argument("--router-ip", required=True)
    p = sub.add_parser("archive")
    p.add_argument("dirs", type=Path, nargs="+")
    p = sub.add_parser("leaks")
    p.add_argument("secret_file", type=Path)
    p.add_argument("paths", type=Path, nargs="+")
    a = parser.parse_args(argv)
    if a.cmd == "config":
        write_config(a.out, a.steps)
    elif a.cmd == "kube":
        kube(a.out, a.secrets, a.config, a.image, a.router_image, a.actors, podman_decodes_secret_data())
    elif a.cmd == "hosts":
        hosts(a.files, a.router_ip)
    elif a.cmd == "archive":
        return archive(a.dirs)
    elif a.cmd == "leaks":
        return leaks(a.secret_file, a.paths)
    return 0


if __name__ == "__main__":
    sys.exit(main())
