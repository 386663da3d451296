"""The one evaluation entry point: plan -> episodes -> tables, labelled, sharded parts merging into one folder."""

from __future__ import annotations

import json

import pytest

from mindvla.evaluation.protocols import build_plan
from mindvla.evaluation.runner import evaluate
from mindvla.policies import ExpertPolicy

pytestmark = pytest.mark.sim


def test_two_shards_write_one_labelled_folder_and_its_tables(tmp_path):
    plan = build_plan("metaworld_mt10", tasks=["drawer-close-v3"], rollouts_per_task=2, max_steps=120)
    out = tmp_path / "eval"
    first = evaluate(ExpertPolicy(), "metaworld_mt10", plan, out, part=(0, 2), protocol="dreamvla", label="expert",
                     workers=0, image_size=32, progress=False)
    assert len(first) == 1
    both = evaluate(ExpertPolicy(), "metaworld_mt10", plan, out, part=(1, 2), protocol="dreamvla", label="expert",
                    workers=0, image_size=32, progress=False)
    assert sorted(r["episode"] for r in both) == [0, 1]
    assert all(r["policy"] == "expert" and r["protocol"] == "metaworld" and r["success"] for r in both)
    summary = json.loads((out / "summary.json").read_text())
    assert summary["suites"]["metaworld_mt10"]["n"] == 2
    assert (out / "table.md").exists()
