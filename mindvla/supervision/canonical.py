"""Canonical views of a target mesh: a pose-, position- and size-free rendering (the seed's §III-B).

1. **Centre** at the area-weighted surface centroid (exact triangle integrals, so open meshes work).
2. **Scale** so the farthest vertex lies on the unit sphere.
3. **Rotate** to the principal axes of the area-weighted second moment (largest variance first). The
   sign of the first two axes is fixed so the third moment ``∫ (x·e)^3 dA`` is positive; the third axis
   is their cross product, so the frame is a proper rotation and the views show the object, not its
   mirror image. Objects symmetric about an axis keep an arbitrary but deterministic sign there.
4. **Render** three orthographic views, looking down each axis from its positive side (view k has image
   axes e_{k+1} (right) and e_{k+2} (up), both spanning [-1, 1]): RGB (vertex colours, Lambert shading
   by |n·view|), depth (distance from the plane x_k = 1, in unit-sphere units, 0 outside), mask.

The rasteriser is a vectorised numpy z-buffer: no OpenGL.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

VIEW_SIZE = 224


@dataclass
class CanonicalFrame:
    """x_canonical = R @ (x - centre) * scale."""

    centre: np.ndarray  # [3]
    scale: float
    R: np.ndarray  # [3, 3] rows are the principal axes

    def apply(self, pts: np.ndarray) -> np.ndarray:
        return (np.asarray(pts, np.float64) - self.centre) @ self.R.T * self.scale

    def to_dict(self) -> dict:
        return {"centre": self.centre.tolist(), "scale": float(self.scale), "R": self.R.tolist()}


def _tri_moments(tris: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-triangle area [F], centroid [F,3] of triangles [F,3,3]."""
    a, b, c = tris[:, 0], tris[:, 1], tris[:, 2]
    area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
    return area, (a + b + c) / 3.0, np.cross(b - a, c - a)


def canonical_frame(vertices: np.ndarray, faces: np.ndarray) -> CanonicalFrame:
    """Centre, scale and principal axes of a triangle mesh (see the module docstring)."""
    v = np.asarray(vertices, np.float64)
    tris = v[np.asarray(faces)]
    area, cen, _ = _tri_moments(tris)
    total = area.sum()
    if total <= 0:
        raise ValueError("mesh has zero surface area")
    centre = (area[:, None] * cen).sum(0) / total
    t = tris - centre
    # exact second moment: ∫ x x^T dA = A/12 (Σ v_i v_i^T + (Σ v_i)(Σ v_i)^T)
    s = t.sum(1)
    cov = (np.einsum("f,fij,fik->jk", area, t, t) + np.einsum("f,fj,fk->jk", area, s, s)) / 12.0 / total
    w, vecs = np.linalg.eigh(cov)
    axes = vecs[:, np.argsort(-w)].T  # rows, largest variance first
    for k in range(2):
        f = t @ axes[k]  # [F, 3] values at the corners
        # exact ∫ f^3 dA = A/10 * h3(f_a, f_b, f_c) (complete homogeneous polynomial of degree 3)
        fa, fb, fc = f[:, 0], f[:, 1], f[:, 2]
        h3 = (fa**3 + fb**3 + fc**3 + fa * fa * (fb + fc) + fb * fb * (fa + fc) + fc * fc * (fa + fb) + fa * fb * fc)
        m3 = float((area * h3).sum() / 10.0 / total)
        if m3 < 0:
            axes[k] = -axes[k]
    axes[2] = np.cross(axes[0], axes[1])
    radius = float(np.linalg.norm(v - centre, axis=1).max())
    return CanonicalFrame(centre, 1.0 / max(radius, 1e-12), axes)


def _raster(v2: np.ndarray, depth: np.ndarray, faces: np.ndarray, size: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Z-buffer: pixel coords v2 [V,2] (x right, y down), per-vertex depth [V]; nearest face wins.

    Returns depth [S,S] (inf where empty), face index [S,S] (-1), barycentrics [S,S,3].
    """
    tri = v2[faces]  # [F,3,2]
    lo = np.clip(np.floor(tri.min(1)).astype(int), 0, size - 1)
    hi = np.clip(np.ceil(tri.max(1)).astype(int), 0, size - 1)
    w = hi[:, 0] - lo[:, 0] + 1
    h = hi[:, 1] - lo[:, 1] + 1
    n = w * h
    keep = n > 0
    fidx = np.repeat(np.nonzero(keep)[0], n[keep])
    start = np.repeat(np.cumsum(n[keep]) - n[keep], n[keep])
    k = np.arange(fidx.size) - start
    px = lo[fidx, 0] + k % w[fidx]
    py = lo[fidx, 1] + k // w[fidx]
    # barycentrics as per-face affine functions of the pixel centre: l_i = A_i x + B_i y + C_i
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    den = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    ok_f = np.abs(den) > 1e-12
    den = np.where(ok_f, den, 1.0)
    A1, B1 = (b[:, 1] - c[:, 1]) / den, (c[:, 0] - b[:, 0]) / den
    A2, B2 = (c[:, 1] - a[:, 1]) / den, (a[:, 0] - c[:, 0]) / den
    C1, C2 = -A1 * c[:, 0] - B1 * c[:, 1], -A2 * c[:, 0] - B2 * c[:, 1]
    coef = np.stack([A1, B1, C1, A2, B2, C2], 1).astype(np.float32)[fidx]  # [N, 6]
    x = (px + 0.5).astype(np.float32)
    y = (py + 0.5).astype(np.float32)
    l1 = coef[:, 0] * x + coef[:, 1] * y + coef[:, 2]
    l2 = coef[:, 3] * x + coef[:, 4] * y + coef[:, 5]
    l3 = 1 - l1 - l2
    eps = -1e-5
    inside = ok_f[fidx] & (l1 >= eps) & (l2 >= eps) & (l3 >= eps)
    fidx, px, py = fidx[inside], px[inside], py[inside]
    bary = np.stack([l1[inside], l2[inside], l3[inside]], -1).astype(np.float64)
    z = (bary * depth[faces[fidx]]).sum(1)
    pix = py * size + px
    zmin, zmax = float(z.min(initial=0.0)), float(z.max(initial=1.0))
    key = pix + (z - zmin) / (zmax - zmin + 1e-9) * 0.999  # one sort: by pixel, then nearest first
    order = np.argsort(key, kind="stable")
    pix, z, fidx, bary = pix[order], z[order], fidx[order], bary[order]
    first = np.ones(pix.size, bool)
    first[1:] = pix[1:] != pix[:-1]
    zbuf = np.full(size * size, np.inf)
    fbuf = np.full(size * size, -1, np.int64)
    bbuf = np.zeros((size * size, 3))
    zbuf[pix[first]] = z[first]
    fbuf[pix[first]] = fidx[first]
    bbuf[pix[first]] = bary[first]
    return zbuf.reshape(size, size), fbuf.reshape(size, size), bbuf.reshape(size, size, 3)


def render_views(vertices: np.ndarray, faces: np.ndarray, colors: np.ndarray | None = None,
                 size: int = VIEW_SIZE) -> dict[str, np.ndarray]:
    """Three orthographic views of an already-canonical mesh (unit sphere, principal axes = x, y, z).

    ``colors``: per-vertex RGB(A) uint8 [V, 3|4] (grey if None). Returns rgb [3,S,S,3] uint8,
    depth [3,S,S] float32 (distance from the plane x_k = 1; 0 where empty), mask [3,S,S] bool.
    """
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    col = np.full((len(v), 3), 180.0) if colors is None else np.asarray(colors, np.float64)[:, :3]
    tri = v[f]
    normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    normals /= np.maximum(np.linalg.norm(normals, axis=1, keepdims=True), 1e-12)
    rgb = np.zeros((3, size, size, 3), np.uint8)
    depth = np.zeros((3, size, size), np.float32)
    mask = np.zeros((3, size, size), bool)
    for k in range(3):
        u, w = (k + 1) % 3, (k + 2) % 3
        px = (v[:, u] + 1) * 0.5 * size
        py = (1 - v[:, w]) * 0.5 * size  # up is +e_w
        d = 1.0 - v[:, k]
        z, fb, bary = _raster(np.stack([px, py], -1), d, f, size)
        m = fb >= 0
        c = (bary[m][:, :, None] * col[f[fb[m]]]).sum(1)
        shade = 0.35 + 0.65 * np.abs(normals[fb[m], k])
        img = np.zeros((size, size, 3))
        img[m] = c * shade[:, None]
        rgb[k] = np.clip(img, 0, 255).astype(np.uint8)
        depth[k][m] = z[m]
        mask[k] = m
    return {"rgb": rgb, "depth": depth, "mask": mask}


def canonical_views(mesh, size: int = VIEW_SIZE) -> tuple[dict[str, np.ndarray], CanonicalFrame]:
    """Canonicalise a ``trimesh.Trimesh`` (colours from its visual) and render its three views."""
    frame = canonical_frame(mesh.vertices, mesh.faces)
    colors = None
    try:
        vc = mesh.visual.to_color().vertex_colors if mesh.visual.kind == "texture" else mesh.visual.vertex_colors
        colors = np.asarray(vc)
    except (AttributeError, ValueError):
        colors = None
    return render_views(frame.apply(mesh.vertices), mesh.faces, colors, size), frame
