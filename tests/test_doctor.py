"""`mindvla doctor`: each check reports what it sees and, when it fails, the command that fixes it."""

from __future__ import annotations

import os
import subprocess
import sys

import pytest

from mindvla import doctor


def test_teacher_checks_follow_the_environment(monkeypatch, tmp_path):
    for var in doctor.TEACHER_ENV.values():
        monkeypatch.delenv(var, raising=False)
    monkeypatch.setenv("MINDVLA_VGGT", str(tmp_path))
    monkeypatch.setenv("MINDVLA_VAE", str(tmp_path / "missing"))
    checks = {c.name: c for c in doctor.check_teachers()}
    assert checks["teacher vggt"].ok and str(tmp_path) in checks["teacher vggt"].detail
    assert not checks["teacher vae"].ok and checks["teacher vae"].fix == "unset MINDVLA_VAE"
    assert checks["teacher clip"].ok and "embedded default" in checks["teacher clip"].detail


def test_disk_check_reports_free_space(tmp_path):
    c = doctor.check_disk(tmp_path)
    assert "GiB" in c.detail and str(tmp_path) in c.detail


def test_suites_that_import_are_ok_and_broken_ones_name_the_fix(monkeypatch):
    real = doctor.importlib.import_module

    def fake(name: str):
        if name == "metaworld":
            raise ImportError("No module named 'metaworld'")
        return real(name)

    monkeypatch.setattr(doctor.importlib, "import_module", fake)
    checks = {c.name: c for c in doctor.check_suites()}
    assert not checks["suite metaworld"].ok
    assert checks["suite metaworld"].fix == "pip install -e '.[sims]'"
    assert "metaworld" in checks["suite metaworld"].detail


def test_a_missing_gl_backend_is_reported_with_its_fix():
    ok, detail = doctor.probe_gl_backend("no-such-backend", timeout=60)
    assert not ok and detail


@pytest.mark.sim
def test_gl_probe_renders_with_the_backend_ci_uses():
    backend = os.environ.get("MUJOCO_GL", "egl")
    ok, detail = doctor.probe_gl_backend(backend)
    assert ok, detail
    fps, _, renderer = detail.partition(" frames/s at 128², ")
    assert float(fps) > 0 and renderer  # the GL renderer is named (llvmpipe: software)


def test_format_prints_one_line_per_check_and_fixes_only_for_failures():
    checks = [doctor.Check("a", True, "fine", "never shown"), doctor.Check("bb", False, "broken", "do this")]
    text = doctor.format_checks(checks).splitlines()
    assert text[0].startswith("ok ") and "never shown" not in "\n".join(text)
    assert text[1].startswith("NO ") and "broken" in text[1]
    assert text[2].strip() == "fix: do this"


@pytest.mark.slow
def test_cli_without_gl_prints_the_screen_and_exits_by_the_checks():
    env = {**os.environ}
    for var in doctor.TEACHER_ENV.values():
        env.pop(var, None)
    env["MINDVLA_SAM3"] = "/nonexistent/sam3"
    proc = subprocess.run([sys.executable, "-m", "mindvla_cli", "doctor", "--no-gl"], capture_output=True,
                          text=True, env=env, timeout=300)
    assert proc.returncode == 1, proc.stderr
    assert "teacher sam3" in proc.stdout and "fix: unset MINDVLA_SAM3" in proc.stdout
    assert "torch" in proc.stdout and "free disk" in proc.stdout
    assert "Traceback" not in proc.stderr
