"""Shared fixtures: small LIBERO-layout demo dirs (written with DemoWriter) and supervision dirs
(written with SupervisionWriter). They are data fixtures, not a simulator: each demo moves a coloured
square across the agentview image along a smooth path, with the state and action consistent with it,
so a policy can learn something from the images."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mindvla.formats.hdf5 import Demo, DemoWriter

LANGS = ["put the red bowl on the plate", "open the top drawer and put the bowl inside"]

def make_demo(rng: np.random.Generator, T: int, size: int, action_dim: int = 7, nan: bool = False) -> Demo:
    """One synthetic demo: a square moving along a random smooth path in both cameras."""
    start, goal = rng.uniform(0.2, 0.8, 2), rng.uniform(0.2, 0.8, 2)
    alpha = np.linspace(0, 1, T)[:, None]
    pos = start + (goal - start) * alpha  # [T, 2] in [0, 1]
    ee = np.concatenate([pos, np.zeros((T, 1)), np.zeros((T, 3))], 1)  # [T, 6]
    grip = np.stack([np.linspace(0.04, 0.0, T), -np.linspace(0.04, 0.0, T)], 1)  # [T, 2]
    actions = np.zeros((T, action_dim))
    actions[:-1, :2] = np.diff(pos, axis=0) * 10
    actions[:, -1] = np.where(alpha[:, 0] > 0.5, 1.0, -1.0)
    if nan:
        actions[T // 2, 0] = np.nan
    agent = np.full((T, size, size, 3), 40, np.uint8)
    wrist = np.full((T, size, size, 3), 90, np.uint8)
    r = max(1, size // 8)
    for t in range(T):
        cy, cx = (pos[t] * (size - 1)).astype(int)
        agent[t, max(0, cy - r):cy + r, max(0, cx - r):cx + r] = (220, 30, 30)
        wrist[t, max(0, size - cy - 2 * r):size - cy, :] = (30, 200, 30)
    joints = rng.normal(size=(T, 7))
    return Demo(name="", actions=actions, obs={"agentview_rgb": agent, "eye_in_hand_rgb": wrist, "ee_states": ee,
                                               "gripper_states": grip, "joint_states": joints},
                states=rng.normal(size=(T, 10)))


def write_demo_dir(root: str | Path, n_tasks: int = 2, n_demos: int = 2, T: int = 10, size: int = 32,
                   action_dim: int = 7, seed: int = 0) -> Path:
    """``root/task_<k>.hdf5`` in the LIBERO layout; demo lengths T, T+1, ... so episodes differ."""
    root = Path(root)
    rng = np.random.default_rng(seed)
    for k in range(n_tasks):
        with DemoWriter(root / f"task_{k}.hdf5", language=LANGS[k % len(LANGS)],
                        env_args={"env_name": "test"}, bddl="(define (problem test))") as w:
            for d in range(n_demos):
                w.add(make_demo(rng, T + d, size, action_dim))
    return root


def write_supervision_dir(root: str | Path, demo_dir: str | Path, latent_shape=(3, 2, 8, 8), J: int = 2,
                          D: int = 16, seed: int = 0, phase_fail: tuple[str, str] | None = None,
                          teacher_layers: tuple[int, ...] = (4, 11)) -> Path:
    """A supervision dir for every task of ``demo_dir``: two targets per task, m_t = 0 for the first
    half of each demo and 1 for the second, -1 on the first step; ``phase_fail`` = (task, demo) that fails."""
    from mindvla.formats.hdf5 import DemoFile, list_demo_files
    from mindvla.supervision.store import SupervisionWriter

    rng = np.random.default_rng(seed)
    w = SupervisionWriter(root, teachers={"vae": "test:random", "vggt": "test:random"},
                          latent_shape=latent_shape, teacher_layers=teacher_layers)
    for path in list_demo_files(demo_dir):
        task = path.stem
        tids = [f"{task}__t{i}" for i in range(2)]
        for tid in tids:
            w.add_target(tid, {"phrase": tid}, tri=rng.normal(size=latent_shape).astype(np.float32),
                         geo=rng.normal(size=(J, D)).astype(np.float32))
        per_demo, demos = {}, {}
        with DemoFile(path) as f:
            for name in f.demo_names():
                T = f.length(name)
                m = np.where(np.arange(T) < T // 2, 0, 1).astype(np.int16)
                m[0] = -1
                per_demo[name] = {"m": m, "scene_geo": rng.normal(size=(T, J, D)).astype(np.float16),
                                  "crop_geo": rng.normal(size=(T, J, D)).astype(np.float16)}
                demos[name] = {"phase_ok": (task, name) != phase_fail, "length": T}
            w.add_task(task, {"language": f.language, "targets": tids, "demos": demos}, per_demo)
    return Path(root)


@pytest.fixture(scope="session")
def demo_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return write_demo_dir(tmp_path_factory.mktemp("demos"))


@pytest.fixture(scope="session")
def sup_dir(tmp_path_factory: pytest.TempPathFactory, demo_dir: Path) -> Path:
    return write_supervision_dir(tmp_path_factory.mktemp("sup"), demo_dir)




@pytest.fixture(autouse=True, scope="session")
def _one_thread():
    """The test machine is shared: one torch thread keeps small models fast and deterministic."""
    import torch

    torch.set_num_threads(1)
