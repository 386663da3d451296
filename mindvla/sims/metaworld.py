"""metaworld 3.1.1 tasks behind the ``SimEnv`` interface, with the library's scripted experts.

Suites: ``metaworld_mt10`` (the ten MT10 tasks) and ``metaworld`` (all 50 v3 tasks).

- Init states: ``reset(init_state=i)`` uses ``metaworld.MT1(task, seed=0).train_tasks[i % 50]`` (object and
  goal positions fixed per i, like LIBERO's 50 init states); ``seed`` seeds the env's RNG. MT1 and the
  env are built once per task and reused across episodes. ``reset_fresh(k, s)`` (demos) uses
  ``MT1(task, seed=DEMO_MT1_SEED + 1000 * s + k // 50).train_tasks[k % 50]``, never the evaluation seed
  (demo streams s >= 0 use MT1 seeds from 10000 up; the validation stream s = -1 uses 9000 + k // 50).
  ``fingerprint()`` = metaworld's 39-D observation at the start (hand, object poses, goal).
- Cameras: agentview = ``corner2`` narrowed to a 30° field of view (``AGENTVIEW_FOVY``; metaworld's 45°
  spends most pixels on the floor and leaves reach/pick-place goals at ~1 px in a 64² image; at 30° the
  workspace fills the frame; mounted upside down, so rotated 180 degrees), eye_in_hand = ``behindGripper``
  (follows the hand). Images upright, uint8, ``image_size``². ``meshes``: ``"lod-500"`` (default up to 128²)
  draws every drawn mesh decimated, from a render-only model (``mindvla.sims.lod``; physics unchanged),
  ``"full"`` the original ones (files recorded before the setting existed were drawn with full meshes).
- Proprio: ``ee_states`` = hand xyz [3], ``gripper_states`` = finger opening in [0, 1] [1],
  ``joint_states`` = the 7 arm joints [7], ``state`` = concat(ee_states, gripper_states) float32 [4].
- Actions: 4-D (hand dx, dy, dz, grip effort), clipped to [-1, 1]. Success = ``info["success"]``.
- ``depth_seg=True`` adds ``agentview_depth`` (metric z-depth), ``agentview_seg`` (instance id = root body
  id, names in ``instance_names``), ``agentview_robot_mask`` (uint8, 1 on the arm: the bodies under its
  root), ``object_poses`` (name -> [7] pos + wxyz quat), ``camera_K`` [3, 3]
  and ``camera_T_world`` [4, 4] of the agentview camera (world -> OpenCV camera of the upright image;
  see render.py). ``instance_names``: root body id -> body name ("obj", "drawer", "base" = the arm, ...).
- ``occlusion=F`` adds a static box between the agentview camera and the instruction's target, placed at
  every reset so that F ± 0.05 of the target's agentview pixels are hidden (``occlusion.py``); obs carry
  ``occluded_fraction`` and step infos ``occluder_contact`` (arm overlaps the visual-only box).
- ``sim_state`` [39] (metaworld's own observation vector, goal included) is privileged: the expert reads it.
"""

from __future__ import annotations

import time
from typing import Any

import mujoco
import numpy as np

from mindvla.sims import occlusion as occ
from mindvla.sims import render as _render
from mindvla.sims.base import SimEnv, SimError

MT10 = ("reach-v3", "push-v3", "pick-place-v3", "door-open-v3", "drawer-open-v3", "drawer-close-v3",
        "button-press-topdown-v3", "peg-insert-side-v3", "window-open-v3", "window-close-v3")

# One instruction per task (the policy's only task information besides the images).
INSTRUCTIONS: dict[str, str] = {
    "assembly-v3": "put the round nut on the peg",
    "basketball-v3": "put the ball into the basket",
    "bin-picking-v3": "move the puck from one bin to the other bin",
    "box-close-v3": "put the lid on the box",
    "button-press-topdown-v3": "press the button from the top",
    "button-press-topdown-wall-v3": "press the button from the top behind the wall",
    "button-press-v3": "press the button",
    "button-press-wall-v3": "press the button behind the wall",
    "coffee-button-v3": "press the button on the coffee machine",
    "coffee-pull-v3": "pull the mug away from the coffee machine",
    "coffee-push-v3": "push the mug under the coffee machine",
    "dial-turn-v3": "turn the dial",
    "disassemble-v3": "take the round nut off the peg",
    "door-close-v3": "close the door",
    "door-lock-v3": "lock the door by turning the lock",
    "door-open-v3": "open the door",
    "door-unlock-v3": "unlock the door by turning the lock",
    "hand-insert-v3": "put the hand into the hole",
    "drawer-close-v3": "close the drawer",
    "drawer-open-v3": "open the drawer",
    "faucet-open-v3": "turn the faucet on",
    "faucet-close-v3": "turn the faucet off",
    "hammer-v3": "hammer the nail into the wall",
    "handle-press-side-v3": "press the handle down from the side",
    "handle-press-v3": "press the handle down",
    "handle-pull-side-v3": "pull the handle up from the side",
    "handle-pull-v3": "pull the handle up",
    "lever-pull-v3": "pull the lever up",
    "pick-place-wall-v3": "pick up the puck and place it at the goal behind the wall",
    "pick-out-of-hole-v3": "pick the puck out of the hole",
    "pick-place-v3": "pick up the puck and place it at the goal",
    "plate-slide-v3": "slide the plate into the goal",
    "plate-slide-side-v3": "slide the plate sideways into the goal",
    "plate-slide-back-v3": "slide the plate back out of the goal",
    "plate-slide-back-side-v3": "slide the plate back sideways out of the goal",
    "peg-insert-side-v3": "insert the peg into the hole from the side",
    "peg-unplug-side-v3": "unplug the peg from the side",
    "soccer-v3": "kick the ball into the goal",
    "stick-push-v3": "use the stick to push the bottle",
    "stick-pull-v3": "use the stick to pull the bottle",
    "push-v3": "push the puck to the goal",
    "push-wall-v3": "push the puck to the goal behind the wall",
    "push-back-v3": "push the puck back to the goal",
    "reach-v3": "reach the goal position",
    "reach-wall-v3": "reach the goal position behind the wall",
    "shelf-place-v3": "pick up the puck and place it on the shelf",
    "sweep-into-v3": "sweep the puck into the hole",
    "sweep-v3": "sweep the puck off the table",
    "window-open-v3": "open the window",
    "window-close-v3": "close the window",
}

# The instruction's target object (a root body, i.e. one segmentation instance) for the occlusion
# variant: pick, place, push and drawer-style tasks, where one object is what the instruction is about.
OCCLUSION_TARGETS: dict[str, str] = {
    "pick-place-v3": "obj", "pick-place-wall-v3": "obj", "pick-out-of-hole-v3": "obj",
    "shelf-place-v3": "obj", "bin-picking-v3": "obj", "push-v3": "obj", "push-back-v3": "obj",
    "push-wall-v3": "obj", "sweep-v3": "obj", "sweep-into-v3": "obj",
    "drawer-open-v3": "drawer", "drawer-close-v3": "drawer", "door-open-v3": "door",
    "door-close-v3": "door", "window-open-v3": "window", "window-close-v3": "window",
    "basketball-v3": "bsktball", "soccer-v3": "soccer_ball",
}

# the instance (root body) a task's instruction is about, for the supervision audit's oracle; LIBERO reads its
# BDDL goal instead. Tasks without one (reach: a point in space) are absent.
GOAL_OBJECTS: dict[str, str] = {**OCCLUSION_TARGETS, **{t: "box" for t in INSTRUCTIONS if t.startswith("button-press")}}

AGENTVIEW_CAMERA = "corner2"
AGENTVIEW_FOVY = 30.0  # degrees; metaworld's own 45 shows mostly floor (see the module docstring)
EYE_IN_HAND_CAMERA = "behindGripper"
FLIPPED_CAMERAS = ("corner", "corner2", "corner3", "corner4")  # mounted upside down in metaworld
ROBOT_ROOT = "base"  # root body of the Sawyer arm
SCENE_ROOTS = ("world", "tablelink", "RetainingWall", "mocap")  # not task objects
ARM_JOINTS = tuple(f"right_j{i}" for i in range(7))
INIT_STATES = 50  # MT1 train tasks per task
MT1_SEED = 0  # the evaluation stream: MT1(task, seed=0).train_tasks[i]
DEMO_MT1_SEED = 10_000  # the demo stream: MT1(task, seed=DEMO_MT1_SEED + 1000 * stream_seed + index // 50)


def all_tasks() -> list[str]:
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    return list(ALL_V3_ENVIRONMENTS)


def _spec(path: str, occluder: bool) -> mujoco.MjSpec:
    """The ``MjSpec`` of a task's model file (with the occluder body when asked)."""
    spec = mujoco.MjSpec.from_file(path)
    if occluder:
        occ.add_occluder_spec(spec)
    return spec


def _env_class(task: str, occluder: bool) -> type:
    """metaworld's class for ``task``; with ``occluder`` a subclass whose model has the occluder body."""
    from metaworld.env_dict import ALL_V3_ENVIRONMENTS

    cls = ALL_V3_ENVIRONMENTS[task]
    if not occluder:
        return cls

    def _initialize_simulation(self: Any) -> tuple[mujoco.MjModel, mujoco.MjData]:
        model = _spec(self.fullpath, True).compile()
        model.vis.global_.offwidth = max(model.vis.global_.offwidth, self.width)
        model.vis.global_.offheight = max(model.vis.global_.offheight, self.height)
        return model, mujoco.MjData(model)

    return type(f"{cls.__name__}Occluded", (cls,), {"_initialize_simulation": _initialize_simulation})


class MetaworldEnv(SimEnv):
    """One metaworld task, built once and reused; see the module docstring for observations."""

    action_dim = 4
    max_steps = 500  # metaworld's max_path_length; step() refuses to go past it
    # what an episode record keeps of metaworld's per-step info (key -> how it folds over the steps), so that a
    # failure can be told apart: obj_to_target is the distance (m) of the task's object (reach: the hand) from its
    # goal; grasp_success is 1 while the object is held above its start (1 throughout where nothing is grasped)
    progress_info = {"obj_to_target": ("min", "final"), "grasp_success": ("max",)}

    def __init__(self, task: str, suite: str = "metaworld", image_size: int = 128, cameras: bool = True,
                 depth_seg: bool = False, occlusion: float | None = None, seed: int = 0, meshes: str | None = None):
        import metaworld

        from mindvla.sims import lod

        if task not in INSTRUCTIONS:
            raise SimError(f"unknown metaworld task '{task}'; tasks: {', '.join(all_tasks())}")
        if occlusion is not None:
            if task not in OCCLUSION_TARGETS:
                raise SimError(f"occlusion needs a single target object; metaworld tasks with one: "
                               f"{', '.join(OCCLUSION_TARGETS)}")
            if not 0.0 < occlusion < 1.0:
                raise SimError(f"occlusion fraction must be in (0, 1), got {occlusion}")
        self.suite, self.task, self.language = suite, task, INSTRUCTIONS[task]
        self.image_size, self.cameras, self.depth_seg, self.occlusion = image_size, cameras, depth_seg, occlusion
        self.camera_names = {"agentview": AGENTVIEW_CAMERA, "eye_in_hand": EYE_IN_HAND_CAMERA}
        need_renderer = cameras or depth_seg or occlusion is not None
        if need_renderer:
            _render.check_gl()  # fail fast, before the env is built
        self._env = _env_class(task, occlusion is not None)()
        self._tasks = metaworld.MT1(task, seed=MT1_SEED).train_tasks
        self._demo_tasks: dict[int, list] = {}  # MT1 seed of the demo stream -> its train tasks
        self._env.set_task(self._tasks[0])  # MT1 tasks are fully observable: the goal is in sim_state
        self._env.reset(seed=seed)
        m = self.model
        m.cam_fovy[m.camera(AGENTVIEW_CAMERA).id] = AGENTVIEW_FOVY
        self.instance_names = {int(b): m.body(int(b)).name for b in np.unique(m.body_rootid)}
        self._robot_root = m.body(ROBOT_ROOT).id
        self._object_bodies = self._pose_bodies()
        self._arm_qpos = np.array([m.jnt_qposadr[m.joint(j).id] for j in ARM_JOINTS])
        self.meshes = meshes or lod.default_meshes(image_size)
        faces = lod.parse_meshes(self.meshes)
        self._renderer = None
        if need_renderer:
            low_poly = (lod.RenderModel(_spec(self._env.fullpath, occlusion is not None), m, faces,
                                        sites_from_physics=True, colliders=True) if faces else None)
            self._renderer = _render.CameraRenderer(m, image_size, image_size, FLIPPED_CAMERAS,
                                                    render_model=low_poly)
        self._occluder = occ.Occluder.find(m) if occlusion is not None else None
        self._arm_geoms = np.flatnonzero(m.body_rootid[m.geom_bodyid] == self._robot_root)
        self.occlusion_info: occ.OcclusionResult | None = None
        self.sim_state = np.zeros(39)
        self._success = False
        self.steps = 0

    @property
    def model(self) -> mujoco.MjModel:
        return self._env.model

    @property
    def data(self) -> mujoco.MjData:
        return self._env.data

    @property
    def num_init_states(self) -> int:
        return len(self._tasks)

    def _pose_bodies(self) -> dict[str, int]:
        """Bodies whose pose is recorded: object roots and their jointed parts (not robot, not scene)."""
        m = self.model
        out = {}
        for b in range(1, m.nbody):
            root = int(m.body_rootid[b])
            if root == self._robot_root or m.body(root).name in SCENE_ROOTS or not m.body(b).name:
                continue
            if m.body(root).name == occ.OCCLUDER_BODY:
                continue
            if b == root or m.body_jntnum[b] > 0:
                out[m.body(b).name] = b
        return out

    # -- episode ---------------------------------------------------------------------------------
    def reset(self, init_state: int = 0, seed: int = 0) -> dict[str, Any]:
        if self._occluder is not None:  # out of the way while metaworld settles the new scene
            occ.park_occluder(self.model, self.data, self._occluder)
        return self._start(self._tasks[init_state % len(self._tasks)], seed)

    def reset_fresh(self, index: int, stream_seed: int = 0, seed: int = 0) -> dict[str, Any]:
        import metaworld

        if self._occluder is not None:
            occ.park_occluder(self.model, self.data, self._occluder)
        mt1_seed = DEMO_MT1_SEED + 1000 * int(stream_seed) + int(index) // INIT_STATES
        if mt1_seed not in self._demo_tasks:
            self._demo_tasks[mt1_seed] = metaworld.MT1(self.task, seed=mt1_seed).train_tasks
        return self._start(self._demo_tasks[mt1_seed][int(index) % INIT_STATES], seed)

    def fingerprint(self) -> np.ndarray:
        return np.asarray(self.sim_state, np.float64).copy()

    def render_settings(self) -> dict[str, Any]:
        return {"image_size": int(self.image_size), "camera_names": dict(self.camera_names),
                "agentview_fovy": float(AGENTVIEW_FOVY), "meshes": self.meshes}

    def _start(self, mt_task: Any, seed: int) -> dict[str, Any]:
        self._env.set_task(mt_task)
        obs, _ = self._env.reset(seed=seed)
        self.sim_state = np.asarray(obs, np.float64)
        self._success, self.steps = False, 0
        if self._occluder is not None:
            target = self.model.body(OCCLUSION_TARGETS[self.task]).id
            target_geoms = np.flatnonzero(self.model.body_rootid[self.model.geom_bodyid] == target)
            self.occlusion_info = occ.place_occluder(
                self.model, self.data, self._occluder, AGENTVIEW_CAMERA, target_geoms, self.occlusion,
                self._renderer)
        return self._observe()

    def step(self, action: np.ndarray) -> tuple[dict[str, Any], float, bool, dict[str, Any]]:
        if self.steps >= self.max_steps:
            raise SimError(f"{self.task}: episode is over ({self.max_steps} steps); call reset()")
        a = np.clip(np.asarray(action, np.float64).reshape(-1), -1.0, 1.0)
        if a.shape != (4,):
            raise SimError(f"{self.task}: action must have 4 values, got {a.shape[0]}")
        obs, reward, _, _, info = self._env.step(a)
        self.sim_state = np.asarray(obs, np.float64)
        self.steps += 1
        self._success = bool(info.get("success", 0.0))
        info = dict(info)
        if self._occluder is not None:
            info["occluder_contact"] = occ.occluder_contact(self.model, self.data, self._occluder.geom_ids,
                                                            self._arm_geoms)
        return self._observe(), float(reward), self._success, info

    def success(self) -> bool:
        return self._success

    # -- observations ----------------------------------------------------------------------------
    def get_state(self) -> np.ndarray:
        """[time, qpos, qvel, mocap_pos, mocap_quat] (the HDF5 ``states`` row)."""
        d = self.data
        return np.concatenate([[d.time], d.qpos, d.qvel, d.mocap_pos.ravel(), d.mocap_quat.ravel()])

    def set_state(self, flat_state: np.ndarray) -> None:
        """Load a ``get_state()`` row (e.g. an HDF5 ``states`` row) into the simulator."""
        m, d = self.model, self.data
        s = np.asarray(flat_state, np.float64)
        sizes = [1, m.nq, m.nv, 3 * m.nmocap, 4 * m.nmocap]
        if s.shape != (sum(sizes),):
            raise SimError(f"{self.task}: state must have {sum(sizes)} values, got {s.size}")
        t, qpos, qvel, mpos, mquat = np.split(s, np.cumsum(sizes)[:-1])
        d.time = float(t[0])
        d.qpos[:], d.qvel[:] = qpos, qvel
        d.mocap_pos[:], d.mocap_quat[:] = mpos.reshape(-1, 3), mquat.reshape(-1, 4)
        mujoco.mj_forward(m, d)

    def object_poses(self) -> dict[str, np.ndarray]:
        d = self.data
        return {n: np.concatenate([d.xpos[b], d.xquat[b]]).astype(np.float32)
                for n, b in self._object_bodies.items()}

    def camera_matrices(self) -> dict[str, dict[str, list]]:
        """camera name -> {"K": 3x3, "T_world": 4x4} for the agentview camera (fixed in metaworld)."""
        r = self._renderer
        if r is None:
            return {}
        return {AGENTVIEW_CAMERA: {"K": r.K(AGENTVIEW_CAMERA).tolist(),
                                   "T_world": r.T_world(self.data, AGENTVIEW_CAMERA).tolist()}}

    def observe(self) -> dict[str, Any]:
        """The observation of the current state (``reset`` and ``step`` return it too)."""
        return self._observe()

    def wrist_rgbd(self) -> dict[str, np.ndarray]:
        """The wrist camera's depth (m), the arm's own body in it, its intrinsics and pose (world -> camera)."""
        r = self._renderer
        if r is None:
            raise SimError("wrist_rgbd needs MetaworldEnv(..., depth_seg=True) or cameras=True")
        depth, geoms = r.depth_and_geom_ids(self.data, EYE_IN_HAND_CAMERA)
        return {"eye_in_hand_depth": depth,
                "eye_in_hand_robot_mask": (r.instances(geoms) == self._robot_root).astype(np.uint8),
                "eye_in_hand_K": r.K(EYE_IN_HAND_CAMERA),
                "eye_in_hand_T_world": r.T_world(self.data, EYE_IN_HAND_CAMERA)}

    def _observe(self) -> dict[str, Any]:
        s = self.sim_state
        ee = s[:3].astype(np.float32)
        grip = s[3:4].astype(np.float32)
        obs: dict[str, Any] = {
            "ee_states": ee, "gripper_states": grip,
            "joint_states": self.data.qpos[self._arm_qpos].astype(np.float32),
            "state": np.concatenate([ee, grip]), "language": self.language, "sim_state": s.copy(),
        }
        r = self._renderer
        if self.cameras:
            obs["agentview_rgb"] = r.rgb(self.data, AGENTVIEW_CAMERA)
            obs["eye_in_hand_rgb"] = r.rgb(self.data, EYE_IN_HAND_CAMERA)
        if self.depth_seg:
            obs["agentview_depth"], geoms = r.depth_and_geom_ids(self.data, AGENTVIEW_CAMERA)  # one pass
            obs["agentview_seg"] = r.instances(geoms)
            # the arm's own body (every body under its root): what a robot knows from its kinematic model
            obs["agentview_robot_mask"] = (obs["agentview_seg"] == self._robot_root).astype(np.uint8)
            obs["object_poses"] = self.object_poses()
            obs["camera_K"] = r.K(AGENTVIEW_CAMERA)
            obs["camera_T_world"] = r.T_world(self.data, AGENTVIEW_CAMERA)
        if self.occlusion_info is not None:
            obs["occluded_fraction"] = self.occlusion_info.fraction
        return obs

    def close(self) -> None:
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None
        self._env.close()


class MetaworldExpert:
    """metaworld's scripted policy for the task, on the privileged state; optional Gaussian action noise.

    ``noise``: std of N(0, noise²) added to every action dimension before clipping to [-1, 1]. ``act``
    returns the noisy action (the one to execute); ``label`` holds the noise-free one of the same state,
    which is what demos record (DART style: the noise widens the states visited, the labels stay clean;
    at noise 0.1 the noise alone was a third of reach-v3's x-action variance).
    """

    def __init__(self, env: MetaworldEnv, noise: float = 0.0, seed: int = 0):
        from metaworld.policies import ENV_POLICY_MAP

        self.env = env
        self.policy = ENV_POLICY_MAP[env.task]()
        self.noise = noise
        self.rng = np.random.default_rng(seed)
        self.label = np.zeros(self.env.action_dim, np.float32)

    def reset(self, obs: dict[str, Any], seed: int | None = None) -> None:
        if seed is not None:
            self.rng = np.random.default_rng(seed)

    def act(self, obs: dict[str, Any]) -> np.ndarray:
        a = np.asarray(self.policy.get_action(obs["sim_state"]), np.float64)
        self.label = np.clip(a, -1.0, 1.0).astype(np.float32)
        if self.noise <= 0:
            return self.label.copy()
        return np.clip(a + self.rng.normal(0.0, self.noise, a.shape), -1.0, 1.0).astype(np.float32)


def steps_per_second(task: str = "pick-place-v3", steps: int = 200, image_size: int = 128,
                     cameras: bool = True, rebuild: bool = False) -> dict[str, float]:
    """Expert stepping speed (serial), reusing one env or rebuilding it every episode (``rebuild``).

    Returns {"wall": steps per wall-clock second, "cpu": steps per CPU second of this process (all its
    threads; less sensitive to a shared, loaded machine)}. Episodes are capped at 100 steps; the first
    build is not timed, later rebuilds are.
    """
    env = MetaworldEnv(task, image_size=image_size, cameras=cameras)
    w0, c0 = time.perf_counter(), time.process_time()  # the first build is not counted
    n = ep = 0
    while n < steps:
        if rebuild and ep > 0:
            env.close()
            env = MetaworldEnv(task, image_size=image_size, cameras=cameras)
        obs = env.reset(init_state=ep)
        expert = MetaworldExpert(env)
        for _ in range(min(100, steps - n)):
            obs, _, done, _ = env.step(expert.act(obs))
            n += 1
            if done:
                break
        ep += 1
    wall, cpu = time.perf_counter() - w0, time.process_time() - c0
    env.close()
    return {"wall": n / wall, "cpu": n / cpu}
