"""deploy/setup.sh's two decisions: where the CPU build of torch comes from
(deploy/torch_choice.py, from pip's dry-run report) and whether MuJoCo can render headless
(deploy/gl_check.py, which names the apt-get line when it cannot)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from deploy import gl_check, torch_choice

ROOT = Path(__file__).resolve().parents[1]

# `pip install --dry-run --ignore-installed --no-deps --report` of torch==2.13.0 (pip 26.3,
# CPython 3.11, x86_64 Linux), trimmed to the fields read; the index's host replaced.
# A stock machine (pip knows only the public index): the CUDA build.
STOCK_REPORT = {
    "version": "1",
    "install": [{
        "download_info": {"url": "https://index.invalid/packages/torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl"},
        "metadata": {"name": "torch", "version": "2.13.0", "requires_dist": [
            "filelock", "typing-extensions>=4.10.0", "sympy>=1.13.3", "networkx>=2.5.1", "jinja2", "fsspec>=0.8.5",
            'nvidia-cudnn-cu13==9.20.0.48; platform_system == "Linux"',
            'nvidia-cusparselt-cu13==0.8.1; platform_system == "Linux"',
            'nvidia-nccl-cu13==2.29.7; platform_system == "Linux"',
            'triton==3.7.0; platform_system == "Linux"',
            'opt-einsum>=3.3; extra == "opt-einsum"']},
    }],
}
# This machine (a local wheel directory in pip's configuration): the CPU build.
LOCAL_REPORT = {
    "version": "1",
    "install": [{
        "download_info": {"url": "file:///opt/wheels/torch-2.13.0%2Bcpu-cp311-cp311-manylinux_2_28_x86_64.whl"},
        "metadata": {"name": "torch", "version": "2.13.0+cpu", "requires_dist": [
            "filelock", "typing-extensions>=4.10.0", "sympy>=1.13.3", "networkx>=2.5.1", "jinja2", "fsspec>=0.8.5",
            'opt-einsum>=3.3; extra == "opt-einsum"']},
    }],
}


def test_a_stock_machine_gets_the_cpu_index_and_a_cpu_wheel_keeps_pip_as_configured():
    choice, reason = torch_choice.decide(STOCK_REPORT)
    assert choice == "cpu-index" and "nvidia-cudnn-cu13" in reason and torch_choice.CPU_INDEX in reason
    assert torch_choice.decide(LOCAL_REPORT)[0] == "default"
    # A platform's plain wheel without GPU requirements (macOS, a CPU-only platform) is a CPU build.
    plain = {"install": [{"metadata": {"name": "torch", "version": "2.13.0", "requires_dist": ["sympy"]}}]}
    assert torch_choice.decide(plain)[0] == "default"
    cuda_local = {"install": [{"metadata": {"name": "torch", "version": "2.13.0+cu128", "requires_dist": []}}]}
    assert torch_choice.decide(cuda_local)[0] == "cpu-index"
    assert torch_choice.decide({"install": []})[0] == "none"


def test_the_script_prints_what_setup_reads(tmp_path):
    report = tmp_path / "report.json"
    report.write_text(json.dumps(STOCK_REPORT))
    done = subprocess.run([sys.executable, str(ROOT / "deploy/torch_choice.py"), "--report", str(report),
                           "torch==2.13.0"], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.split() == ["cpu-index", "torch==2.13.0", "https://download.pytorch.org/whl/cpu"]
    assert "CUDA build" in done.stderr


def _stock_env() -> dict[str, str]:
    """pip as on a stock machine: no configuration file, no extra index or wheel directory."""
    env = {k: v for k, v in os.environ.items() if not k.startswith("PIP_") or k == "PIP_CERT"}
    return env | {"PIP_CONFIG_FILE": os.devnull, "PIP_DISABLE_PIP_VERSION_CHECK": "1"}


def test_a_real_dry_run_with_this_machines_pip():
    """pip as configured here: it picks a CPU wheel, so setup installs with pip's configuration;
    its configuration dropped (a stock machine's pip): PyTorch's CPU index. The second needs
    the network, and is skipped without it."""
    script = str(ROOT / "deploy/torch_choice.py")
    here = subprocess.run([sys.executable, script, "torch==2.13.0"], capture_output=True, text=True, timeout=300)
    if "+cpu" not in here.stderr and here.stdout.startswith("none"):
        pytest.skip(f"pip here resolves no torch==2.13.0: {here.stderr.strip()[-300:]}")
    if "+cpu" in here.stderr:  # this machine's configuration holds a CPU wheel
        assert here.stdout.split()[0] == "default", here.stderr
    stock = subprocess.run([sys.executable, script, "torch==2.13.0"], capture_output=True, text=True, timeout=300,
                           env=_stock_env())
    if stock.stdout.startswith("none"):
        pytest.skip(f"pip's public index not reachable: {stock.stderr.strip()[-300:]}")
    assert stock.stdout.split()[0] == "cpu-index", stock.stderr
    assert "CUDA build" in stock.stderr


def test_setup_sh_asks_torch_choice_and_gl_check():
    text = (ROOT / "deploy/setup.sh").read_text()
    assert "deploy/torch_choice.py" in text and '--index-url "$cpu_index"' in text
    assert "deploy.gl_check" in text
    subprocess.run(["bash", "-n", str(ROOT / "deploy/setup.sh")], check=True, timeout=30)


LDCONFIG = """5 libs found in cache `/etc/ld.so.cache'
	libEGL.so.1 (libc6,x86-64) => /lib/x86_64-linux-gnu/libEGL.so.1
	libEGL_mesa.so.0 (libc6,x86-64) => /lib/x86_64-linux-gnu/libEGL_mesa.so.0
	libGL.so.1 (libc6,x86-64) => /lib/x86_64-linux-gnu/libGL.so.1
	libc.so.6 (libc6,x86-64) => /lib/x86_64-linux-gnu/libc.so.6
"""


def test_gl_check_names_what_is_missing_and_the_apt_line():
    known = gl_check.shared_libraries(LDCONFIG)
    assert {"libEGL.so.1", "libEGL_mesa.so.0", "libGL.so.1"} <= known
    assert gl_check.missing(known, software_driver=True) == []
    gone = gl_check.missing({"libc.so.6"}, software_driver=False)
    assert [package for _, package in gone] == ["libegl1", "libegl-mesa0", "libopengl0 libgl1", "libgl1-mesa-dri"]
    text = gl_check.report(False, "ImportError: Cannot initialize a EGL device display", gone)
    assert "NOT AVAILABLE" in text and "apt-get install -y libegl1 libegl-mesa0 libgl1 libopengl0 libgl1-mesa-dri" in text


def test_gl_check_makes_a_context_here_and_says_so_when_egl_has_no_driver(monkeypatch):
    ok, detail = gl_check.probe()
    assert ok, detail  # the tests render, so this machine must
    # No EGL vendor library (as without libegl-mesa0): the probe fails, and main says what to install.
    monkeypatch.setenv("__EGL_VENDOR_LIBRARY_FILENAMES", "/nonexistent/egl_vendor.json")
    done = subprocess.run([sys.executable, "-m", "deploy.gl_check"], capture_output=True, text=True, timeout=120,
                          cwd=ROOT)
    assert done.returncode == 1
    assert "NOT AVAILABLE" in done.stderr and gl_check.APT_LINE in done.stderr
