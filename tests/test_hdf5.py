"""LIBERO-layout HDF5: write/read round trip and the errors of unusable files."""

import h5py
import numpy as np
import pytest
from conftest import make_demo

from mindvla.formats.hdf5 import DemoFile, DemoFileError, DemoWriter, list_demo_files


def test_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    demos = [make_demo(rng, 6, 16), make_demo(rng, 8, 16)]
    with DemoWriter(tmp_path / "task.hdf5", language="open the drawer", env_args={"a": 1}, bddl="(x)") as w:
        for d in demos:
            w.add(d)
    with DemoFile(tmp_path / "task.hdf5") as f:
        assert f.language == "open the drawer" and f.env_args == {"a": 1} and f.bddl == "(x)"
        assert f.demo_names() == ["demo_0", "demo_1"] and f.length("demo_1") == 8
        assert f.attrs["total"] == 14
        back = list(f)
    for d, b in zip(demos, back):
        np.testing.assert_array_equal(d.actions, b.actions)
        for k in d.obs:
            np.testing.assert_array_equal(d.obs[k], b.obs[k])
        assert b.state_vector().shape == (len(d), 8)
    assert list_demo_files(tmp_path) == [tmp_path / "task.hdf5"]


def test_demo_names_sort_numerically(tmp_path):
    rng = np.random.default_rng(0)
    with DemoWriter(tmp_path / "t.hdf5", language="x") as w:
        for _ in range(11):
            w.add(make_demo(rng, 3, 8))
    with DemoFile(tmp_path / "t.hdf5") as f:
        assert f.demo_names()[-2:] == ["demo_9", "demo_10"]


def test_aborted_writer_leaves_nothing(tmp_path):
    with pytest.raises(RuntimeError), DemoWriter(tmp_path / "t.hdf5", language="x") as w:
        w.add(make_demo(np.random.default_rng(0), 3, 8))
        raise RuntimeError("boom")
    assert list(tmp_path.iterdir()) == []


def test_unusable_files(tmp_path):
    with h5py.File(tmp_path / "nodata.hdf5", "w") as f:
        f.create_group("other")
    with pytest.raises(DemoFileError, match="nodata.hdf5: no 'data' group"):
        DemoFile(tmp_path / "nodata.hdf5")
    (tmp_path / "junk.hdf5").write_bytes(b"not hdf5")
    with pytest.raises(DemoFileError, match="not a readable HDF5"):
        DemoFile(tmp_path / "junk.hdf5")
    with pytest.raises(DemoFileError, match="no such demo directory"):
        list_demo_files(tmp_path / "missing")
    (tmp_path / "empty").mkdir()
    with pytest.raises(DemoFileError, match="no .hdf5 demo files"):
        list_demo_files(tmp_path / "empty")
