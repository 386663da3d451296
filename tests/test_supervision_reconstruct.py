"""Target reconstruction by RGB-D fusion: pre-contact frames only, metric extent, pose-free geometry hash."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from mindvla.supervision.candidates import Candidate, DemoView
from mindvla.supervision.reconstruct import (
    NEAR_M,
    STILL_M,
    ReconstructError,
    TargetMesh,
    fusion_frames,
    rgbd_fusion,
)

H = W = 64
K = np.array([[100.0, 0, 32], [0, 100.0, 32], [0, 0, 1]])  # 100 px per metre at 1 m


def _view(F: int = 6, depth: bool = True, ee: np.ndarray | None = None) -> tuple[DemoView, Candidate]:
    """A camera at the world origin looking along +z at a 20 px (0.2 m at 1 m) square standing at z = 1 m."""
    masks = np.zeros((F, H, W), bool)
    masks[:, 22:42, 22:42] = True
    d = np.where(masks, 1.0, 0.0).astype(np.float32)
    rgb = np.zeros((F, H, W, 3), np.uint8)
    rgb[masks] = (200, 30, 30)
    view = DemoView(path=Path("demo.hdf5"), name="demo_0", T=F, frames=np.arange(F), rgb=rgb,
                    depth=d if depth else None, seg=None, ee=ee, closed=np.zeros(F, bool), poses={}, K=K,
                    T_world=np.eye(4), instance_names={})
    cand = Candidate(instance=1, name="red block", masks=masks, seg_score=1.0, source="recorded",
                     position=np.tile([0.0, 0.0, 1.0], (F, 1)), valid=np.ones(F, bool), world=True)
    return view, cand


def test_fusion_uses_only_frames_before_the_gripper_comes_near():
    F = 6
    ee = np.tile([0.0, 0.0, 0.0], (F, 1))
    ee[3:] = [0.0, 0.0, 1.0 - NEAR_M / 2]  # within reach of the target from step 3 on
    view, cand = _view(F, ee=ee)
    assert fusion_frames(view, cand) == [0, 1, 2]


def test_a_frame_where_the_track_sits_on_another_object_is_left_out():
    """Before contact the target stands still: a key frame whose candidate is elsewhere (the track switched to
    another object) does not join the cloud; the anchor is the last frame before contact."""
    F = 6
    ee = np.tile([0.0, 0.0, 0.0], (F, 1))
    ee[4:] = [0.0, 0.0, 1.0 - NEAR_M / 2]
    view, cand = _view(F, ee=ee)
    cand.position[0] = [0.2, 0.0, 1.0]  # frame 0: the track on a neighbour 20 cm away
    assert fusion_frames(view, cand) == [1, 2, 3]
    cand.position[3] = [0.0, 0.0, 1.0 + STILL_M / 2]  # within the tolerance
    assert fusion_frames(view, cand) == [1, 2, 3]


def test_fused_cloud_has_the_metric_size_and_colour_of_the_target():
    view, cand = _view()
    mesh = rgbd_fusion(view, cand)
    extent = mesh.points.max(0) - mesh.points.min(0)
    # the mask is eroded by one pixel against edge bleeding: 18 px of 1 cm at 1 m, less one pixel centre to centre
    assert extent[:2] == pytest.approx([0.17, 0.17], abs=0.011)
    assert np.allclose(mesh.points[:, 2], 1.0)
    assert (mesh.colors == (200, 30, 30)).all() and mesh.method == "rgbd-fusion"


def test_without_depth_the_error_names_the_file_and_what_is_missing():
    view, cand = _view(depth=False)
    with pytest.raises(ReconstructError, match=r"demo.hdf5: obs has no 'agentview_depth'") as e:
        rgbd_fusion(view, cand)
    assert "\n" not in str(e.value)


def test_geometry_hash_ignores_pose_and_sees_shape():
    rng = np.random.default_rng(0)
    box = np.array([[x, y, z] for x in (0, 0.1) for y in (0, 0.04) for z in (0, 0.02)], float)
    hull = trimesh.convex.convex_hull(box)
    v, f = np.asarray(hull.vertices), np.asarray(hull.faces)
    colors = np.full((len(v), 3), 90, np.uint8)
    moved = Rotation.from_rotvec(rng.normal(size=3)).apply(v) + rng.normal(size=3)
    a = TargetMesh(v, f, colors, "sim-mesh").geometry_hash()
    assert a == TargetMesh(moved, f, colors, "sim-mesh").geometry_hash()
    assert a != TargetMesh(v * [1, 2, 1], f, colors, "sim-mesh").geometry_hash()


def _down(height: float) -> np.ndarray:
    """world -> camera (OpenCV) of a camera at (0, 0, height) looking straight down."""
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = [0.0, 0.0, height]
    return T


def test_wrist_points_near_the_cloud_and_above_the_table_join_it():
    """A 10 cm box on a table seen from above by the agentview (1 m) and the wrist (0.6 m): the wrist's view of the
    box's rim beyond the agentview mask joins, a box 20 cm away and the table do not."""
    F, H2 = 4, 64
    Ka = np.array([[64.0, 0, 32], [0, 64.0, 32], [0, 0, 1]])  # 1 px = 1.56 cm at 1 m
    da = np.ones((F, H2, H2), np.float32)
    masks = np.zeros((F, H2, H2), bool)
    masks[:, 30:35, 30:35] = True  # the box's top, 0.9 m from the agentview
    da[masks] = 0.9
    dw = np.full((F, H2, H2), 0.6, np.float32)
    dw[:, 26:39, 26:39] = 0.5  # the same top, wider: the wrist sees 1-2 cm more of it
    dw[:, 26:39, 55:64] = 0.5  # another box 20 cm away
    ee = np.tile([0.0, 0.0, 0.4], (F, 1))  # 30 cm above the box: near enough to look, not in contact
    view = DemoView(path=Path("demo.hdf5"), name="demo_0", T=F, frames=np.arange(F),
                    rgb=np.zeros((F, H2, H2, 3), np.uint8), depth=da, seg=None, ee=ee, closed=np.zeros(F, bool),
                    poses={}, K=Ka, T_world=_down(1.0), instance_names={}, wrist_depth=dw,
                    wrist_robot=np.zeros((F, H2, H2), bool), wrist_rgb=None, wrist_K=Ka,
                    wrist_T_world=np.stack([_down(0.6)] * F))
    cand = Candidate(instance=1, name="box", masks=masks, seg_score=1.0, source="recorded",
                     position=np.tile([0.0, 0.0, 0.1], (F, 1)), valid=np.ones(F, bool), world=True)
    alone = rgbd_fusion(view, cand, wrist=False, mirror=False)
    both = rgbd_fusion(view, cand, mirror=False)
    assert alone.method == "rgbd-fusion" and both.method == "rgbd-fusion+wrist"
    assert rgbd_fusion(view, cand).method == "rgbd-fusion+mirror+wrist"  # the default: a 10 cm box is mirrored
    grown = np.ptp(both.points[:, :2], 0) - np.ptp(alone.points[:, :2], 0)
    assert (grown > 0.01).all() and (np.ptp(both.points[:, :2], 0) < 0.12).all()  # the far box stayed out
    assert np.abs(both.points[:, 2] - 0.1).max() < 0.01  # no table point


def _cylinder_view(far_right: bool = False):
    """A camera 1 m in front of a vertical cylinder (radius 5 cm, 10 cm tall, world z up) looking along +y; the
    cloud is the half it sees. ``far_right``: the depth image shows far background right of the image centre."""
    from types import SimpleNamespace

    T = np.array([[1.0, 0, 0, 0], [0, 0, -1, 0], [0, 1, 0, 1], [0, 0, 0, 1]])  # world -> camera
    a, z = np.meshgrid(np.linspace(np.pi * 1.05, np.pi * 1.95, 40), np.linspace(0.0, 0.1, 10))
    P = np.stack([0.05 * np.cos(a), 0.05 * np.sin(a), z], -1).reshape(-1, 3)  # y < 0: the camera side
    depth = np.full((H, W), 2.0, np.float32)
    cam = P @ T[:3, :3].T + T[:3, 3]
    u = np.floor(K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]).astype(int)
    v = np.floor(K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]).astype(int)
    for uu, vv, d in zip(u, v, cam[:, 2], strict=True):
        depth[vv, uu] = min(depth[vv, uu], d) if depth[vv, uu] < 2 else d
    if far_right:
        depth[:, 33:] = 2.0
    return SimpleNamespace(K=K, T_world=T, depth=depth[None]), P


def test_mirror_completes_the_unseen_back_of_a_round_object_where_the_image_allows():
    from mindvla.supervision.reconstruct import mirror_points

    view, P = _cylinder_view()
    Q = mirror_points(view, P, 0)
    assert len(Q) >= 0.9 * len(P) and (Q[:, 1] > 0).all()  # the back, hidden behind the front (silhouette pixels
    # whose nearest cloud point projected elsewhere show the 2 m background: those few are dropped)
    both = np.concatenate([P, Q])
    assert np.abs(both[:, :2].mean(0)).max() < 0.005  # centred on the axis
    assert np.allclose(np.linalg.norm(Q[:, :2], axis=1), 0.05, atol=0.002)
    view, P = _cylinder_view(far_right=True)  # right of centre the camera sees 2 m away: free space
    Q = mirror_points(view, P, 0)
    assert 0.3 * len(P) < len(Q) < 0.6 * len(P) and (Q[:, 0] < 0.01).all()


def test_a_hand_sized_object_standing_on_the_table_reaches_down_to_it():
    """Seen from straight above, a 6 cm box 4 cm tall shows its top face only: the table plane under it (fitted to
    the same depth) closes its hull at the table, 4 cm below; a box on a 10 cm stand is left as seen."""
    from types import SimpleNamespace

    from mindvla.supervision.reconstruct import SUPPORT_MAX_M, support_points

    Kt = np.array([[64.0, 0, 32], [0, 64.0, 32], [0, 0, 1]])
    T = np.eye(4)  # world -> camera: 1 m above the table (z = 0), looking straight down
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = -T[:3, :3] @ np.array([0.0, 0.0, 1.0])
    depth = np.ones((1, H, W), np.float32)
    view = SimpleNamespace(K=Kt, T_world=T, depth=depth, robot=np.zeros((1, H, W), bool))
    xy = np.stack(np.meshgrid(np.linspace(-0.03, 0.03, 5), np.linspace(-0.03, 0.03, 5)), -1).reshape(-1, 2)
    top = np.column_stack([xy, np.full(len(xy), 0.04)])
    Q = support_points(view, top)
    assert len(Q) == len(top) and np.allclose(Q[:, :2], top[:, :2]) and np.allclose(Q[:, 2], 0.0, atol=1e-3)
    assert SUPPORT_MAX_M < 0.1 and len(support_points(view, top + (0, 0, 0.1))) == 0
