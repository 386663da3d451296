"""The evaluation harness on real metaworld episodes: expert through the policy API, workers, resume
(truncated file; a killed process resumed with spawned workers), torchrun merge, replay baseline,
dimension check."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from mindvla.evaluation import protocols as P
from mindvla.evaluation.rollout import EvalError, read_episodes, run_plan
from mindvla.evaluation.tables import summarize
from mindvla.policies import ExpertPolicy, ReplayPolicy
from mindvla.runs import git_sha
from mindvla.sims import chains as G

pytestmark = pytest.mark.sim

SUITE = "metaworld_mt10"
TASKS = ["drawer-close-v3", "button-press-topdown-v3"]  # short expert episodes (~50-90 steps)
CLI = [sys.executable, "-m", "mindvla_cli", "eval", "--policy", "expert", "--suite", SUITE, "--tasks", *TASKS,
       "--rollouts-per-task", "2", "--workers", "0", "--no-progress"]


def _plan(n: int = 2) -> list[dict]:
    return P.build_plan(SUITE, tasks=TASKS, rollouts_per_task=n)


def _outcome(records: list[dict]) -> list[tuple]:
    return sorted((r["key"], r["success"], r["steps"], r["seed"]) for r in records)


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """Four expert episodes run through the harness in this process."""
    out = tmp_path_factory.mktemp("ref") / SUITE
    plan = _plan()
    run_plan(ExpertPolicy(), SUITE, plan, out, plan_hash=P.plan_hash(plan), workers=0, progress=False)
    return out


def test_expert_through_policy_api_succeeds(reference: Path) -> None:
    recs = read_episodes(reference)
    assert len(recs) == 4 and all(r["success"] for r in recs)
    assert all(0 < r["steps"] < 500 and r["checkpoint_hash"] == "expert" for r in recs)
    assert [r["key"] for r in recs] == [P.entry_key(e) for e in _plan()]  # plan order
    assert {r["plan_hash"] for r in recs} == {P.plan_hash(_plan())}
    assert {r["git_sha"] for r in recs} == {git_sha()}  # the evaluating code
    import torch

    assert {r["torch_threads"] for r in recs} == {torch.get_num_threads()}  # what a policy's numerics depend on


class _Counting(ExpertPolicy):
    def __init__(self) -> None:
        self.resets = 0

    def reset_env(self, i: int, seed: int | None = None) -> None:
        self.resets += 1


def test_resume_after_truncated_file(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / SUITE
    shutil.copytree(reference, out)
    lines = (reference / "episodes.jsonl").read_text().splitlines(keepends=True)
    (out / "episodes.jsonl").write_text(lines[0] + lines[1][:40])  # one done, one half-written
    policy, plan = _Counting(), _plan()
    run_plan(policy, SUITE, plan, out, plan_hash=P.plan_hash(plan), workers=0, progress=False)
    assert policy.resets == 3  # only the three unfinished episodes ran
    assert (out / "episodes.jsonl").read_bytes() == (reference / "episodes.jsonl").read_bytes()
    # nothing left to do: a third run starts no episode
    again = _Counting()
    run_plan(again, SUITE, plan, out, plan_hash=P.plan_hash(plan), workers=0, progress=False)
    assert again.resets == 0


def test_resume_refuses_other_checkpoint(reference: Path, tmp_path: Path) -> None:
    shutil.copytree(reference, tmp_path / "e")
    other = ExpertPolicy()
    other.checkpoint_hash = "something-else"
    with pytest.raises(EvalError, match="different plan entry or checkpoint"):
        run_plan(other, SUITE, _plan(), tmp_path / "e", plan_hash="x", workers=0, progress=False)


def test_killed_cli_run_resumes_to_same_table(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / SUITE
    cmd = [*CLI, "--out", str(out)]
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    log = out / "episodes.jsonl"
    deadline = time.time() + 120
    while time.time() < deadline and proc.poll() is None:
        if log.exists() and log.read_text().count("\n") >= 1:
            break
        time.sleep(0.05)
    killed = proc.poll() is None
    if killed:
        os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    n_before = len(read_episodes(out))
    assert 1 <= n_before <= 4
    # resume with two spawned simulator workers: same episodes, same table
    done = subprocess.run([*cmd, "--workers", "2"], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr
    recs = read_episodes(out)
    assert _outcome(recs) == _outcome(read_episodes(reference))
    assert len(recs) == 4 and len((out / "episodes.jsonl").read_text().splitlines()) == 4
    assert summarize(recs)["suites"] == summarize(read_episodes(reference))["suites"]
    assert (out / "table.md").exists() and (out / "summary.json").exists()


def test_torchrun_two_ranks_merge_equals_one_process(reference: Path, tmp_path: Path) -> None:
    out = tmp_path / SUITE
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
           "-m", "mindvla_cli", *CLI[3:], "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    assert sorted(p.name for p in out.glob("episodes*.jsonl")) == ["episodes.jsonl"]  # rank parts merged
    recs = read_episodes(out)
    assert [r["key"] for r in recs] == [r["key"] for r in read_episodes(reference)]
    assert _outcome(recs) == _outcome(read_episodes(reference))
    summ = json.loads((out / "summary.json").read_text())
    assert summ["suites"] == json.loads(json.dumps(summarize(read_episodes(reference))["suites"]))


def test_replay_of_a_recorded_demo_succeeds(tmp_path: Path) -> None:
    from mindvla.formats.hdf5 import Demo, DemoWriter
    from mindvla.sims import make_env, make_expert

    entry = _plan(1)[0]
    env = make_env(SUITE, entry["task"], cameras=False)
    obs = env.reset(entry["init_state"], entry["seed"])
    expert = make_expert(env)
    expert.reset(obs)
    actions = []
    for _ in range(200):
        a = expert.act(obs)
        actions.append(a)
        obs, _, ok, _ = env.step(a)
        if ok:
            break
    env.close()
    assert ok
    T = len(actions)
    with DemoWriter(tmp_path / f"{entry['task']}.hdf5", language=env.language) as w:
        w.add(Demo("demo_0", np.stack(actions), {"state": np.zeros((T, 4), np.float32)}))
    policy = ReplayPolicy(tmp_path)
    assert policy.action_dim == 4 and policy.checkpoint_hash.startswith("replay-")
    recs = run_plan(policy, SUITE, [entry], tmp_path / "out", plan_hash="h", workers=0, progress=False)
    assert recs[0]["success"] and recs[0]["steps"] == T


def test_dimension_mismatch_is_one_line(tmp_path: Path) -> None:
    class Libero7(ExpertPolicy):
        action_dim, state_dim, checkpoint_hash = 7, 8, "abc123"

    with pytest.raises(EvalError) as e:
        run_plan(Libero7(), SUITE, _plan(1)[:1], tmp_path, plan_hash="h", workers=0, progress=False)
    msg = str(e.value)
    assert "\n" not in msg and "abc123" in msg
    assert "action_dim 7" in msg and "action_dim 4" in msg and "state_dim 8" in msg and "state_dim 4" in msg


class _ScriptedLiberoGoal:
    """The real LIBERO-Goal scene; after policy step 2 it turns the stove on, after step 4 it opens the
    middle drawer (joint positions set directly), so chain 0's first two subtasks succeed on cue."""

    def __init__(self, suite: str, task: str, **kw: object) -> None:
        from mindvla.sims import make_env

        self.env = make_env(suite, task, **{**kw, "cameras": False})
        self.n = 0

    def __getattr__(self, name: str) -> object:
        return getattr(self.env, name)

    def close(self) -> None:  # the test closes the env itself after more checks
        pass

    def reset(self, init_state: int = 0, seed: int = 0) -> dict:
        self.n = 0
        return self.env.reset(init_state, seed)

    def _set_joint(self, name: str, value: float) -> None:
        sim = self.env.sim
        sim.data.qpos[sim.model.get_joint_qpos_addr(name)] = value
        sim.forward()

    def step(self, action: np.ndarray) -> tuple:
        out = self.env.step(action)
        self.n += 1
        wait = P.protocol_for("chains").wait_steps
        if self.n == wait + 2:
            self._set_joint("flat_stove_1_button", 1.0)
        if self.n == wait + 4:
            self._set_joint("wooden_cabinet_1_middle_level", -0.15)
        return out


class _Zero(ExpertPolicy):
    needs_expert = False
    action_dim, checkpoint_hash = 7, "zero"

    def __init__(self) -> None:
        self.languages: list[str] = []
        self.resets = 0

    def reset_env(self, i: int, seed: int | None = None) -> None:
        self.resets += 1

    def act(self, obs_batch: list[dict]) -> np.ndarray:
        self.languages.append(obs_batch[0]["language"])
        a = np.zeros((len(obs_batch), 7), np.float32)
        a[:, -1] = -1.0
        return a


def test_chain_progress_in_the_libero_goal_scene(tmp_path: Path) -> None:
    from mindvla.sims.libero import task_language

    plan = P.build_plan("chains", chains=1)
    entry = {**plan[0], "max_steps": 3}
    assert entry["subtasks"][:2] == ["turn_on_the_stove", "open_the_middle_drawer_of_the_cabinet"]
    policy = _Zero()
    made: list[_ScriptedLiberoGoal] = []

    def factory(*a: object, **kw: object) -> _ScriptedLiberoGoal:
        made.append(_ScriptedLiberoGoal(*a, **kw))  # type: ignore[arg-type]
        return made[-1]

    rec = run_plan(policy, "chains", [entry], tmp_path, plan_hash="h", workers=0, progress=False,
                   env_factory=factory)[0]
    assert (rec["completed"], rec["subtask_steps"], rec["success"], rec["steps"]) == (2, [2, 2], False, 7)
    assert "progress" not in rec  # LIBERO names no step info to fold (``SimEnv.progress_info``)
    langs = [task_language("libero_goal", t) for t in entry["subtasks"][:3]]
    assert policy.languages == [langs[0]] * 2 + [langs[1]] * 2 + [langs[2]] * 3
    assert policy.resets == 3  # episode start + two subtask switches
    # in every LIBERO-Goal init state each predicate the task graph tests has its symbolic start value,
    # and no subtask's goal holds yet
    env = made[0].env
    preds = {pred for t in G.CHAIN_TASKS.values() for _, pred in t.pre}
    for s in range(P.N_INIT_STATES):
        env.reset(s, 0)
        assert {p: env.eval_predicate(list(p)) for p in preds} == {p: p in G.CHAIN_INIT for p in preds}
        assert not any(env.check_predicates(G.goal_of(t)) for t in G.CHAIN_TASKS)
    env.close()


def test_validation_chains_start_from_fresh_placements(tmp_path: Path) -> None:
    """A validation chain runs from fresh validation placement <chain> of the chains' scene: no official init
    state, the symbolic start state holds there as in the official ones, and the episode runs and records."""
    plan = P.build_plan("chains", chains=2, init_stream="validation")
    entry = {**plan[1], "max_steps": 2}
    made: list[_ScriptedLiberoGoal] = []

    def factory(*a: object, **kw: object) -> _ScriptedLiberoGoal:
        made.append(_ScriptedLiberoGoal(*a, **kw))  # type: ignore[arg-type]
        return made[-1]

    rec = run_plan(_Zero(), "chains", [entry], tmp_path, plan_hash="h", workers=0, progress=False,
                   env_factory=factory)[0]
    assert (rec["key"], rec["completed"], rec["steps"]) == ("chains/1", 0, 2)
    env = made[0].env
    official = np.stack([env.reset(s, 0) is not None and env.fingerprint() for s in range(P.N_INIT_STATES)])
    preds = {pred for t in G.CHAIN_TASKS.values() for _, pred in t.pre}
    for k in range(6):
        env.reset_fresh(k, P.VALIDATION_STREAM, 0)
        assert np.abs(official - env.fingerprint()).max(axis=1).min() > 1e-3  # not an official init state
        assert {p: env.eval_predicate(list(p)) for p in preds} == {p: p in G.CHAIN_INIT for p in preds}
        assert not any(env.check_predicates(G.goal_of(t)) for t in G.CHAIN_TASKS)
    env.close()


def test_replay_never_replays_the_demo_of_the_episodes_own_init_state(tmp_path: Path) -> None:
    from mindvla.formats.hdf5 import Demo, DemoWriter

    with DemoWriter(tmp_path / "t.hdf5", language="x") as w:
        for i, s in enumerate((0, 1, 2)):
            w.add(Demo(f"demo_{i}", np.full((3, 4), float(s), np.float32), {"state": np.zeros((3, 4), np.float32)},
                       attrs={"init_state": s}))
    policy = ReplayPolicy(tmp_path / "t.hdf5")
    for episode in range(6):
        for init_state in (0, 1, 2):
            a = policy.demo_for("t", episode, init_state)
            assert a[0, 0] != init_state  # another init state's demo
    # episodes on one init state cycle through the other demos
    assert {float(policy.demo_for("t", e, 1)[0, 0]) for e in range(4)} == {0.0, 2.0}
    # an init state no demo was recorded on may replay any demo
    assert {float(policy.demo_for("t", e, 7)[0, 0]) for e in range(3)} == {0.0, 1.0, 2.0}


def test_libero_envs_are_drawn_as_the_training_demos_were(tmp_path: Path) -> None:
    """The run's training demos say which meshes were drawn and whether collision geoms showed: the
    evaluation env is built the same way (an older LIBERO run: full meshes, collision geoms)."""

    class Built(Exception):
        pass

    seen: dict = {}

    def factory(suite: str, task: str, **kw: object) -> None:
        seen.update(kw)
        raise Built

    run = tmp_path / "run"
    run.mkdir()
    (run / "meta.json").write_text(json.dumps({"render": {"image_size": 32, "meshes": "full",
                                                          "collision_geoms": True}}))
    policy = _Zero()
    policy.needs_images, policy.run_dir = True, run  # type: ignore[attr-defined]
    entry = {**P.build_plan("libero_goal", rollouts_per_task=1)[0], "max_steps": 2}
    with pytest.raises(Built):
        run_plan(policy, "libero_goal", [entry], tmp_path / "eval", plan_hash="h", workers=0, progress=False,
                 env_factory=factory)
    assert (seen["image_size"], seen["meshes"], seen["collision_geoms"]) == (32, "full", True)


def test_a_slot_keeps_its_two_most_recently_used_envs_and_closes_the_rest() -> None:
    from mindvla.evaluation.rollout import EpisodeRunner

    built, closed = [], []

    class Env:
        def __init__(self, task: str):
            self.task = task

        def close(self) -> None:
            closed.append(self.task)

    def factory(suite: str, task: str, **kw: object) -> Env:
        built.append(task)
        return Env(task)

    runner = EpisodeRunner("metaworld_mt10", cameras=False, env_factory=factory)
    for task in ("reach-v3", "push-v3", "reach-v3", "pick-place-v3", "push-v3", "push-v3"):
        assert runner._env_for({"task": task}).task == task
    assert built == ["reach-v3", "push-v3", "pick-place-v3", "push-v3"]  # a kept env is reused
    assert closed == ["push-v3", "reach-v3"]  # least recently used first; never more than two alive
    runner.close()
    assert sorted(closed[2:]) == ["pick-place-v3", "push-v3"]


class _StillArm(ExpertPolicy):
    """Never moves: the metaworld arm stays where the episode starts it."""

    needs_expert = False
    action_dim, checkpoint_hash = 4, "still"

    def act(self, obs_batch: list[dict]) -> np.ndarray:
        return np.zeros((len(obs_batch), 4), np.float32)


def test_metaworld_records_keep_how_far_a_failed_episode_got(tmp_path: Path) -> None:
    """pick-place: the expert grasps and brings the object to its goal; an arm that never moves does neither,
    and its object stays where it started."""
    plan = [{**e, "max_steps": 200} for e in P.build_plan(SUITE, tasks=["pick-place-v3"], rollouts_per_task=1)]
    expert = run_plan(ExpertPolicy(), SUITE, plan, tmp_path / "expert", plan_hash="h", workers=0,
                      progress=False)[0]
    still = run_plan(_StillArm(), SUITE, [{**plan[0], "max_steps": 20}], tmp_path / "still", plan_hash="h",
                     workers=0, progress=False)[0]
    assert expert["success"] and not still["success"]
    assert set(expert["progress"]) == {"min_obj_to_target", "final_obj_to_target", "max_grasp_success"}
    assert expert["progress"]["max_grasp_success"] == 1.0 and still["progress"]["max_grasp_success"] == 0.0
    assert expert["progress"]["min_obj_to_target"] <= 0.07 < still["progress"]["min_obj_to_target"]
    assert still["progress"]["min_obj_to_target"] == pytest.approx(still["progress"]["final_obj_to_target"],
                                                                  abs=1e-3)
