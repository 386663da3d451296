"""Tables from ``episodes.jsonl`` only: success rates with n and Wilson 95% intervals.

Layouts
    libero     one row per run: Spatial, Object, Goal, Long, Avg (the seed's Table I)
    chains     one row per run: Task 1..5 (success of >= k consecutive subtasks), Avg. Len. (Table II)
    occlusion  one row per (run, task): normal vs each occluded fraction, and the drop (Table IV)
    tasks      one row per (run, suite, task) (per-task breakdown)

Each layout is written as CSV (csv module) and Markdown; ``summary.json`` holds every number (and the
held-out check of ``heldout.json``); ``eval_info.json`` holds the same episodes in lerobot's shape (see
``eval_info``). ``compare`` pairs two runs' episodes on identical plan entries and runs an exact McNemar
test.
"""

from __future__ import annotations

import csv
import io
import json
import statistics
from collections import defaultdict
from pathlib import Path
from typing import Any

from scipy import stats

from mindvla.errors import UsageError, UserError
from mindvla.evaluation.protocols import entry_key, entry_signature, task_names
from mindvla.evaluation.rollout import episode_files, read_episodes
from mindvla.runs import atomic_write_json, atomic_write_text
from mindvla.sims.suites import get_suite

Z95 = 1.959963984540054  # two-sided 95% normal quantile
LAYOUTS = ("libero", "chains", "occlusion", "tasks")
TABLE_I_SUITES = ("libero_spatial", "libero_object", "libero_goal", "libero_10")


class TableError(UserError):
    """Nothing to tabulate, or runs that cannot be compared."""


# ---------------------------------------------------------------- statistics


def wilson(k: int, n: int, z: float = Z95) -> tuple[float, float]:
    """Wilson score interval for k successes in n trials (``scipy.stats``); (0, 1) when n = 0."""
    if n == 0:
        return 0.0, 1.0
    conf = 2 * stats.norm.cdf(z) - 1
    ci = stats.binomtest(k, n).proportion_ci(confidence_level=conf, method="wilson")
    return max(0.0, float(ci.low)), min(1.0, float(ci.high))


def mcnemar_exact(b: int, c: int) -> float:
    """Two-sided exact McNemar p-value for b and c discordant pairs: a binomial test at 1/2 (``scipy.stats``)."""
    if b + c == 0:
        return 1.0
    return float(stats.binomtest(b, b + c, 0.5).pvalue)


def one_sample_t_p(values: list[float]) -> float:
    """Two-sided p of a one-sample t test of mean 0 (``scipy.stats``; n - 1 df); nan below two values."""
    if len(values) < 2:
        return float("nan")
    if max(values) == min(values):  # no spread: scipy gives nan
        return 1.0 if values[0] == 0 else 0.0
    return float(stats.ttest_1samp(values, 0.0).pvalue)


def rate(k: int, n: int) -> dict[str, Any]:
    lo, hi = wilson(k, n)
    return {"k": k, "n": n, "rate": k / n if n else None, "ci95": [lo, hi]}


# ---------------------------------------------------------------- loading


def find_episode_dirs(path: str | Path) -> list[Path]:
    """Folders holding episodes files under ``path``: itself, or ``path/eval/*`` for a run dir."""

    p = Path(path)
    if p.is_file():
        return [p]
    if not p.exists():
        raise TableError(f"{p}: no such run or evaluation folder")
    if episode_files(p):
        return [p]
    found = sorted({f.parent for pat in ("eval/*/episodes*.jsonl", "*/episodes*.jsonl") for f in p.glob(pat)})
    if not found:
        raise TableError(f"{p}: holds no episodes.jsonl (nor eval/<suite>/episodes.jsonl)")
    return found


def load_records(path: str | Path) -> list[dict[str, Any]]:
    """Every finished episode under a run dir, evaluation folder or episodes file."""

    out = []
    for d in find_episode_dirs(path):
        out.extend(read_episodes(d))
    return out


def run_label(path: str | Path) -> str:
    p = Path(path).resolve()
    if p.is_file():
        p = p.parent
    if p.parent.name == "eval":  # RUN/eval/<suite>
        return p.parent.parent.name
    return p.name


# ---------------------------------------------------------------- summaries


def _is_occluded(r: dict[str, Any]) -> bool:
    return r.get("occlusion") is not None


def summarize(records: list[dict[str, Any]]) -> dict[str, Any]:
    """Per suite (and occlusion level): overall, per task and (chains) consecutive-subtask rates."""
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        name = r["suite"] + (f"@occlusion={r['occlusion']}" if _is_occluded(r) else "")
        groups[name].append(r)
    suites = {}
    for name, rs in sorted(groups.items()):
        s: dict[str, Any] = {"suite": rs[0]["suite"], "occlusion": rs[0].get("occlusion"),
                             **rate(sum(bool(r["success"]) for r in rs), len(rs))}
        if get_suite(rs[0]["suite"]).chained:
            comp = [int(r.get("completed", 0)) for r in rs]
            s["consecutive"] = {str(k): rate(sum(c >= k for c in comp), len(rs)) for k in range(1, 6)}
            s["avg_len"] = sum(comp) / len(rs)
            counts: dict[str, dict[str, int]] = defaultdict(lambda: {"attempted": 0, "succeeded": 0})
            for r in rs:
                for i, t in enumerate(r["subtasks"][: int(r.get("completed", 0)) + 1]):
                    counts[t]["attempted"] += 1
                    counts[t]["succeeded"] += int(i < int(r.get("completed", 0)))
            s["subtasks"] = {t: {**c, **rate(c["succeeded"], c["attempted"])} for t, c in sorted(counts.items())}
        else:
            by_task: dict[str, list[bool]] = defaultdict(list)
            for r in rs:
                by_task[r["task"]].append(bool(r["success"]))
            s["tasks"] = {t: rate(sum(v), len(v)) for t, v in by_task.items()}
        contact = sum(bool(r.get("contact")) for r in rs)
        if _is_occluded(rs[0]):
            occ = [r["occluded_fraction"] for r in rs if r.get("occluded_fraction") is not None]
            s["occluder_passes"] = contact  # episodes in which the arm passed through the visual-only occluder
            s["mean_occluded_fraction"] = sum(occ) / len(occ) if occ else None
        suites[name] = s
    return {"suites": suites, "episodes": len(records),
            "checkpoint_hashes": sorted({str(r.get("checkpoint_hash")) for r in records}),
            "plan_hashes": sorted({str(r.get("plan_hash")) for r in records})}


# ---------------------------------------------------------------- layouts


def _pct(x: dict[str, Any] | None) -> str:
    if not x or not x["n"]:
        return "—"
    lo, hi = x["ci95"]
    return f"{100 * x['rate']:.1f} [{100 * lo:.1f}, {100 * hi:.1f}] (n={x['n']})"


def _csv_cells(prefix: str, x: dict[str, Any] | None) -> dict[str, Any]:
    if not x or not x["n"]:
        return {f"{prefix}": "", f"{prefix}_lo": "", f"{prefix}_hi": "", f"{prefix}_n": 0}
    return {prefix: round(x["rate"], 6), f"{prefix}_lo": round(x["ci95"][0], 6),
            f"{prefix}_hi": round(x["ci95"][1], 6), f"{prefix}_n": x["n"]}


Table = tuple[list[dict[str, Any]], list[list[str]], list[str]]  # (csv rows, markdown rows, md header)


def layout_libero(runs: list[tuple[str, dict[str, Any]]]) -> Table:
    header = ["Run", *(get_suite(s).label for s in TABLE_I_SUITES), "Avg"]
    csv_rows, md = [], []
    for label, summ in runs:
        suites = {s["suite"]: s for s in summ["suites"].values() if s["occlusion"] is None}
        cells, row = [label], {"run": label}
        present = [suites[s] for s in TABLE_I_SUITES if s in suites]
        for s in TABLE_I_SUITES:
            cells.append(_pct(suites.get(s)))
            row.update(_csv_cells(get_suite(s).label.lower(), suites.get(s)))
        # Avg = mean of the suite rates (as in Table I); its interval pools the episodes.
        avg = None
        if present:
            avg = rate(sum(p["k"] for p in present), sum(p["n"] for p in present))
            avg["rate"] = sum(p["rate"] for p in present) / len(present)
        cells.append(_pct(avg) + ("" if len(present) == len(TABLE_I_SUITES) or not present else " *"))
        row.update(_csv_cells("avg", avg))
        row["avg_suites"] = len(present)
        csv_rows.append(row)
        md.append(cells)
    return csv_rows, md, header


def layout_chains(runs: list[tuple[str, dict[str, Any]]]) -> Table:
    header = ["Run", *(f"Task {k}" for k in range(1, 6)), "Avg. Len.", "n"]
    csv_rows, md = [], []
    for label, summ in runs:
        for s in summ["suites"].values():
            if not get_suite(s["suite"]).chained:
                continue
            name = label + (f" (occlusion {s['occlusion']})" if s["occlusion"] is not None else "")
            cons = s["consecutive"]
            md.append([name, *(f"{100 * cons[str(k)]['rate']:.1f} [{100 * cons[str(k)]['ci95'][0]:.1f}, "
                               f"{100 * cons[str(k)]['ci95'][1]:.1f}]" for k in range(1, 6)),
                       f"{s['avg_len']:.2f}", str(s["n"])])
            row: dict[str, Any] = {"run": name}
            for k in range(1, 6):
                row.update(_csv_cells(f"task{k}", cons[str(k)]))
            row["avg_len"] = round(s["avg_len"], 6)
            csv_rows.append(row)
    return csv_rows, md, header


def layout_occlusion(runs: list[tuple[str, dict[str, Any]]]) -> Table:
    levels = sorted({s["occlusion"] for _, summ in runs for s in summ["suites"].values()
                     if s["occlusion"] is not None})
    header = ["Run", "Suite", "Task", "Normal", *(f"Occluded {f}" for f in levels),
              *(f"Drop {f} (pts)" for f in levels)]
    csv_rows, md = [], []
    for label, summ in runs:
        by_suite: dict[str, dict[Any, dict[str, Any]]] = defaultdict(dict)
        for s in summ["suites"].values():
            if "tasks" in s:
                by_suite[s["suite"]][s["occlusion"]] = s["tasks"]
        for suite, lv in sorted(by_suite.items()):
            tasks = sorted({t for v in lv.values() for t in v})
            for t in tasks:
                normal = lv.get(None, {}).get(t)
                occl = [lv.get(f, {}).get(t) for f in levels]
                drops = [f"{100 * (normal['rate'] - o['rate']):.1f}" if normal and o else "—" for o in occl]
                md.append([label, suite, t, _pct(normal), *(_pct(o) for o in occl), *drops])
                row = {"run": label, "suite": suite, "task": t, **_csv_cells("normal", normal)}
                for f, o in zip(levels, occl):
                    row.update(_csv_cells(f"occluded_{f}", o))
                csv_rows.append(row)
    return csv_rows, md, header


def layout_tasks(runs: list[tuple[str, dict[str, Any]]]) -> Table:
    header = ["Run", "Suite", "Occlusion", "Task", "Success"]
    csv_rows, md = [], []
    for label, summ in runs:
        for s in summ["suites"].values():
            occl = "" if s["occlusion"] is None else str(s["occlusion"])
            items = s.get("tasks") or s.get("subtasks") or {}
            for t, x in items.items():
                md.append([label, s["suite"], occl, t, _pct(x)])
                csv_rows.append({"run": label, "suite": s["suite"], "occlusion": occl, "task": t,
                                 **_csv_cells("success", x)})
            md.append([label, s["suite"], occl, "**all**", _pct(s)])
            csv_rows.append({"run": label, "suite": s["suite"], "occlusion": occl, "task": "all",
                             **_csv_cells("success", s)})
    return csv_rows, md, header


def failure_table(runs: list[tuple[str, list[dict[str, Any]]]]) -> Table | None:
    """Where each run's failed episodes stopped, per task, from the records' ``progress`` (metaworld: how many
    grasped the object at some step, the median closest and final distance of the object from its goal); None when
    no record carries progress (LIBERO, or episodes from before it was recorded)."""
    header = ["Run", "Task", "failed", "grasped at some step", "closest to goal, cm (median)",
              "final distance, cm (median)"]
    csv_rows, md = [], []
    for label, recs in runs:
        fails = [r for r in recs if not r["success"] and "progress" in r]
        for t in list(dict.fromkeys(r["task"] for r in recs if "progress" in r)):
            f = [r["progress"] for r in fails if r["task"] == t]
            grasped = sum(p["max_grasp_success"] >= 1.0 for p in f)
            near = _median_cm([p["min_obj_to_target"] for p in f])
            final = _median_cm([p["final_obj_to_target"] for p in f])
            csv_rows.append({"run": label, "task": t, "failed": len(f), "grasped": grasped,
                             "median_min_obj_to_target_cm": near, "median_final_obj_to_target_cm": final})
            md.append([label, t, str(len(f)), f"{grasped}/{len(f)}" if f else "", near, final])
    return (csv_rows, md, header) if csv_rows else None


def _median_cm(metres: list[float]) -> str:
    return f"{100 * statistics.median(metres):.1f}" if metres else ""


LAYOUT_FUNCS = {"libero": layout_libero, "chains": layout_chains, "occlusion": layout_occlusion,
                "tasks": layout_tasks}


def default_layout(summaries: list[dict[str, Any]]) -> str:
    suites = {s["suite"] for summ in summaries for s in summ["suites"].values()}
    occluded = any(s["occlusion"] is not None for summ in summaries for s in summ["suites"].values())
    if suites and all(get_suite(x).chained for x in suites):
        return "chains"
    if occluded:
        return "occlusion"
    if suites & set(TABLE_I_SUITES) and len(suites) > 1:
        return "libero"
    return "tasks"


def render(table: Table) -> tuple[str, str]:
    """(CSV text, Markdown text) of a table."""
    csv_rows, md, header = table
    buf = io.StringIO()
    if csv_rows:
        fields = list(dict.fromkeys(k for r in csv_rows for k in r))
        w = csv.DictWriter(buf, fields, lineterminator="\n")
        w.writeheader()
        w.writerows(csv_rows)
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in md]
    return buf.getvalue(), "\n".join(lines) + "\n"


def build_tables(paths: list[str | Path], layout: str | None = None) -> tuple[str, str, list[dict[str, Any]]]:
    """(CSV, Markdown, summaries) for run dirs / evaluation folders ``paths`` in ``layout``."""
    if layout is not None and layout not in LAYOUTS:
        raise UsageError(f"unknown layout {layout!r}; valid: {', '.join(LAYOUTS)}")
    runs = []
    for p in paths:
        recs = load_records(p)
        if not recs:
            raise TableError(f"{p}: no finished episodes")
        runs.append((run_label(p), summarize(recs)))
    layout = layout or default_layout([s for _, s in runs])
    csv_text, md = render(LAYOUT_FUNCS[layout](runs))
    return csv_text, md, [s for _, s in runs]


def write_tables(out_dir: str | Path, records: list[dict[str, Any]], layout: str | None = None) -> dict[str, Any]:
    """``summary.json``, ``table.csv`` and ``table.md`` (plus ``tasks.csv/md``) of one evaluation folder."""

    out_dir = Path(out_dir)
    summ = summarize(records)
    label = run_label(out_dir)
    layout = layout or default_layout([summ])
    csv_text, md = render(LAYOUT_FUNCS[layout]([(label, summ)]))
    held = out_dir / "heldout.json"
    extra = {"held_out": json.loads(held.read_text())} if held.exists() else {}
    atomic_write_json(out_dir / "summary.json", {**summ, "layout": layout, **extra})
    timing = out_dir / "eval_time.json"
    eval_s = json.loads(timing.read_text()).get("eval_s") if timing.exists() else None
    atomic_write_json(out_dir / "eval_info.json", eval_info(records, eval_s))
    atomic_write_text(out_dir / "table.csv", csv_text)
    atomic_write_text(out_dir / "table.md", md)
    if layout != "tasks":
        t_csv, t_md = render(layout_tasks([(label, summ)]))
        atomic_write_text(out_dir / "tasks.csv", t_csv)
        atomic_write_text(out_dir / "tasks.md", t_md)
    return summ


def eval_info(records: list[dict[str, Any]], eval_s: float | None = None) -> dict[str, Any]:
    """The episodes in lerobot's ``eval_info.json`` shape.

    Mapping: one episode (a chain counts as one) = one lerobot episode; ``sum_reward`` = ``max_reward`` =
    1.0 for a success, else 0.0 (our suites have a sparse success reward); ``episode_ix`` = plan order;
    ``seed`` = the plan entry's seed; ``task_group`` = suite, ``task_id`` = the task's index in the suite
    (chains: 0); ``pc_success`` in percent, with its Wilson 95% interval as ``pc_success_ci95``;
    ``eval_s`` = wall seconds the evaluation invocations spent (null when unknown); videos are not listed.
    """

    def agg(rs: list[dict[str, Any]]) -> dict[str, Any]:
        k, n = sum(bool(r["success"]) for r in rs), len(rs)
        lo, hi = wilson(k, n)
        return {"avg_sum_reward": k / n if n else None, "avg_max_reward": k / n if n else None,
                "pc_success": 100 * k / n if n else None, "pc_success_ci95": [100 * lo, 100 * hi],
                "n_episodes": n, "video_paths": []}

    per_episode = [{"episode_ix": i, "sum_reward": float(bool(r["success"])), "max_reward": float(bool(r["success"])),
                    "success": bool(r["success"]), "seed": r.get("seed"), "key": entry_key(r)}
                   for i, r in enumerate(records)]
    tasks: dict[tuple[str, str], list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        tasks[(r["suite"], r.get("task", "chains"))].append(r)
    per_task = []
    for (suite, task), rs in tasks.items():
        try:
            task_id = task_names(suite).index(task) if not get_suite(suite).chained else 0
        except (ValueError, UserError):
            task_id = None
        per_task.append({"task_group": suite, "task_id": task_id, "task": task,
                         "metrics": {"sum_rewards": [float(bool(r["success"])) for r in rs],
                                     "max_rewards": [float(bool(r["success"])) for r in rs],
                                     "successes": [bool(r["success"]) for r in rs], "video_paths": []}})
    groups: dict[str, list[dict[str, Any]]] = defaultdict(list)
    for r in records:
        groups[r["suite"]].append(r)
    overall = agg(records)
    overall["eval_s"] = eval_s
    overall["eval_ep_s"] = eval_s / len(records) if eval_s is not None and records else None
    return {"per_episode": per_episode, "per_task": per_task,
            "per_group": {g: agg(rs) for g, rs in groups.items()}, "overall": overall}


# ---------------------------------------------------------------- paired comparison


def compare(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> dict[str, Any]:
    """Exact McNemar test on the episodes two runs share (same key and identical plan entry)."""
    bi = {entry_key(r): r for r in b}
    pairs = [(r, bi[entry_key(r)]) for r in a
             if entry_key(r) in bi and entry_signature(r) == entry_signature(bi[entry_key(r)])]
    if not pairs:
        raise TableError("the two runs share no identical plan entries (same suite, task, episode, seed)")
    n10 = sum(bool(x["success"]) and not bool(y["success"]) for x, y in pairs)
    n01 = sum(not bool(x["success"]) and bool(y["success"]) for x, y in pairs)
    return {"pairs": len(pairs), "a": rate(sum(bool(x["success"]) for x, _ in pairs), len(pairs)),
            "b": rate(sum(bool(y["success"]) for _, y in pairs), len(pairs)),
            "a_only": n10, "b_only": n01, "p_value": mcnemar_exact(n10, n01)}


def compare_text(label_a: str, label_b: str, res: dict[str, Any]) -> str:
    return (f"{label_a}: {_pct(res['a'])}\n{label_b}: {_pct(res['b'])}\n"
            f"paired on {res['pairs']} identical plan entries: {res['a_only']} only {label_a} succeeded, "
            f"{res['b_only']} only {label_b}; exact McNemar p = {res['p_value']:.4g}\n")


def dump_json(obj: Any) -> str:
    return json.dumps(obj, indent=2) + "\n"
