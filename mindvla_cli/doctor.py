"""mindvla doctor: one screen on what works here.

    mindvla doctor            all checks (renders a small MuJoCo scene with egl and osmesa)
    mindvla doctor --no-gl    skip the rendering probe
"""

from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--no-gl", action="store_true", help="skip the GL rendering probe")


def run(args: argparse.Namespace) -> int:
    from mindvla.doctor import format_checks, run_checks

    checks = run_checks(gl=not args.no_gl)
    print(format_checks(checks))
    return 0 if all(c.ok for c in checks) else 1
