"""The expert table: success of the scripted LIBERO experts per task, committed as results/experts_libero.md."""

from __future__ import annotations

import argparse
import time
from typing import Any

import numpy as np

from mindvla.sims.experts.libero import LiberoExpert


def run_episode(env: Any, expert: LiberoExpert, init_state: int, seed: int,
                max_steps: int | None = None, record: list | None = None) -> tuple[bool, int]:
    """One expert episode; returns (success, steps). ``record`` collects (obs, action) if given."""
    obs = env.reset(init_state, seed=seed)
    expert.reset(obs, seed=seed)
    cap = max_steps or env.max_steps
    for t in range(cap):
        a = expert.act(obs)
        if record is not None:
            record.append((obs, a))
        obs, _, ok, _ = env.step(a)
        if ok:
            # a few steps more so the state is stable, then stop
            return True, t + 1
        if expert.failed:
            return bool(env.success()), t + 1
    return bool(env.success()), cap


def expert_table(suite: str, tasks: list[int] | None = None, attempts: int = 10, seed: int = 0,
                 out: str | None = None, command: str = "") -> list[dict[str, Any]]:
    """Success of the scripted expert per task (cameras off, init states 0..attempts-1)."""
    from tqdm import tqdm

    from mindvla.sims.libero import LiberoEnv, task_names

    names = task_names(suite)
    rows = []
    for i in tqdm(tasks if tasks is not None else range(len(names)), desc=suite, disable=None):
        t0 = time.time()
        env = LiberoEnv(suite, i, cameras=False)
        ex = LiberoExpert(env, seed=seed)
        succ, lens, stages = 0, [], []
        for k in range(attempts):
            ok, n = run_episode(env, ex, k, seed + 1000 * i + k)
            succ += ok
            if ok:
                lens.append(n)
            else:
                stages.append(ex.stage)
        env.close()
        rows.append(dict(suite=suite, task=i, name=names[i], attempts=attempts, successes=succ,
                         rate=succ / attempts, mean_len=float(np.mean(lens)) if lens else float("nan"),
                         seconds=time.time() - t0, fail_stage=max(set(stages), key=stages.count) if stages else ""))
        if out:
            write_table(rows, out, command)
    return rows


def write_table(rows: list[dict[str, Any]], path: str, command: str = "") -> None:
    from mindvla.runs import atomic_path

    lines = ["# Scripted LIBERO experts: success per task", "",
             "Cameras off; init states 0..N-1 of the benchmark; cap 600 steps.", ""]
    if command:
        lines += [f"Produced by: `{command}`", ""]
    lines += ["| suite | task | name | attempts | successes | rate | mean length | most common failing stage |",
              "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        ml = "-" if np.isnan(r["mean_len"]) else f"{r['mean_len']:.0f}"
        lines.append(f"| {r['suite']} | {r['task']} | {r['name']} | {r['attempts']} | {r['successes']} | "
                     f"{r['rate']:.2f} | {ml} | {r['fail_stage']} |")
    tot_a = sum(r["attempts"] for r in rows)
    tot_s = sum(r["successes"] for r in rows)
    lines += ["", f"Total: {tot_s}/{tot_a} = {tot_s / max(tot_a, 1):.2f}", ""]
    with atomic_path(path) as tmp:
        with open(tmp, "w") as f:
            f.write("\n".join(lines))


def main(argv: list[str] | None = None) -> int:
    import sys

    p = argparse.ArgumentParser(prog="python -m mindvla.sims.experts",
                                description="Success of the scripted LIBERO experts per task (cameras off).")
    p.add_argument("--suite", default="libero_object")
    p.add_argument("--tasks", default="all", help="all or comma-separated indices")
    p.add_argument("--attempts", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", default=None, help="Markdown table path")
    a = p.parse_args(argv)
    tasks = None if a.tasks == "all" else [int(x) for x in a.tasks.split(",")]
    rows = expert_table(a.suite, tasks, a.attempts, a.seed, a.out,
                        command="python -m mindvla.sims.experts " + " ".join(argv or sys.argv[1:]))
    for r in rows:
        print(f"{r['suite']} {r['task']:2d} {r['successes']}/{r['attempts']} len {r['mean_len']:.0f} "
              f"{r['seconds']:.0f}s {r['name']} [{r['fail_stage']}]")
    return 0
