"""LeRobot v3 datasets: export -> import round trip, the layout lerobot reads, training on an imported set."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from conftest import write_demo_dir

from mindvla.formats import lerobot
from mindvla.formats.hdf5 import DemoFile, list_demo_files


@pytest.fixture(scope="module")
def exported(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("lerobot")
    demos = write_demo_dir(root / "demos", n_tasks=2, n_demos=2, T=12, size=32)
    out = lerobot.export_lerobot(demos, root / "ds", images="libero", fps=20)
    return demos, out


def _demos(folder: Path) -> dict[str, list]:
    out = {}
    for p in list_demo_files(folder):
        with DemoFile(p) as f:
            out[f.language] = [f.read(n) for n in f.demo_names()]
    return out


def test_layout_is_lerobot_v3(exported: tuple[Path, Path]) -> None:
    _, ds = exported
    info = json.loads((ds / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 4 and info["total_tasks"] == 2
    assert info["total_frames"] == 2 * (12 + 13) and info["fps"] == 20 and info["splits"] == {"train": "0:4"}
    assert info["features"]["observation.images.image"]["dtype"] == "video"
    assert info["features"]["observation.state"]["shape"] == [8] and info["features"]["action"]["shape"] == [7]
    frames = pq.read_table(ds / "data" / "chunk-000" / "file-000.parquet")
    assert {"observation.state", "action", "timestamp", "frame_index", "episode_index", "index",
            "task_index"} <= set(frames.column_names)
    assert frames.num_rows == info["total_frames"] and frames["index"].to_pylist() == list(range(frames.num_rows))
    eps = pq.read_table(ds / "meta" / "episodes" / "chunk-000" / "file-000.parquet").to_pydict()
    assert eps["dataset_to_index"][-1] == frames.num_rows and eps["length"] == [12, 13, 12, 13]
    key = "observation.images.wrist_image"
    assert eps[f"videos/{key}/from_timestamp"][1] == pytest.approx(12 / 20)
    tasks = pq.read_table(ds / "meta" / "tasks.parquet")
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]  # pandas reads it as the index
    assert len(lerobot.read_video(ds / "videos" / key / "chunk-000" / "file-000.mp4")) == info["total_frames"]
    stats = json.loads((ds / "meta" / "stats.json").read_text())
    assert len(stats["action"]["mean"]) == 7
    assert np.asarray(stats["observation.images.image"]["mean"]).shape == (3, 1, 1)


def test_round_trip_is_exact_up_to_the_codec(exported: tuple[Path, Path], tmp_path: Path) -> None:
    demos, ds = exported
    files = lerobot.import_lerobot(ds, tmp_path / "back")
    assert len(files) == 2
    before, after = _demos(demos), _demos(tmp_path / "back")
    assert set(before) == set(after)
    for lang, eps in before.items():
        for a, b in zip(eps, after[lang]):
            assert np.array_equal(a.actions.astype(np.float32), b.actions)
            assert np.array_equal(a.state_vector(), b.state_vector())
            for cam in ("agentview_rgb", "eye_in_hand_rgb"):
                err = np.abs(a.obs[cam].astype(int) - b.obs[cam].astype(int))
                assert err.mean() < 2.0 and np.percentile(err, 99) < 40, (cam, err.mean())
    # the stored frames are mirrored (LIBERO ports' orientation); reading them back undoes it
    with DemoFile(list_demo_files(demos)[0]) as f:  # the dataset's first episode, upright
        first = f.read("demo_0").obs["agentview_rgb"].astype(int)
    stored = lerobot.read_video(ds / "videos" / "observation.images.image" / "chunk-000" / "file-000.mp4")
    stored = stored[: len(first)].astype(int)
    assert np.abs(stored[:, :, ::-1] - first).mean() < 0.5 * np.abs(stored - first).mean()


@pytest.mark.slow
def test_cli_round_trip_train_and_errors(exported: tuple[Path, Path], tmp_path: Path) -> None:
    _, ds = exported
    cli = [sys.executable, "-m", "mindvla_cli"]
    back = tmp_path / "imported"
    done = subprocess.run([*cli, "demos", "import-lerobot", str(ds), "--out", str(back)], capture_output=True,
                          text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    run = tmp_path / "run"
    done = subprocess.run([*cli, "train", "--preset", "test", "--variant", "A0", "--demos", str(back), "--run-dir",
                           str(run), "--set", "train.steps=2"],
                          capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert (run / "last").exists()
    # exporting onto an existing dataset, or importing a folder that is no dataset: one line, no traceback
    for args in (["export-lerobot", str(back), "--out", str(ds)], ["import-lerobot", str(tmp_path), "--out",
                                                                      str(tmp_path / "x")]):
        bad = subprocess.run([*cli, "demos", *args], capture_output=True, text=True, timeout=60)
        assert bad.returncode != 0 and "Traceback" not in bad.stderr and len(bad.stderr.strip().splitlines()) == 1


def test_supervision_of_an_imported_set_names_what_is_missing(exported: tuple[Path, Path], tmp_path: Path) -> None:
    from mindvla.errors import UserError
    from mindvla.supervision.build import build_supervision

    _, ds = exported
    lerobot.import_lerobot(ds, tmp_path / "imp")
    with pytest.raises(UserError, match="agentview_seg") as e:
        build_supervision(tmp_path / "imp", tmp_path / "sup", rrd=False, candidates="recorded", reconstruct="sim-mesh")
    assert "\n" not in str(e.value)
