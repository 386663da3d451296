"""Canonical views: the same three views whatever the mesh's pose, position and size."""

from __future__ import annotations

import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from mindvla.supervision.canonical import canonical_frame, canonical_views, render_views


def _asymmetric_mesh() -> trimesh.Trimesh:
    """An L-shaped, coloured, asymmetric object (no symmetry plane), so its frame is unique."""
    a = trimesh.creation.box((1.0, 0.4, 0.3))
    b = trimesh.creation.box((0.3, 0.8, 0.3))
    b.apply_translation((0.35, 0.4, 0.0))
    c = trimesh.creation.icosphere(subdivisions=2, radius=0.18)
    c.apply_translation((-0.4, 0.0, 0.22))
    a.visual.face_colors = (200, 30, 30, 255)
    b.visual.face_colors = (30, 200, 30, 255)
    c.visual.face_colors = (30, 30, 200, 255)
    return trimesh.util.concatenate([a, b, c])


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def test_views_invariant_to_similarity_transform() -> None:
    mesh = _asymmetric_mesh()
    ref, _ = canonical_views(mesh, size=112)
    rng = np.random.default_rng(0)
    for _ in range(5):
        m = mesh.copy()
        T = np.eye(4)
        T[:3, :3] = Rotation.random(random_state=rng).as_matrix() * rng.uniform(0.1, 5.0)
        T[:3, 3] = rng.uniform(-3, 3, 3)
        m.apply_transform(T)
        got, _ = canonical_views(m, size=112)
        for k in range(3):
            assert _iou(ref["mask"][k], got["mask"][k]) > 0.97
            both = ref["mask"][k] & got["mask"][k]
            assert np.median(np.abs(ref["depth"][k][both] - got["depth"][k][both])) < 0.02
            assert np.mean(np.abs(ref["rgb"][k].astype(float) - got["rgb"][k])) < 6.0


def test_frame_properties() -> None:
    mesh = _asymmetric_mesh()
    fr = canonical_frame(mesh.vertices, mesh.faces)
    assert np.allclose(fr.R @ fr.R.T, np.eye(3), atol=1e-9) and np.isclose(np.linalg.det(fr.R), 1.0)
    x = fr.apply(mesh.vertices)
    assert np.isclose(np.linalg.norm(x, axis=1).max(), 1.0)
    # principal axes: variance decreasing along x, y, z
    s = mesh.copy()
    s.vertices = x
    pts, _ = trimesh.sample.sample_surface(s, 20000, seed=0)
    var = pts.var(0)
    assert var[0] > var[1] > var[2]


def test_render_box_depth_and_shape() -> None:
    box = trimesh.creation.box((2.0, 1.0, 0.5))
    v = box.vertices / np.linalg.norm(box.vertices, axis=1).max()
    views = render_views(v, box.faces, size=64)
    assert views["rgb"].shape == (3, 64, 64, 3) and views["depth"].dtype == np.float32
    # view 0 looks down x: the visible face is x = +half-extent, so depth = 1 - x_max everywhere on it
    xmax = v[:, 0].max()
    d = views["depth"][0][views["mask"][0]]
    assert np.allclose(d, 1 - xmax, atol=1e-6)
    # its silhouette spans y (e_1, right) and z (e_2, up): wider than tall
    rows, cols = np.nonzero(views["mask"][0])
    assert (cols.max() - cols.min()) > 1.5 * (rows.max() - rows.min())
    assert not views["mask"][0][0, 0]
