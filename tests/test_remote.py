"""The policy server (openpi's websocket protocol) on 127.0.0.1: metadata, health, batching of concurrent
clients, malformed requests answered without dropping the connection, and remote evaluation that matches
in-process evaluation episode for episode."""

from __future__ import annotations

import http.client
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from mindvla.config import make_config
from mindvla.policies.learned import load_policy
from mindvla.policies.remote import PolicyServer, RemotePolicy, packb, unpackb
from mindvla.train import train

websockets = pytest.importorskip("websockets")
from websockets.sync.client import connect  # noqa: E402


@pytest.fixture(scope="module")
def server(tmp_path_factory: pytest.TempPathFactory, demo_dir: Path):
    run = tmp_path_factory.mktemp("serve") / "run"
    train(make_config("test", "A0", ["train.steps=2"]), demo_dir, run)
    srv = PolicyServer(load_policy(run), "127.0.0.1", 0, images="upright", wait_ms=20)
    srv.start_in_thread()
    yield srv
    srv.stop()


def _request(size: int = 32, **over: object) -> dict:
    rng = np.random.default_rng(0)
    req = {"observation/image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
           "observation/wrist_image": rng.integers(0, 255, (size, size, 3), dtype=np.uint8),
           "observation/state": np.zeros(8, np.float32), "prompt": "put the red bowl on the plate"}
    req.update(over)
    return {k: v for k, v in req.items() if v is not None}


def _url(srv: PolicyServer) -> str:
    return f"ws://127.0.0.1:{srv.port}"


def test_metadata_health_and_one_request(server: PolicyServer) -> None:
    with connect(_url(server)) as ws:
        meta = unpackb(ws.recv(timeout=30))
        assert meta["server"] == "mindvla" and meta["action_dim"] == 7 and meta["state_dim"] == 8
        assert meta["image_orientation"] == "upright" and "image_size" in meta  # (these demos record none)
        ws.send(packb(_request(size=64)))  # any image size: the policy resizes
        reply = unpackb(ws.recv(timeout=60))
    actions = reply["actions"]
    assert actions.dtype == np.float32 and actions.shape == (meta["action_horizon"], 7) and np.isfinite(actions).all()
    c = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    c.request("GET", "/healthz")
    r = c.getresponse()
    assert r.status == 200 and r.read() == b"OK\n"


@pytest.mark.parametrize("bad, why", [
    ("text", "binary msgpack"), (b"\xc1\xc1garbage", "msgpack"), (_request(prompt=None), "lacks 'prompt'"),
    (_request(**{"observation/image": np.zeros((32, 32, 3), np.float32)}), "uint8"),
    (_request(**{"observation/state": np.zeros(5, np.float32)}), "5 values"),
    (_request(**{"observation/state": np.full(8, np.nan, np.float32)}), "NaN"),
    ([1, 2, 3], "map"),
])
def test_bad_requests_get_a_message_and_the_connection_survives(server: PolicyServer, bad: object, why: str) -> None:
    with connect(_url(server)) as ws:
        ws.recv(timeout=30)
        ws.send(bad if isinstance(bad, str | bytes) else packb(bad))
        reply = ws.recv(timeout=30)
        assert isinstance(reply, str) and reply.startswith("bad request:") and why in reply
        ws.send(packb(_request()))  # the same connection still serves
        assert unpackb(ws.recv(timeout=60))["actions"].shape[1] == 7


def test_concurrent_clients_share_forward_passes(server: PolicyServer) -> None:
    n, rounds = 4, 3
    before = (server.requests, server.batches)
    barrier = threading.Barrier(n)
    shapes: list[tuple] = []

    def client() -> None:
        with connect(_url(server)) as ws:
            ws.recv(timeout=30)
            for _ in range(rounds):
                barrier.wait()
                ws.send(packb(_request()))
                shapes.append(unpackb(ws.recv(timeout=60))["actions"].shape)

    threads = [threading.Thread(target=client) for _ in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    served, passes = server.requests - before[0], server.batches - before[1]
    assert served == n * rounds and len(shapes) == n * rounds
    assert passes < served and max(server.batch_sizes[-passes:]) > 1  # requests were batched


def test_remote_client_speaks_the_protocol(server: PolicyServer) -> None:
    p = RemotePolicy(_url(server) + "?replan=2")
    assert p.action_dim == 7 and p.checkpoint_hash.startswith("remote-") and p.replan == 2
    p.reset(2)
    p.reset_env(0, seed=1)
    p.reset_env(1, seed=2)
    obs = {"agentview_rgb": _request()["observation/image"], "eye_in_hand_rgb": _request()["observation/wrist_image"],
           "state": np.zeros(8, np.float32), "language": "put the red bowl on the plate"}
    before = server.requests
    for _ in range(4):
        assert p.act([obs, obs]).shape == (2, 7)
    assert server.requests - before == 4  # two slots, a new chunk every second step
    p.close()


@pytest.mark.sim
def test_remote_evaluation_matches_in_process(tmp_path: Path) -> None:
    """A row-invariant server gives the same episodes (outcomes and executed actions) as the run in process."""
    from mindvla.demos import record_demos
    from mindvla.evaluation import protocols as P
    from mindvla.evaluation.rollout import read_episodes, run_plan

    tasks = ["drawer-close-v3", "button-press-topdown-v3"]
    record_demos("metaworld_mt10", tasks, per_task=1, out_dir=tmp_path / "demos", image_size=32, progress=False)
    run = tmp_path / "run"
    train(make_config("test", "A0", ["model.history=1", "train.steps=2"]), tmp_path / "demos", run)
    policy = load_policy(run)
    policy.row_invariant = True
    srv = PolicyServer(policy, "127.0.0.1", 0, images="libero")
    srv.start_in_thread()
    try:
        plan = P.build_plan("metaworld_mt10", tasks=tasks, rollouts_per_task=2, max_steps=9)
        local = run_plan(load_policy(run), "metaworld_mt10", plan, tmp_path / "local", plan_hash=P.plan_hash(plan),
                         workers=0, progress=False)
        cmd = [sys.executable, "-m", "mindvla_cli", "eval", "--policy", f"ws://127.0.0.1:{srv.port}", "--suite",
               "metaworld_mt10", "--tasks", *tasks, "--rollouts-per-task", "2", "--max-steps", "9",
               "--workers", "2", "--no-progress", "--out", str(tmp_path / "remote")]  # renders at the server's 32
        done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
        assert done.returncode == 0, done.stderr[-2000:]
    finally:
        srv.stop()
    remote = read_episodes(tmp_path / "remote")
    key = lambda r: (r["key"], r["success"], r["steps"], r["actions_sha256"])  # noqa: E731
    assert sorted(map(key, remote)) == sorted(map(key, local))
    assert all(r["checkpoint_hash"] == f"remote-{policy.checkpoint_hash}" for r in remote)
    assert remote[0]["server_metadata"]["run"] == "run"
    info = json.loads((tmp_path / "remote" / "eval_info.json").read_text())
    assert info["overall"]["n_episodes"] == 4
