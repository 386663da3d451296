"""Class-agnostic objects from RGB-D: what stands on the table, found without the simulator's labels.

Inputs are what a robot has: the agentview's depth per key frame, the camera's calibration (K, world ->
camera) and the robot's own body mask (its kinematic model at its joint state, ``obs/agentview_robot_mask``).
No instance id, object name, pose or mesh of the simulator is read. Per demo:

1. **Table plane**: RANSAC (scikit-learn) of height z on (x, y) over the first key frame's world points, robot
   excluded; the plane with the most inliers within ``PLANE_TOL`` is the table.
2. **Objects**: per key frame, the points between ``MIN_HEIGHT`` and ``MAX_HEIGHT`` above the plane, over the
   table's extent, robot excluded, clustered by DBSCAN in 3-D (``EPS`` metres); clusters of fewer than
   ``MIN_POINTS`` pixels are dropped.
3. **Tracks**: clusters of consecutive key frames are linked by the Hungarian assignment (SciPy) on
   ``1 - IoU`` of their masks plus their centroid distance in units of ``LINK_M``; a cluster no track takes
   starts a new one. A held object moves with the hand: a track whose centroid was within ``HOLD_M`` of the
   end effector while the gripper was closed (in its last key frame and in this one) is linked at its
   centroid moved by the end effector's displacement; and a track the end effector touched (nearest point
   within ``GRIP_M``) links to a cluster it touches now at no distance cost when the gripper was closed in
   either key frame (a grasp, a carry, a release), however far the visible centroid moved (a tall bottle
   lifted by its neck, half hidden by the fingers). Then a track that never shares a key frame with an
   earlier one and starts, within ``STITCH_GAP`` key frames of a sighting of it, mostly inside that sighting's
   mask is joined to it (an object lost behind the arm for a moment, seen again only in part). A track born
   while the gripper is closed, touched by the hand at birth, continues the track nearest the end effector
   (centroid within ``HOLD_M``) when that closed spell began (``_regrasp``): the object the hand grasped, lost
   under the fingers and seen again lifted (a bowl picked up a second time). A cluster the closed hand touches
   that also holds most of another track's last sighting, unmoved, is split first (``_separate_merged``): that
   track's unmoved surface goes back to it, the rest is the held object (a mug set into the microwave). A
   cluster in which two tracks are seen again, one of them an object the hand picked up, is split between them
   (``_split_shared``: what never moved keeps its unmoved surface): a moka pot set down on the stove stays its
   own track after the hand let go. A track is a candidate: its masks per key frame (empty where it was not
   seen), named ``object#<j>``; its segmentation score is the share of key frames it was seen in.

4. **Positions that occlusion does not move**: a track's position in key frame k is its reference centroid
   (the frame where it shows most pixels, among the first quarter) plus the mean offset of the 20% of its
   points farthest from their nearest reference points. The arm hiding half a plate takes points away and
   leaves the position where it was; a bowl lifted 10 cm moves every point away from the reference cloud;
   an opened drawer moves the points of its front, not those of its cabinet.

Interaction cues (the object that moves with the closed gripper) are ranked by ``rank.motion_scores`` from
these positions, as for every other candidate source.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

PLANE_TOL = 0.01  # m: RANSAC inlier distance to the table plane
MIN_HEIGHT = 0.008  # m above the plane: lower points are the table itself
MAX_HEIGHT = 0.45  # m above the plane: higher points are not on the table (walls, the robot's base)
EPS = 0.03  # m: DBSCAN neighbourhood (about two 64² agentview pixels at a metre)
MIN_POINTS = 4  # pixels a cluster needs in a key frame
LINK_M = 0.05  # m: centroid distance that costs as much as no mask overlap when linking tracks
MAX_LINK_COST = 1.5  # links costing more start a new track
COLOUR_M = 0.0  # m per unit RGB distance in the clustering (0: depth alone)
GRIP_M = 0.05  # m: a cluster whose nearest point is this close to the end effector is touched (held if closed)
STITCH_GAP = 4  # key frames: a track starting this soon after another ended may continue it
STITCH_PX = 2  # pixels of slack around where the other was last seen
HOLD_M = 0.08  # m: a track this close to the closed gripper's end effector moves with it when linking
ATTACH_M = 0.045  # m: two tracks this close in every key frame both are seen in ...
RIGID_M = 0.02  # m: ... whose centroid offset varies less than this are parts of one rigid body
LIFT_M = 0.04  # m: a held track raised this far above its first sighting was picked up (a drawer front is not)
SAME_M = 0.015  # m: a pixel whose world point moved less than this between two key frames shows the same surface
MOVING_SHARE = 0.2  # a track's motion is the mean offset of its points that moved most (this share)


@dataclass
class Plane:
    """z = a x + b y + c in world coordinates (metres) and the table's (x, y) extent."""

    a: float
    b: float
    c: float
    lo: np.ndarray  # [2] min (x, y) of the inliers
    hi: np.ndarray  # [2] max (x, y)
    inliers: int

    def height(self, pts: np.ndarray) -> np.ndarray:
        """Height of points [N, 3] above the plane (m, along z)."""
        return pts[:, 2] - (self.a * pts[:, 0] + self.b * pts[:, 1] + self.c)

    def over_table(self, pts: np.ndarray, margin: float = 0.02) -> np.ndarray:
        return np.all((pts[:, :2] >= self.lo - margin) & (pts[:, :2] <= self.hi + margin), axis=1)


def unproject(x: np.ndarray, y: np.ndarray, z: np.ndarray, K: np.ndarray, T_world: np.ndarray) -> np.ndarray:
    """Image positions (x, y: pixel i spans [i, i + 1)) at z-depth z -> world points [..., 3] (NaN where z <= 0)."""
    z = np.asarray(z, np.float64)
    cam = np.stack([(x - K[0, 2]) / K[0, 0] * z, (y - K[1, 2]) / K[1, 1] * z, z], -1)
    R, t = T_world[:3, :3], T_world[:3, 3]
    pts = (cam - t) @ R  # R^T (p - t)
    pts[z <= 0] = np.nan
    return pts


def back_project(depth: np.ndarray, K: np.ndarray, T_world: np.ndarray) -> np.ndarray:
    """[H, W] z-depth -> [H, W, 3] world points of the pixel centres (NaN where depth is 0)."""
    H, W = depth.shape
    v, u = np.mgrid[0:H, 0:W]
    return unproject(u + 0.5, v + 0.5, depth, K, T_world)


def table_plane(depth: np.ndarray, robot: np.ndarray | None, K: np.ndarray, T_world: np.ndarray) -> Plane:
    """The table plane of one frame: ``fit_table`` over its back-projected depth, the robot's pixels left out."""
    points = back_project(depth, K, T_world)
    return fit_table(points.reshape(-1, 3) if robot is None else points[~np.asarray(robot, bool)])


def fit_table(points: np.ndarray, seed: int = 0) -> Plane:
    """RANSAC plane z = f(x, y) over world points [N, 3] (finite)."""
    from sklearn.linear_model import LinearRegression, RANSACRegressor

    pts = points[np.isfinite(points).all(1)]
    if len(pts) < 10:
        raise ValueError("too few depth points to fit the table plane")
    r = RANSACRegressor(LinearRegression(), residual_threshold=PLANE_TOL, random_state=seed, max_trials=200)
    r.fit(pts[:, :2], pts[:, 2])
    inl = r.inlier_mask_
    (a, b), c = r.estimator_.coef_, float(r.estimator_.intercept_)
    return Plane(float(a), float(b), c, pts[inl, :2].min(0), pts[inl, :2].max(0), int(inl.sum()))


def frame_clusters(points: np.ndarray, robot: np.ndarray, plane: Plane, rgb: np.ndarray | None = None,
                   colour_m: float = 0.0) -> list[np.ndarray]:
    """Pixel masks [H, W] bool of the objects standing on the table in one frame; with ``rgb`` [H, W, 3] (uint8)
    and ``colour_m`` > 0 the clustering also reads colour: an RGB distance of 1 (of [0, 1]^3) counts as
    ``colour_m`` metres, so that touching objects of different colours come apart."""
    H, W = robot.shape
    flat = points.reshape(-1, 3)
    ok = np.isfinite(flat).all(1) & ~robot.reshape(-1)
    idx = np.flatnonzero(ok)
    if len(idx) == 0:
        return []
    p = flat[idx]
    h = plane.height(p)
    keep = (h > MIN_HEIGHT) & (h < MAX_HEIGHT) & plane.over_table(p)
    idx, p = idx[keep], p[keep]
    if len(idx) < MIN_POINTS:
        return []
    if rgb is not None and colour_m > 0:
        p = np.concatenate([p, colour_m * rgb.reshape(-1, 3)[idx].astype(np.float64) / 255.0], 1)
    labels = eps_components(p, EPS)
    out = []
    for lab in np.unique(labels[labels >= 0]):
        sel = idx[labels == lab]
        if len(sel) >= MIN_POINTS:
            m = np.zeros(H * W, bool)
            m[sel] = True
            out.append(m.reshape(H, W))
    return out


def eps_components(points: np.ndarray, eps: float) -> np.ndarray:
    """DBSCAN labels with ``min_samples=2`` ([N] int, -1 noise): the connected components of the graph joining
    points at most ``eps`` apart, singletons as noise, numbered by their first point as DBSCAN finds them.
    Written with scipy because sklearn's estimator spends 5 ms a key frame on its checks and parallel query."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    n = len(points)
    if n == 0:
        return np.zeros(0, int)
    pairs = cKDTree(points).query_pairs(eps, output_type="ndarray").reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs), bool), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    comp = connected_components(graph, directed=False)[1]
    size = np.bincount(comp)
    first = np.full(len(size), n)
    np.minimum.at(first, comp, np.arange(n))  # each component's first point
    first[size == 1] = n  # singletons after every cluster
    label = np.empty(len(size), int)
    label[np.argsort(first, kind="stable")] = np.arange(len(size))
    out = label[comp]
    out[size[comp] == 1] = -1
    return out


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (0 when both are empty)."""
    u = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / u) if u else 0.0


def _centroid(points: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Per-axis median of the mask's finite points: ``np.nanmedian(points[mask], axis=0)``, which runs a masked
    array for fewer than 600 points (10x slower: most of ``track_objects``' time), written per column."""
    p = points[mask]
    nan = np.isnan(p)
    if not nan.any():
        return np.median(p, axis=0)
    return np.array([np.median(c[~n]) if not n.all() else np.nan for c, n in zip(p.T, nan.T)])


def _frame_points(depth: np.ndarray, K: np.ndarray, T_world: np.ndarray, points: np.ndarray | None
                  ) -> list[np.ndarray] | np.ndarray:
    return [back_project(d, K, T_world) for d in depth] if points is None else points


def track_objects(depth: np.ndarray, robot: np.ndarray, K: np.ndarray, T_world: np.ndarray,
                  rgb: np.ndarray | None = None, colour_m: float = 0.0, ee: np.ndarray | None = None,
                  closed: np.ndarray | None = None, points: np.ndarray | None = None
                  ) -> tuple[list[np.ndarray], Plane]:
    """Object tracks over key frames: a list of [F, H, W] bool masks (see the module docstring); ``rgb``
    [F, H, W, 3] and ``colour_m``: colour-aware clustering (``frame_clusters``); ``ee`` [F, 3] (world) and
    ``closed`` [F] bool: the end effector and gripper per key frame, which carry held tracks when linking;
    ``points`` [F, H, W, 3]: ``back_project`` of every frame when the caller has it."""
    from scipy.optimize import linear_sum_assignment

    F, H, W = depth.shape
    points = _frame_points(depth, K, T_world, points)
    plane = table_plane(depth[0], robot[0], K, T_world)
    tracks: list[dict] = []  # {"masks": {k: mask}, "last": mask, "centroid": xyz, "seen": k, "touched": bool}
    for k in range(F):
        clusters = frame_clusters(points[k], robot[k], plane, None if rgb is None else rgb[k], colour_m)
        alive = [t for t in tracks if k - t["seen"] <= 3]
        clusters = _separate_merged(clusters, alive, points, k, ee, closed, plane)
        clusters = _split_shared(clusters, alive, points, k, ee, closed, plane)
        cents = [_centroid(points[k], m) for m in clusters]
        grip = _gripped(points[k], clusters, ee, closed, k)
        taken = set()
        if alive and clusters:
            cost = np.array([[_link_cost(t, m, c, g, ee, closed, k) for m, c, g in zip(clusters, cents, grip)]
                             for t in alive])
            rows, cols = linear_sum_assignment(cost)
            for r, c in zip(rows, cols):
                if cost[r, c] <= MAX_LINK_COST:
                    t = alive[r]
                    t["masks"][k], t["last"], t["centroid"], t["seen"] = clusters[c], clusters[c], cents[c], k
                    t["touched"] = grip[c]
                    taken.add(c)
        for c, (m, cen) in enumerate(zip(clusters, cents)):
            if c not in taken:
                tracks.append({"masks": {k: m}, "last": m, "centroid": cen, "seen": k, "touched": grip[c]})
    out = []
    for t in _regrasp(_stitch(tracks), points, ee, closed):
        masks = np.zeros((F, H, W), bool)
        for k, m in t["masks"].items():
            masks[k] = m
        out.append(masks)
    return out, plane


def _separate_merged(clusters: list[np.ndarray], alive: list[dict], points: list[np.ndarray], k: int,
                     ee: np.ndarray | None, closed: np.ndarray | None, plane: Plane) -> list[np.ndarray]:
    """Split a cluster the closed hand touches that also holds most of the last sighting of another track larger
    than the one the hand carries (held, and lifted ``LIFT_M`` above its first sighting): the carried object set into
    or onto another (a mug into the microwave, a bowl onto the plate) clusters with it in depth. The pixels
    showing that track's surface where it was (world point within ``SAME_M`` of its last sighting's at the
    same pixel) go back to it, the rest stays the carried object's."""
    if ee is None or closed is None or not closed[k] or not alive:
        return clusters

    # held now, and lifted off where it stood since (not a static or sliding part)
    held = [t for t in alive if t["touched"] and closed[t["seen"]] and _lifted(t, points, closed, plane)]
    if not held:
        return clusters
    out = []
    for m, touched in zip(clusters, _gripped(points[k], clusters, ee, closed, k), strict=True):
        if not touched:
            out.append(m)
            continue
        split = None
        for t in alive:
            last = t["last"]
            if any(t is h for h in held) or last.sum() <= max(h["last"].sum() for h in held):
                continue  # only what the held object is set into or onto: larger than it
            same = m & _unmoved(t, points, k)
            if same.sum() >= 0.5 * last.sum() and (m & ~same).sum() >= MIN_POINTS:
                split = (same, m & ~same)
                break
        out.extend(split if split is not None else [m])
    return out


def _unmoved(t: dict, points: list[np.ndarray], k: int) -> np.ndarray:
    """[H, W] bool: the pixels of ``t``'s last sighting whose world point in key frame ``k`` is within ``SAME_M`` of
    the one there then (the same surface, unmoved)."""
    moved = np.linalg.norm(np.nan_to_num(points[k] - points[t["seen"]], nan=1e6), axis=-1)
    return t["last"] & (moved < SAME_M)


def _lifted(t: dict, points: list[np.ndarray], closed: np.ndarray, plane: Plane) -> bool:
    """The hand picked ``t`` up at some point: touched with the gripper closed, its centroid ``LIFT_M`` above its
    first sighting (cached on the track once true)."""
    if not t.get("lifted") and t["touched"] and closed[t["seen"]]:
        z = [plane.height(_centroid(points[j], m)[None])[0] for j, m in sorted(t["masks"].items())]
        t["lifted"] = bool(np.nanmax(z) - z[0] > LIFT_M)
    return bool(t.get("lifted"))


def _split_shared(clusters: list[np.ndarray], alive: list[dict], points: list[np.ndarray], k: int,
                  ee: np.ndarray | None, closed: np.ndarray | None, plane: Plane) -> list[np.ndarray]:
    """Split a cluster in which two or more tracks are seen again, one of them an object the hand picked up
    (``_lifted``), none of them held by the closed hand (``_separate_merged``'s case): a track is seen again in a
    cluster when half its last sighting's points lie within ``SAME_M`` of the cluster's. A track never picked
    up keeps its unmoved surface (a pixel whose world point is within ``SAME_M`` of its last sighting's at that
    pixel); the rest goes to the picked-up track with the nearest point. A moka pot set down on the stove stays
    its own track after the hand let go, the stove keeps what is still the stove."""
    from scipy.spatial import cKDTree

    if ee is None or closed is None or len(alive) < 2:
        return clusters
    lifted = [_lifted(t, points, closed, plane) for t in alive]  # every track's flag, not the first one's
    if not any(lifted):
        return clusters
    clouds = []
    for t in alive:
        p = points[t["seen"]][t["last"]]
        clouds.append(p[np.isfinite(p).all(1)])
    out = []
    for m in clusters:
        q = points[k][m]
        tree = cKDTree(q)
        claim = [j for j, c in enumerate(clouds) if len(c) and (tree.query(c)[0] < SAME_M).mean() >= 0.5]
        picked = [j for j in claim if lifted[j]]
        held = closed[k] and any(alive[j]["touched"] and closed[alive[j]["seen"]] for j in claim)
        if len(claim) < 2 or not picked or held:
            out.append(m)
            continue
        parts = []
        rest = m.copy()
        for j in claim:
            if j in picked:
                continue
            same = rest & _unmoved(alive[j], points, k)
            if same.sum() >= MIN_POINTS:
                parts.append(same)
                rest &= ~same
        idx = np.flatnonzero(rest.reshape(-1))
        if len(idx):
            lab = np.stack([cKDTree(clouds[j]).query(points[k].reshape(-1, 3)[idx])[0] for j in picked]).argmin(0)
            for i in range(len(picked)):
                part = np.zeros(m.size, bool)
                part[idx[lab == i]] = True
                if part.sum() >= MIN_POINTS:
                    parts.append(part.reshape(m.shape))
        out.extend(parts if len(parts) >= 2 else [m])
    return out


def _link_cost(t: dict, m: np.ndarray, c: np.ndarray, gripped: bool, ee: np.ndarray | None,
               closed: np.ndarray | None, k: int) -> float:
    """Cost of linking track ``t`` to the cluster ``m`` (centroid ``c``) of key frame ``k``: ``1 - IoU`` plus the
    distance to where ``t`` is expected (``_carried``) in units of ``LINK_M``; ``1 - IoU`` alone when the end
    effector touched both while the gripper was closed in one of the two key frames (a grasp, a carry, a
    release: what the hand holds stays that object however far its visible centroid moved)."""
    unlike = 1.0 - mask_iou(t["last"], m)
    if t["touched"] and gripped and closed is not None and (closed[t["seen"]] or closed[k]):
        return unlike
    return unlike + float(np.linalg.norm(_carried(t, ee, closed, k) - c) / LINK_M)


def _stitch(tracks: list[dict]) -> list[dict]:
    """Join a track to an earlier one it never shares a key frame with, when it starts within ``STITCH_GAP`` key
    frames after a sighting of that one and mostly inside it (``STITCH_PX`` pixels of slack): one object lost for
    a moment behind the arm, or seen again only in part."""
    import cv2

    kernel = np.ones((2 * STITCH_PX + 1, 2 * STITCH_PX + 1), np.uint8)
    out: list[dict] = []
    for b in sorted(tracks, key=lambda t: min(t["masks"])):
        start = min(b["masks"])
        first = b["masks"][start]
        best, share = None, 0.0
        for a in out:
            before = [k for k in a["masks"] if start - STITCH_GAP <= k < start]
            if not before or set(a["masks"]) & set(b["masks"]):
                continue
            grown = cv2.dilate(a["masks"][max(before)].astype(np.uint8), kernel).astype(bool)
            s = float((first & grown).sum() / max(1, first.sum()))
            if s > share:
                best, share = a, s
        if best is not None and share >= 0.5:
            best["masks"].update(b["masks"])
        else:
            out.append(b)
    return out


def _regrasp(tracks: list[dict], points: list[np.ndarray], ee: np.ndarray | None, closed: np.ndarray | None
             ) -> list[dict]:
    """Join a track born in a closed-gripper spell and touched by the hand at birth to the track whose centroid
    was nearest the end effector (within ``HOLD_M``) in the spell's first key frame (its last sighting at or before
    it, at most ``STITCH_GAP`` key frames earlier): the object grasped there, lost under the fingers and seen again
    lifted. Masks of a key frame both show are united."""
    if ee is None or closed is None:
        return tracks
    out: list[dict] = []
    for b in sorted(tracks, key=lambda t: min(t["masks"])):
        s = min(b["masks"])
        a0 = s
        while a0 > 0 and closed[a0 - 1]:
            a0 -= 1
        touched = closed[s] and _gripped(points[s], [b["masks"][s]], ee, closed, s)[0]
        best, dist = None, HOLD_M
        if touched and s > 0:
            for a in out:
                seen = [k for k in a["masks"] if a0 - STITCH_GAP <= k <= a0 and k < s]
                if not seen:
                    continue
                c = _centroid(points[max(seen)], a["masks"][max(seen)])
                d = float(np.linalg.norm(c - ee[a0]))
                if d < dist:
                    best, dist = a, d
        if best is None:
            out.append(b)
            continue
        for k, m in b["masks"].items():
            best["masks"][k] = best["masks"][k] | m if k in best["masks"] else m
    return out


def _gripped(points: np.ndarray, clusters: list[np.ndarray], ee: np.ndarray | None, closed: np.ndarray | None,
             k: int) -> list[bool]:
    """Per cluster of key frame ``k``: the end effector touches it (nearest point within ``GRIP_M``). What the
    closed gripper held at its last sighting and a cluster the end effector touches now are one object, however
    far the object's visible centroid moved (a tall bottle lifted by its neck), also in the key frame the
    gripper lets go of it."""
    if ee is None or closed is None:
        return [False] * len(clusters)
    return [bool(np.nanmin(np.linalg.norm(points[m] - ee[k], axis=1)) < GRIP_M) for m in clusters]


def _carried(track: dict, ee: np.ndarray | None, closed: np.ndarray | None, k: int) -> np.ndarray:
    """Where ``track`` is expected in key frame ``k``: moved with the end effector if the closed gripper held
    it (within ``HOLD_M`` at its last sighting, closed then and now), else where it was."""
    c, j = track["centroid"], track["seen"]
    if ee is None or closed is None or not (closed[j] and closed[k]):
        return c
    if not np.isfinite(c).all() or np.linalg.norm(c - ee[j]) > HOLD_M:
        return c
    return c + (ee[k] - ee[j])


def rigid_parts(depth: np.ndarray, K: np.ndarray, T_world: np.ndarray, masks: np.ndarray,
                others: list[np.ndarray], points: np.ndarray | None = None) -> list[int]:
    """Indices of the tracks in ``others`` ([F, H, W] masks each) that are rigidly joined to the track ``masks``:
    seen together in at least half the key frames the rarer of the two is seen in (4 at least), never further
    apart than ``ATTACH_M`` (nearest points) and with an offset between their centroids that varies by less than
    ``RIGID_M``: a stove's knob and its body, which the clustering cut apart where a gap in depth runs between
    them. Objects that only stand side by side come apart once one is moved. ``points`` as in ``track_objects``."""
    from scipy.spatial import cKDTree

    F = len(masks)
    points = _frame_points(depth, K, T_world, points)

    def part(m: np.ndarray, k: int) -> np.ndarray:
        p = points[k][m[k]]
        return p[np.isfinite(p).all(1)]

    seen = masks.reshape(F, -1).sum(1) >= MIN_POINTS
    out = []
    for j, o in enumerate(others):
        o_seen = o.reshape(F, -1).sum(1) >= MIN_POINTS
        both = np.flatnonzero(seen & o_seen)
        if len(both) < max(4, 0.5 * min(seen.sum(), o_seen.sum())):
            continue
        offsets, near = [], True
        for k in both:
            p, q = part(masks, k), part(o, k)
            if len(p) < MIN_POINTS or len(q) < MIN_POINTS or cKDTree(q).query(p)[0].min() > ATTACH_M:
                near = False
                break
            offsets.append(np.median(p, 0) - np.median(q, 0))
        if near and np.linalg.norm(np.array(offsets) - np.median(offsets, 0), axis=1).max() < RIGID_M:
            out.append(j)
    return out


def track_positions(depth: np.ndarray, masks: np.ndarray, K: np.ndarray, T_world: np.ndarray,
                    points: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """([F, 3] position, [F] valid) of one track (see the module docstring, step 4); ``points`` as in
    ``track_objects``."""
    from scipy.spatial import cKDTree

    F = len(masks)
    points = _frame_points(depth, K, T_world, points)
    area = masks.reshape(F, -1).sum(1)
    early = max(1, F // 4)
    seen = np.flatnonzero(area >= MIN_POINTS)
    pos, valid = np.zeros((F, 3)), np.zeros(F, bool)
    if len(seen) == 0:
        return pos, valid
    first = seen[seen < seen[0] + early]
    ref_k = int(first[np.argmax(area[first])])
    ref = points[ref_k][masks[ref_k]]
    ref = ref[np.isfinite(ref).all(1)]
    if len(ref) == 0:
        return pos, valid
    tree, centre = cKDTree(ref), np.median(ref, 0)
    for k in seen:
        p = points[k][masks[k]]
        p = p[np.isfinite(p).all(1)]
        if len(p) == 0:
            continue
        _, nn = tree.query(p)
        off = p - ref[nn]
        mag = np.linalg.norm(off, axis=1)
        moving = mag >= np.quantile(mag, 1.0 - MOVING_SHARE)  # a drawer front moves, its cabinet does not
        pos[k], valid[k] = centre + off[moving].mean(0), True
    return pos, valid
