"""Put a rebuilt scene into a demo's recorded state: the flat ``states`` row and the layout a reset moved.

A reset places some bodies by moving the model itself, not a joint: LIBERO's fixtures (cabinet, stove, wine
rack: ``body_pos`` sampled from their BDDL regions at every reset, up to ~2 cm apart between resets) and
metaworld's drawer and button boxes. A flat simulator state holds joints only, so a scene rebuilt from the states
alone has those bodies where *its* last reset put them. The layout of a demo is, in order of preference:

- ``scene_layout`` (demo attrs, JSON ``{body: [x, y, z, qw, qx, qy, qz]}``, every body attached to the world;
  recorded by ``mindvla demos``);
- ``model_file`` (demo attrs of the official LIBERO files: the MJCF the demo ran in), its world bodies' pos / quat;
- for a ``mindvla demos`` file recorded before ``scene_layout`` existed: the same fresh placement re-drawn
  (``init_stream_seed`` / ``init_index``; a fresh placement is deterministic), the fixtures read off it.

None of them is input to the default supervision: they serve what renders or audits from states (``add-depth``,
the privileged ``sim-mesh`` reconstruction, the audit's Chamfer and contact oracles).
"""

from __future__ import annotations

import json
import xml.etree.ElementTree as ET
from typing import Any

import numpy as np

Layout = dict[str, list[float]]


def root_body_poses(model: Any) -> Layout:
    """Pose (pos, quat w x y z) of every named body attached to the world, and of the world's own sites
    (``site:<name>``: metaworld's goal markers, which a reset moves and the renderer draws)."""
    import mujoco

    out: Layout = {}
    for b in range(1, model.nbody):
        if int(model.body_parentid[b]) == 0:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b)
            if name:
                out[name] = [float(x) for x in (*model.body_pos[b], *model.body_quat[b])]
    for s in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, s)
        if name and int(model.site_bodyid[s]) == 0:
            out[f"site:{name}"] = [float(x) for x in (*model.site_pos[s], *model.site_quat[s])]
    return out


def set_root_body_poses(model: Any, layout: Layout) -> int:
    """Move the world bodies (and world sites) named in ``layout``; returns how many of them the model has
    (others are ignored)."""
    import mujoco

    n = 0
    for name, pose in layout.items():
        if len(pose) != 7:
            continue
        if name.startswith("site:"):
            s = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name[5:])
            if s >= 0 and int(model.site_bodyid[s]) == 0:
                model.site_pos[s], model.site_quat[s] = pose[:3], pose[3:]
                n += 1
            continue
        b = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
        if b > 0 and int(model.body_parentid[b]) == 0:
            model.body_pos[b] = pose[:3]
            model.body_quat[b] = pose[3:]
            n += 1
    return n


def layout_from_mjcf(xml: str) -> Layout:
    """World bodies' pos / quat of an MJCF string (the official files' ``model_file``)."""
    root = ET.fromstring(xml)
    world = root.find("worldbody")
    out: Layout = {}
    for body in (world.findall("body") if world is not None else []):
        name = body.get("name")
        if not name:
            continue
        pos = [float(x) for x in (body.get("pos") or "0 0 0").split()]
        quat = [float(x) for x in (body.get("quat") or "1 0 0 0").split()]
        if len(pos) == 3 and len(quat) == 4:
            q = np.asarray(quat)
            out[name] = [*pos, *(q / max(np.linalg.norm(q), 1e-12)).tolist()]
    return out


def env_model(env: Any) -> Any:
    """The MuJoCo model of a mindvla env (LIBERO or metaworld); None for an env without one."""
    return env.sim.model._model if hasattr(env, "sim") else getattr(env, "model", None)


def layout_source(attrs: dict[str, Any]) -> str:
    """Where ``recorded_layout`` takes a demo's layout from: "scene_layout", "model_file", "fresh placement" or
    "not recorded"."""
    if attrs.get("scene_layout") is not None:
        return "scene_layout"
    xml = attrs.get("model_file")
    if isinstance(xml, str) and "<mujoco" in xml:
        return "model_file"
    if attrs.get("init_stream") == "demo" and "init_index" in attrs:
        return "fresh placement"
    return "not recorded"


def recorded_layout(attrs: dict[str, Any], env: Any | None = None) -> Layout | None:
    """The layout of one demo from its attrs (module docstring); None where nothing says it."""
    source = layout_source(attrs)
    if source == "scene_layout":
        raw = attrs["scene_layout"]
        return json.loads(raw) if isinstance(raw, str) else dict(raw)
    if source == "model_file":
        return layout_from_mjcf(attrs["model_file"])
    if env is not None and source == "fresh placement":
        env.reset_fresh(int(attrs["init_index"]), stream_seed=int(attrs.get("init_stream_seed", 0)))
        return root_body_poses(env_model(env))
    return None


def load_state(env: Any, state: np.ndarray, layout: Layout | None = None) -> None:
    """``env`` in recorded flat ``state``, the world bodies first moved to ``layout`` (when given)."""
    if layout:
        set_root_body_poses(env_model(env), layout)
    env.set_state(np.asarray(state, np.float64))
