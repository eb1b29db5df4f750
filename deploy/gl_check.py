"""Can MuJoCo render headless here (``MUJOCO_GL=egl``)? If not, which system packages bring it.

The env renders its wrist camera offscreen through EGL. On a machine without a GPU that is
Mesa's software renderer, llvmpipe; the libraries come from the system, not from pip:

- ``libEGL.so.1`` (the EGL dispatcher, Debian/Ubuntu package ``libegl1``),
- Mesa's EGL driver ``libEGL_mesa.so.0`` (``libegl-mesa0``; an NVIDIA box has ``libEGL_nvidia.so.0``
  from its driver instead),
- ``libOpenGL.so.0`` or ``libGL.so.1`` (``libopengl0``, ``libgl1``: PyOpenGL loads the GL
  functions from them),
- the llvmpipe driver itself (``libgl1-mesa-dri``: ``dri/swrast_dri.so``, in newer Mesa
  ``libgallium-*.so``).

``libgles2`` is not needed (MuJoCo asks for desktop GL), nor ``libosmesa6`` (only for
``MUJOCO_GL=osmesa``). Checked on a bare Debian 12 (``mmdebstrap --variant=minbase``, python3
only, the project's site-packages mounted, December 2026): no context at first (PyOpenGL
finds no EGL library); with ``libegl1 libopengl0`` (which bring ``libegl-mesa0``) still none
("Cannot initialize a EGL device display": no driver); with ``libgl1-mesa-dri`` as well the
context is llvmpipe's and the env renders. ``libgl1`` is in the line for GLX and for PyOpenGL
builds that load ``libGL``. ``python -m deploy.gl_check`` (what ``deploy/setup.sh`` runs) makes a
real MuJoCo EGL context in a child process and prints the renderer, or says what is missing
and the ``apt-get`` line that installs it; exit status 0 or 1.
"""

from __future__ import annotations

import glob
import os
import subprocess
import sys

APT_PACKAGES = ("libegl1", "libegl-mesa0", "libgl1", "libopengl0", "libgl1-mesa-dri")
APT_LINE = "sudo apt-get install -y " + " ".join(APT_PACKAGES)
# (any of these sonames, what it is, the Debian/Ubuntu package)
LIBRARIES = (
    (("libEGL.so.1",), "the EGL dispatcher", "libegl1"),
    (("libEGL_mesa.so.0", "libEGL_nvidia.so.0"), "an EGL driver (Mesa's or NVIDIA's)", "libegl-mesa0"),
    (("libOpenGL.so.0", "libGL.so.1"), "the OpenGL library", "libopengl0 libgl1"),
)
DRI_DIRS = ("/usr/lib/x86_64-linux-gnu/dri", "/usr/lib/aarch64-linux-gnu/dri", "/usr/lib64/dri", "/usr/lib/dri")
PROBE = """
import mujoco
context = mujoco.GLContext(16, 16)
context.make_current()
from OpenGL import GL
print(GL.glGetString(GL.GL_RENDERER).decode(), "|", GL.glGetString(GL.GL_VERSION).decode())
context.free()
"""


def shared_libraries(ldconfig_output: str | None = None) -> set[str]:
    """The sonames the dynamic linker knows (``ldconfig -p``); empty when ldconfig is absent."""
    if ldconfig_output is None:
        for ldconfig in ("ldconfig", "/sbin/ldconfig", "/usr/sbin/ldconfig"):
            try:
                ldconfig_output = subprocess.run([ldconfig, "-p"], capture_output=True, text=True,
                                                 timeout=20).stdout
                break
            except (OSError, subprocess.TimeoutExpired):
                continue
        else:
            return set()
    return {line.split()[0] for line in ldconfig_output.splitlines()[1:] if line.strip()}


def has_software_driver(known: set[str]) -> bool:
    """Mesa's llvmpipe: ``swrast_dri.so`` in a DRI directory, or ``libgallium`` (Mesa 24 and later)."""
    if any(name.startswith("libgallium") for name in known):
        return True
    dirs = [os.environ.get("LIBGL_DRIVERS_PATH", ""), *DRI_DIRS]
    return any(glob.glob(os.path.join(d, pattern)) for d in dirs if d for pattern in
               ("swrast_dri.so", "libgallium*.so"))


def missing(known: set[str] | None = None, software_driver: bool | None = None) -> list[tuple[str, str]]:
    """(what, package) of each library headless MuJoCo needs that the linker does not know."""
    known = shared_libraries() if known is None else known
    if not known:
        return []  # no ldconfig: nothing to say beyond the probe
    gone = [(f"{' or '.join(names)} ({what})", package) for names, what, package in LIBRARIES
            if not any(n in known for n in names)]
    nvidia = "libEGL_nvidia.so.0" in known
    if not nvidia and not (has_software_driver(known) if software_driver is None else software_driver):
        gone.append(("swrast_dri.so / libgallium (Mesa's llvmpipe, the software renderer)", "libgl1-mesa-dri"))
    return gone


def probe(python: str = sys.executable, timeout_s: float = 120.0) -> tuple[bool, str]:
    """(whether a MuJoCo EGL context could be made, the renderer or the error's last line)."""
    env = dict(os.environ, MUJOCO_GL="egl", PYOPENGL_PLATFORM="egl")
    try:
        done = subprocess.run([python, "-c", PROBE], capture_output=True, text=True, env=env, timeout=timeout_s)
    except subprocess.TimeoutExpired:
        return False, f"making an EGL context took over {timeout_s:.0f} s"
    if done.returncode == 0 and done.stdout.strip():
        return True, done.stdout.strip().splitlines()[-1]
    lines = [line for line in (done.stderr or done.stdout).splitlines() if line.strip()]
    return False, lines[-1] if lines else f"exit status {done.returncode}"


def report(ok: bool, detail: str, gone: list[tuple[str, str]]) -> str:
    if ok:
        return (f"MuJoCo headless rendering (MUJOCO_GL=egl): OK, {detail} (its system libraries, on "
                f"Debian/Ubuntu: {' '.join(APT_PACKAGES)})")
    lines = [f"MuJoCo headless rendering (MUJOCO_GL=egl): NOT AVAILABLE ({detail})"]
    for what, package in gone:
        lines.append(f"  missing: {what}, Debian/Ubuntu package {package}")
    lines.append("  The env renders its camera through EGL (Mesa's llvmpipe on a machine without a GPU).")
    lines.append(f"  On Debian or Ubuntu install the system libraries with:\n    {APT_LINE}")
    lines.append("  (other distributions: Mesa's EGL and DRI drivers and libglvnd, e.g. dnf install mesa-libEGL "
                 "mesa-dri-drivers libglvnd-opengl)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ok, detail = probe()
    print(report(ok, detail, [] if ok else missing()), file=sys.stdout if ok else sys.stderr)
    return 0 if ok else 1


if __name__ == "__main__":
    sys.exit(main())
