"""`mindvla doctor`: what works on this machine, each problem with the command that fixes it."""

from __future__ import annotations

import importlib
import os
import platform
import shutil
import subprocess
import sys
import textwrap
from dataclasses import dataclass
from pathlib import Path

# Teacher slots and the environment variable that points each at local weights.
TEACHER_ENV = {
    "vggt": "MINDVLA_VGGT",
    "vae": "MINDVLA_VAE",
    "clip": "MINDVLA_CLIP",
    "sam3": "MINDVLA_SAM3",
    "qwen": "MINDVLA_QWEN",
}

_RENDER_PROBE = textwrap.dedent("""
    import time, mujoco
    xml = ('<mujoco><worldbody><light pos="0 0 3" dir="0 0 -1"/>'
           '<geom type="plane" size="2 2 .1" rgba=".8 .8 .8 1"/>'
           '<body pos="0 0 .2"><freejoint/><geom type="box" size=".2 .2 .2" rgba="1 0 0 1"/></body>'
           '</worldbody></mujoco>')
    m = mujoco.MjModel.from_xml_string(xml); d = mujoco.MjData(m); mujoco.mj_forward(m, d)
    r = mujoco.Renderer(m, 128, 128)
    r.update_scene(d); img = r.render()
    assert img.shape == (128, 128, 3) and img.max() > 0, "rendered a blank frame"
    t = time.perf_counter(); n = 50
    for _ in range(n):
        mujoco.mj_step(m, d); r.update_scene(d); r.render()
    fps = n / (time.perf_counter() - t)
    try:
        from OpenGL import GL
        gl = GL.glGetString(GL.GL_RENDERER).decode().split(" (")[0]
    except Exception:
        gl = "unknown renderer"
    print(fps, gl, sep="|")
    r.close()
""")


@dataclass
class Check:
    name: str
    ok: bool
    detail: str
    fix: str = ""


def check_python() -> Check:
    ok = sys.version_info[:2] == (3, 11)
    return Check("python", ok, platform.python_version(),
                 "" if ok else "python3.11 -m venv .venv && . .venv/bin/activate")


def check_torch() -> Check:
    try:
        import torch
    except ImportError:
        return Check("torch", False, "not installed", "pip install torch==2.13.0")
    cuda = torch.cuda.is_available()
    detail = f"{torch.__version__}, " + (f"CUDA: {torch.cuda.get_device_name(0)}" if cuda else "CPU only")
    ok = torch.__version__.split("+")[0] == "2.13.0"
    return Check("torch", ok, detail, "" if ok else "pip install torch==2.13.0")


def probe_gl_backend(backend: str, timeout: float = 60.0) -> tuple[bool, str]:
    """Render a small MuJoCo scene headless with ``MUJOCO_GL=backend``; (ok, frames/s or error)."""
    env = {**os.environ, "MUJOCO_GL": backend, "PYOPENGL_PLATFORM": backend}
    try:
        proc = subprocess.run([sys.executable, "-c", _RENDER_PROBE], env=env, capture_output=True, text=True,
                              timeout=timeout)
    except subprocess.TimeoutExpired:
        return False, "timed out"
    if proc.returncode != 0:
        err = proc.stderr.split("Exception ignored")[0]
        lines = [ln for ln in err.strip().splitlines() if ln.strip()]
        return False, lines[-1][:160] if lines else f"exit {proc.returncode}"
    fps, _, gl = proc.stdout.strip().rpartition("\n")[2].partition("|")
    soft = " (software: a LIBERO frame costs ~10 ms with decimated meshes, ~40 ms with full ones)" \
        if "llvmpipe" in gl or "softpipe" in gl else ""
    return True, f"{float(fps):.0f} frames/s at 128², {gl or 'unknown renderer'}{soft}"


def check_gl() -> list[Check]:
    """One working offscreen backend is enough; the others are listed for information."""
    results = {b: probe_gl_backend(b) for b in ("egl", "osmesa")}
    any_ok = any(ok for ok, _ in results.values())
    fixes = {"egl": "apt-get install -y libegl1 libgl1 libegl-mesa0", "osmesa": "apt-get install -y libosmesa6"}
    out = []
    for backend, (ok, detail) in results.items():
        if ok:
            out.append(Check(f"MUJOCO_GL={backend}", True, detail))
        elif any_ok:
            out.append(Check(f"MUJOCO_GL={backend}", True, f"unavailable ({detail}); not needed"))
        else:
            out.append(Check(f"MUJOCO_GL={backend}", False, detail, fixes[backend]))
    current = os.environ.get("MUJOCO_GL")
    good = [b for b, (ok, _) in results.items() if ok]
    if good and current not in good:
        out.append(Check("MUJOCO_GL set", False, f"MUJOCO_GL={current or '(unset)'}",
                         f"export MUJOCO_GL={good[0]}"))
    return out


def check_suites() -> list[Check]:
    out = []
    for name, module, extra in (("metaworld", "metaworld", "sims"), ("robosuite", "robosuite", "sims"),
                                ("libero", "mindvla.sims.libero", "sims")):
        try:
            importlib.import_module(module)
            out.append(Check(f"suite {name}", True, "imports"))
        except Exception as e:  # noqa: BLE001 - any import failure is what we report
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            out.append(Check(f"suite {name}", False, msg[:120], f"pip install -e '.[{extra}]'"))
    return out


def check_teachers() -> list[Check]:
    out = []
    for slot, var in TEACHER_ENV.items():
        path = os.environ.get(var)
        if not path:
            out.append(Check(f"teacher {slot}", True, f"embedded default ({var} not set)"))
        elif Path(path).exists():
            out.append(Check(f"teacher {slot}", True, f"{var}={path}"))
        else:
            out.append(Check(f"teacher {slot}", False, f"{var}={path} does not exist", f"unset {var}"))
    return out


def check_disk(path: str | Path = ".") -> Check:
    free = shutil.disk_usage(path).free / 2**30
    ok = free > 5
    return Check("free disk", ok, f"{free:.1f} GiB at {Path(path).resolve()}",
                 "" if ok else "free space: quick scale needs ~2 GiB, paper scale ~200 GiB")


def run_checks(gl: bool = True) -> list[Check]:
    checks = [check_python(), check_torch()]
    if gl:
        checks += check_gl()
    checks += check_suites() + check_teachers() + [check_disk()]
    return checks


def format_checks(checks: list[Check]) -> str:
    width = max(len(c.name) for c in checks)
    lines = []
    for c in checks:
        lines.append(f"{'ok ' if c.ok else 'NO '} {c.name:<{width}}  {c.detail}")
        if not c.ok and c.fix:
            lines.append(f"    {'':<{width}}  fix: {c.fix}")
    return "\n".join(lines)
