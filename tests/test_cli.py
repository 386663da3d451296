"""`mindvla train` through the real CLI: bad inputs give one stderr line, a non-zero exit, no traceback,
and leave existing outputs untouched; every `--help` works."""

import os
import subprocess
import sys

import h5py
import numpy as np
import pytest
from conftest import make_demo

from mindvla.config import make_config
from mindvla.formats.hdf5 import DemoWriter
from mindvla.train import train
from mindvla_cli.__main__ import COMMANDS, build_parser, main

SETS = ["--preset", "test", "--set", "train.steps=2"]


def _cli(*args):
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONWARNINGS": "ignore"}
    return subprocess.Popen([sys.executable, "-m", "mindvla_cli", "train", *map(str, args)], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _snapshot(root):
    return {p: p.read_bytes() for p in root.rglob("*") if p.is_file()} if root.exists() else None


def _write(path, demo):
    with DemoWriter(path, language="put the bowl on the plate") as w:
        w.add(demo)


@pytest.fixture(scope="module")
def bad_inputs(tmp_path_factory, demo_dir, sup_dir):
    root = tmp_path_factory.mktemp("cli")
    rng = np.random.default_rng(0)
    (root / "nodata").mkdir()
    with h5py.File(root / "nodata" / "t.hdf5", "w") as f:
        f.create_group("demos")
    img = make_demo(rng, 6, 16)
    img.obs["agentview_rgb"] = img.obs["agentview_rgb"][..., 0]  # [T, H, W]
    _write(root / "img" / "t.hdf5", img)
    _write(root / "nan" / "t.hdf5", make_demo(rng, 6, 16, nan=True))
    run = root / "run"  # a finished run whose last checkpoint is then truncated
    train(make_config("test", "A0", ["train.steps=2", "train.checkpoint_every=1"]), demo_dir, run)
    done = root / "done"
    train(make_config("test", "A0", ["train.steps=2"]), demo_dir, done)
    weights = run / "checkpoints" / "step_2" / "model.safetensors"
    weights.write_bytes(weights.read_bytes()[:500])
    new = root / "new"
    cases = {  # name: (argv, words in the error line, run dir that must stay as it was)
        "missing demo dir": (["--demos", root / "nope", "--run-dir", new, "--variant", "A0", *SETS],
                             "no such demo directory", new),
        "HDF5 without data/": (["--demos", root / "nodata", "--run-dir", new, "--variant", "A0", *SETS],
                               "no 'data' group", new),
        "wrong image shape": (["--demos", root / "img", "--run-dir", new, "--variant", "A0", *SETS],
                              "obs/agentview_rgb must be [T=6, H, W, 3] uint8", new),
        "NaN actions": (["--demos", root / "nan", "--run-dir", new, "--variant", "A0", *SETS],
                        "actions has non-finite values", new),
        "unknown config key": (["--demos", demo_dir, "--run-dir", new, "--set", "model.n_layerz=3"],
                               "unknown config key 'model.n_layerz'", new),
        "L_tri without supervision": (["--demos", demo_dir, "--run-dir", new, "--variant", "A1", *SETS],
                                      "L_tri need a supervision directory", new),
        "truncated checkpoint": (["--demos", demo_dir, "--run-dir", run, "--resume"], "corrupt checkpoint", run),
        "existing run dir": (["--demos", demo_dir, "--run-dir", done, "--variant", "A0", *SETS],
                             "already exists", done),
        "resume, other config": (["--demos", demo_dir, "--run-dir", done, "--resume", "--variant", "A0", *SETS,
                                  "--set", "train.lr=0.1"], "config differs in 1 key(s): train.lr", done),
    }
    before = {name: _snapshot(c[2]) for name, c in cases.items()}
    # the six bad inputs run as real processes, side by side (each pays the torch import);
    # the rest go through the same dispatcher in this process
    procs = {name: _cli(*c[0]) for name, c in cases.items() if name in SUBPROCESS}
    results = {name: (p.wait(timeout=300), *p.communicate()) for name, p in procs.items()}
    return cases, before, results


SUBPROCESS = ("missing demo dir", "HDF5 without data/", "wrong image shape", "NaN actions", "unknown config key",
              "truncated checkpoint")


@pytest.mark.parametrize("name", ["missing demo dir", "HDF5 without data/", "wrong image shape", "NaN actions",
                                  "unknown config key", "L_tri without supervision", "truncated checkpoint",
                                  "existing run dir", "resume, other config"])
def test_bad_input_is_one_line(bad_inputs, name, capsys):
    cases, before, results = bad_inputs
    if name in results:
        rc, out, err = results[name]
    else:
        capsys.readouterr()
        rc = main(["train", *map(str, cases[name][0])])
        err = capsys.readouterr().err
    assert rc == 1, (rc, err)
    lines = err.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in err, err
    assert lines[0].startswith("mindvla train: error: ") and cases[name][1] in lines[0], lines[0]
    assert _snapshot(cases[name][2]) == before[name]  # nothing created, nothing overwritten


def test_usage_errors_exit_2():
    p = subprocess.run([sys.executable, "-m", "mindvla_cli", "train", "--variant", "A9"], capture_output=True,
                       text=True, timeout=120)
    assert p.returncode == 2 and len(p.stderr.strip().splitlines()) == 1 and "Traceback" not in p.stderr


def test_help_of_every_command(capsys):
    p = subprocess.run([sys.executable, "-m", "mindvla_cli", "--help"], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0 and all(name in p.stdout for name in COMMANDS)
    parser = build_parser()
    for name in COMMANDS:
        with pytest.raises(SystemExit) as e:
            parser.parse_args([name, "--help"])
        assert e.value.code == 0
        assert "usage: mindvla " + name in capsys.readouterr().out


def test_bench_help_names_what_the_library_runs():
    from mindvla.experiments import bench, libero
    from mindvla_cli import bench as cli

    assert cli.SCALE_NAMES == list(bench.SCALES)
    assert cli.LIBERO_STAGES == list(libero.STAGES) and cli.LIBERO_DEFAULT_STAGES == list(libero.DEFAULT_STAGES)


def test_the_command_loads_transformers_models_without_per_tensor_bars(tmp_path):
    code = ("import mindvla_cli.__main__; from transformers import GPT2Config, GPT2Model; "
            f"GPT2Model(GPT2Config(n_layer=1, n_embd=8, n_head=2)).save_pretrained({str(tmp_path)!r}); "
            f"GPT2Model.from_pretrained({str(tmp_path)!r})")
    env = {k: v for k, v in os.environ.items() if k != "HF_HUB_DISABLE_PROGRESS_BARS"}
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert p.returncode == 0, p.stderr
    assert "Loading weights" not in p.stderr and "Writing model shards" not in p.stderr


def test_supervise_choose_reads_its_range_or_says_why(tmp_path, capsys):
    assert main(["supervise", "choose", "--demos", str(tmp_path), "--range", "a:b"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--range 'a:b': expected START:STOP" in err[0]
    assert main(["supervise", "choose", "--demos", str(tmp_path)]) == 1  # an empty directory: one line
    assert "no .hdf5 demo files" in capsys.readouterr().err
