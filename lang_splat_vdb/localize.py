"""Stage 8, localize: group the Gaussians that matched a query into objects, in 3D.

Input: the matches of one query, as arrays indexed like each other: xyz [M, 3] (Gaussian
means), scores [M] (cosine or relevancy), ids [M] (Gaussian ids) and optional weights [M]
(e.g. opacity). Output: a list of `LocalizedObject`, each with a centroid, an axis-aligned
box, an oriented box, its extent and its member ids, in the frame and units of `xyz`.
Best first. NumPy rather than torch: SciPy and scikit-learn (k-d tree, sparse graph
components, DBSCAN, k-means) work on NumPy arrays, and one query's matches (~10k x 3) are
small and live on the CPU anyway; torch tensors are accepted and copied to NumPy.

Frames. Objects come out in the frame of the points that go in: capture-frame points give
capture-frame objects, training-frame points (for the viewer) training-frame objects.
`lang_splat_vdb.reconstruct.DataparserTransform.to_capture` undoes nerfstudio's dataparser
transform (with transforms.json's "applied_transform"). Map the points and *then* localize:
an axis-aligned box in the training frame is not axis-aligned in the capture frame, and
computing the boxes after the mapping also scales the sizes by 1 / scale. (The oriented box alone would map
exactly: centre by the map, axes by A^-1, half extents by 1 / scale.) The derived radius is
measured on the points, so it follows the frame's units by itself.

Methods (`method=`):
- "grid" (default): voxel-grid connected components. Voxels of edge `radius`; occupied voxels
  that touch (26 neighbours: faces, edges, corners) join one object. Points closer than
  `radius` always land in touching voxels, so the objects are unions of DBSCAN's
  (eps=radius, min_samples=1) clusters, and never join points more than 2 * sqrt(3) * radius
  apart without occupied voxels in between. The components, and the nearest-neighbour
  distances behind the derived radius, run in `voxel_kernel` (C: a hashed voxel grid, O(n),
  built on first use) and else in SciPy (sorted voxel keys and connected_components; a k-d
  tree), with the same labels and distances. bench/bench_localize.py, 10k matches, one
  thread, on the 2-core machine: derived radius 2.6 ms + components 0.9 ms with the kernel;
  the whole `localize` with six object descriptions 8.6 ms, where SciPy's way took 1.4x as long
  in turn with it.
- "dbscan": scikit-learn's DBSCAN(eps=radius, min_samples=6). Points it calls noise go.
  80 ms at 10k matches in the same bench, 1.1 s at 100k.
- "hdbscan": scikit-learn's HDBSCAN(min_cluster_size=min_points); needs no radius and copes
  with objects of different densities, but takes 0.39 s at 10k matches and 40 s at 100k.
- "kmeans": exactly `n_objects` objects, or the count in a range (lo, hi) with the best
  silhouette score. Specks (grid components of fewer than min_points Gaussians) are removed
  first so that stray matches do not drag the centres; k-means then splits what is left.

The radius rule (when radius is None): radius = 2.5 x the median distance from a matched
Gaussian to its 5th nearest other match (6 points counting itself: the "minPts = 2 x
dimension" rule for DBSCAN, which the "dbscan" method also uses as min_samples). The median
ignores up to half of the matches being scattered false positives; the factor keeps objects
whose Gaussians are sparser than the median in one piece. The factor comes from the radius
sweep in bench/bench_localize.py (six objects whose spacings differ by 5x to 10x, plus 5%
uniform noise): the grid finds the six objects with ARI >= 0.99 for factors in [1, 3] at 1k
matches, [1.5, 6] at 10k and [2, 8] at 100k; 2.5 is the middle of the range common to all.

Object score. Objects are sorted by `total_score` = sum over members of score x weight: the
matched evidence, which grows with both how well and how much of the object matched. The mean
favours a speck of three stray Gaussians with high scores over the real object; the query
threshold has already removed the weak members, so the sum does not reward weak matches much.
`sort_by` picks the mean, the max or the count instead.

Robust boxes. Stray Gaussians (floaters) stick to objects and stretch their boxes, so boxes
span the [trim, 1 - trim] quantiles of the members' coordinates (per axis of the box; counts,
not weights), with trim = 0.01 by default. In bench/bench_localize.py (10k-point surfaces with
floaters pushed off by |N(0, 10 cm)|), 2% or 5% floaters stretch an untrimmed box by 87-125%;
trim 0.01 brings that to 2% or less (0.005 does not cope with 5% floaters on a box), and costs
0% on a box surface and 2% on an ellipsoid surface without floaters (where few points sit at
the extremes). trim=0 gives the exact hull
of the centres. Centres of Gaussians are not the surface: a box of centres is smaller than the
object by about one Gaussian scale.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import numpy as np

from lang_splat_vdb import voxel_kernel

# SciPy and scikit-learn are imported inside the functions that use them: importing this
# module stays cheap for the callers that only need the dataclass.

Method = Literal["grid", "dbscan", "hdbscan", "kmeans"]
SortBy = Literal["total", "mean", "max", "count"]

# DBSCAN's minPts = 2 * dimension (Sander et al. 1998; Schubert et al. 2017, "DBSCAN
# revisited"): the neighbourhood size behind the derived radius and the dbscan method.
MIN_PTS = 6
# radius = RADIUS_FACTOR * median distance to the (MIN_PTS - 1)-th nearest other match; the
# value comes from the sweep in bench/bench_localize.py (see the module docstring).
RADIUS_FACTOR = 2.5
# The spacing is a median, so a random subset of this many query points (against a tree of
# all matches) estimates it to a few per cent, well inside the plateau of the radius sweep,
# and keeps the query cost flat at any number of matches.
_SPACING_SAMPLE = 512
# Silhouette is O(n^2); score it on this many points (seeded, so the choice is repeatable).
_SILHOUETTE_SAMPLE = 2000


@dataclass(eq=False)
class LocalizedObject:
    """One object found among the matches of a query. Coordinates are in the frame of the xyz
    given to `localize` (the capture frame when it was mapped with
    `reconstruct.DataparserTransform.to_capture`), lengths in its units.

    centroid: [3] mean of the members' xyz weighted by max(score, 0) x weight.
    aabb_min, aabb_max: [3] axis-aligned box of the members (trimmed quantiles, see `trim`).
    obb_center: [3] centre of the oriented box (not the centroid: the box's middle).
    obb_axes: [3, 3] rotation matrix whose *columns* are the box axes (unit, right-handed),
        in order of decreasing weighted variance (PCA). A point is
        obb_center + obb_axes @ local, |local| <= obb_half_extents. This is nerfstudio's
        OrientedBox(R=obb_axes, T=obb_center, S=2 * obb_half_extents).
    obb_half_extents: [3] half sizes along obb_axes' columns.
    extent: [3] aabb_max - aabb_min, the sizes along the frame's x, y and z (width, height,
        depth in that order). Which axis is vertical depends on the frame: nerfstudio's
        training frame is z-up; a capture frame is whatever the capture used. For a size that
        does not depend on the frame, use 2 * obb_half_extents.
    n_gaussians: number of members.
    total_score: sum of score x weight over members (the default sort key).
    mean_score, max_score: of the members' scores (unweighted).
    member_ids: [n_gaussians] int64 Gaussian ids of the members, in input order.
    """

    centroid: np.ndarray
    aabb_min: np.ndarray
    aabb_max: np.ndarray
    obb_center: np.ndarray
    obb_axes: np.ndarray
    obb_half_extents: np.ndarray
    extent: np.ndarray
    n_gaussians: int
    total_score: float
    mean_score: float
    max_score: float
    member_ids: np.ndarray

    @property
    def width(self) -> float:
        """Size along the frame's x axis."""
        return float(self.extent[0])

    @property
    def height(self) -> float:
        """Size along the frame's y axis."""
        return float(self.extent[1])

    @property
    def depth(self) -> float:
        """Size along the frame's z axis."""
        return float(self.extent[2])

    def to_dict(self, with_members: bool = True) -> dict:
        """Plain lists and numbers, ready for json.dumps (the CLI and HTTP output)."""
        out = {
            "centroid": self.centroid.tolist(),
            "aabb_min": self.aabb_min.tolist(),
            "aabb_max": self.aabb_max.tolist(),
            "extent": self.extent.tolist(),
            "obb": {
                "center": self.obb_center.tolist(),
                "axes": self.obb_axes.tolist(),
                "half_extents": self.obb_half_extents.tolist(),
            },
            "n_gaussians": self.n_gaussians,
            "total_score": self.total_score,
            "mean_score": self.mean_score,
            "max_score": self.max_score,
        }
        if with_members:
            out["member_ids"] = self.member_ids.tolist()
        return out


def localize(
    xyz,
    scores,
    ids,
    weights=None,
    *,
    method: Method | None = None,
    radius: float | None = None,
    n_objects: int | tuple[int, int] | None = None,
    min_points: int = 10,
    min_extent: float = 0.0,
    trim: float = 0.01,
    sort_by: SortBy = "total",
) -> list[LocalizedObject]:
    """Cluster the Gaussians that matched a query into objects.

    Args:
        xyz: [M, 3] means of the matched Gaussians, in the frame the objects should be in.
        scores: [M] their query scores (cosine or relevancy; higher is better).
        ids: [M] their Gaussian ids (integers), copied into `member_ids`.
        weights: [M] optional non-negative weights, e.g. opacity; 1 when None. Centroids, the
            PCA of the oriented box and k-means weigh points by max(score, 0) x weight;
            `total_score` sums score x weight.
        method: "grid" (default), "dbscan", "hdbscan" or "kmeans" (default when n_objects is
            given); see the module docstring.
        radius: neighbourhood radius in xyz units (grid voxel edge, DBSCAN eps). None derives
            it from the matches' spacing (module docstring). Ignored by "hdbscan".
        n_objects: for k-means, a count, or an inclusive range (lo, hi), lo >= 2, to choose
            by silhouette score; capped at the number of matches left after speck removal.
        min_points: objects with fewer Gaussians are specks and are dropped.
        min_extent: objects whose largest box side (xyz units) is smaller are dropped.
        trim: the boxes span the [trim, 1 - trim] quantiles of the members; 0 for the hull.
        sort_by: "total" (sum of score x weight), "mean", "max" or "count"; descending.

    Returns:
        Objects, best first; empty when M is 0 or every cluster is a speck.
    """
    xyz, scores, ids, weights = _checked_inputs(xyz, scores, ids, weights)
    method = _checked_options(method, radius, n_objects, min_points, min_extent, trim, sort_by)
    if len(xyz) == 0:
        return []
    if method != "hdbscan" and radius is None:
        radius = neighbourhood_radius(xyz, ids)

    if method == "grid":
        labels = grid_components(xyz, radius)
    elif method == "dbscan":
        from sklearn.cluster import DBSCAN

        labels = DBSCAN(eps=radius, min_samples=MIN_PTS).fit_predict(xyz)
    elif method == "hdbscan":
        from sklearn.cluster import HDBSCAN

        if len(xyz) < max(min_points, 2):  # no object can reach min_points; sklearn refuses
            labels = np.full(len(xyz), -1)
        else:
            labels = HDBSCAN(min_cluster_size=max(min_points, 2), copy=True).fit_predict(xyz)
    else:
        labels = _kmeans_labels(xyz, np.maximum(scores, 0.0) * weights, radius, n_objects, min_points)

    objects = []
    for members in _groups(labels, min_points):
        obj = _describe(xyz[members], scores[members], weights[members], ids[members], trim)
        if obj.extent.max() < min_extent:
            continue
        objects.append(obj)
    key = {
        "total": lambda o: o.total_score,
        "mean": lambda o: o.mean_score,
        "max": lambda o: o.max_score,
        "count": lambda o: o.n_gaussians,
    }[sort_by]
    objects.sort(key=key, reverse=True)
    return objects


def init_localize_process(parent: int) -> None:
    """Set-up of a process that clusters for another one (the HTTP service's worker
    processes, `service.LocalizeProcesses`): it dies with `parent` (pid), so a killed service
    leaves no process behind; one BLAS / OpenMP thread, as the service runs its own; SciPy's
    modules imported and the voxel-grid kernel loaded before the first request needs them.
    Imports nothing of torch's."""
    import scipy.sparse.csgraph  # noqa: F401
    import scipy.spatial  # noqa: F401
    from threadpoolctl import threadpool_limits

    from lang_splat_vdb.store import die_with_parent

    die_with_parent(parent)
    threadpool_limits(1)
    voxel_kernel.available()


def neighbourhood_radius(xyz, ids=None) -> float:
    """The radius `localize` uses when none is given, in xyz units.

    RADIUS_FACTOR x the median, over (a subset of up to 512 of) the points, of the distance
    to the (MIN_PTS - 1)-th nearest other point. With ids, the subset is the points whose ids
    hash smallest: the same Gaussians in any order, frame or unit give the same subset (a
    query's matches come sorted by score, and scores that round differently on another CPU
    or in a shared search reorder them; a subset by position changes with the order, and the
    radius with it, within the subset's few per cent, which changed which specks passed
    min_points). Without ids, a seeded subset by position. Points that coincide do not make
    it zero: if the median is 0 (more than half the points sit on 5 duplicates), the largest
    such distance is used, and if all points coincide, 1 (every point is in one voxel anyway).

    Args:
        xyz: [M, 3] points, M >= 1.
        ids: optional [M] integer ids of the points (Gaussian ids), distinct.
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    m = len(xyz)
    if m < 2:
        return 1.0
    k = min(MIN_PTS, m)  # the point itself is its own first neighbour
    if m <= _SPACING_SAMPLE:
        probe = np.arange(m)
    elif ids is None:
        probe = np.random.default_rng(0).choice(m, _SPACING_SAMPLE, replace=False)
    else:
        probe = np.argpartition(_id_hashes(ids), _SPACING_SAMPLE - 1)[:_SPACING_SAMPLE]
    kth = voxel_kernel.kth_distances(xyz, probe, k)
    if kth is None:
        from scipy.spatial import cKDTree

        # An unbalanced tree builds about twice as fast and queries as fast for this use.
        tree = cKDTree(xyz, balanced_tree=False, compact_nodes=False)
        kth = tree.query(xyz[probe], k=k)[0][:, -1]
    spacing = float(np.median(kth))
    if spacing <= 0.0:
        spacing = float(kth.max())
    if spacing <= 0.0:
        return 1.0
    return RADIUS_FACTOR * spacing


def _id_hashes(ids) -> np.ndarray:
    """[M] uint64 hashes of integer ids (splitmix64's finaliser): a pseudo-random order that
    depends on the ids only."""
    h = np.asarray(ids).astype(np.uint64) * np.uint64(0x9E3779B97F4A7C15)  # wraps modulo 2^64, as meant
    h ^= h >> np.uint64(30)
    h *= np.uint64(0xBF58476D1CE4E5B9)
    h ^= h >> np.uint64(27)
    h *= np.uint64(0x94D049BB133111EB)
    h ^= h >> np.uint64(31)
    return h


def grid_components(xyz, radius: float) -> np.ndarray:
    """Connected components of the occupied voxels of edge `radius` (26-neighbourhood).

    Args:
        xyz: [M, 3] points.
        radius: voxel edge, > 0, in xyz units.

    Returns:
        [M] int64 component label per point, 0..n_components - 1.
    """
    if not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive length in xyz units, got {radius!r}")
    xyz = np.asarray(xyz, dtype=np.float64)
    if len(xyz) == 0:
        return np.zeros(0, dtype=np.int64)
    if not np.isfinite(xyz).all():
        raise ValueError("xyz has NaN or inf coordinates; drop those Gaussians first")
    lo, hi = _column_range(xyz, 0.0)
    cell = np.floor((xyz - lo) / radius).astype(np.int64)
    # One empty layer on each side, so that the key of a neighbour never wraps onto the next
    # row of the grid: key +- offset is then either that neighbour or an empty cell.
    cell += 1
    dims = np.floor((hi - lo) / radius).astype(np.int64) + 3
    if float(np.prod(dims.astype(np.float64))) >= 2.0**62:
        raise ValueError(
            f"radius {radius:g} is too small for points spanning "
            f"{(xyz.max(axis=0) - xyz.min(axis=0)).tolist()}: the voxel grid would have "
            f"{dims.tolist()} cells per axis; give a larger radius (or None to derive it)"
        )
    key = (cell[:, 0] * dims[1] + cell[:, 1]) * dims[2] + cell[:, 2]
    # Half of the 26 offsets (those with a positive key step) cover each touching pair once.
    steps = np.array([(dx * dims[1] + dy) * dims[2] + dz
                      for dx in (0, 1) for dy in ((-1, 0, 1) if dx else (0, 1))
                      for dz in ((-1, 0, 1) if (dx or dy) else (1,))], dtype=np.int64)
    labels = voxel_kernel.components(key, steps)
    if labels is not None:
        return labels
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    voxels, point_voxel = np.unique(key, return_inverse=True)
    n = len(voxels)
    # All 13 neighbours of every voxel looked up in one binary search (13 calls took 1.5 ms
    # at 10k matches on the 2-core machine, one call 0.4).
    target = (voxels[None, :] + steps[:, None]).ravel()
    j = np.searchsorted(voxels, target)
    np.minimum(j, n - 1, out=j)
    hit = np.flatnonzero(voxels[j] == target)
    src, dst = hit % n, j[hit]
    graph = coo_matrix((np.ones(len(src), dtype=np.int8), (src, dst)), shape=(n, n))
    _, voxel_label = connected_components(graph, directed=False)
    return voxel_label[point_voxel].astype(np.int64)


# ----------------------------------------------------------------------------------------


def _describe(xyz, scores, weights, ids, trim) -> LocalizedObject:
    mass = np.maximum(scores, 0.0) * weights
    if not mass.sum() > 0:
        # Every member scored <= 0 or weighs 0: fall back to the weights, then to equal weights.
        mass = weights if weights.sum() > 0 else np.ones_like(weights)
    mass = mass / mass.sum()
    centroid = mass @ xyz
    centred = xyz - centroid
    cov = (centred * mass[:, None]).T @ centred
    _, vecs = np.linalg.eigh(cov)  # ascending eigenvalues
    axes = vecs[:, ::-1].copy()
    # Repeatable signs: the largest component of the first two axes is positive; the third
    # axis is their cross product, so the frame is right-handed (a rotation).
    for c in range(2):
        if axes[np.argmax(np.abs(axes[:, c])), c] < 0:
            axes[:, c] = -axes[:, c]
    (ax, ay, az), (bx, by, bz) = axes[:, 0], axes[:, 1]
    axes[:, 2] = (ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx)  # np.cross, without its 0.1 ms
    # Frame coordinates and box coordinates side by side: one quantile pass for both boxes.
    lo, hi = _column_range(np.concatenate([xyz, centred @ axes], axis=1), trim)
    aabb_min, aabb_max = lo[:3], hi[:3]
    lo, hi = lo[3:], hi[3:]

    return LocalizedObject(
        centroid=centroid,
        aabb_min=aabb_min,
        aabb_max=aabb_max,
        obb_center=centroid + axes @ ((lo + hi) / 2),
        obb_axes=axes,
        obb_half_extents=(hi - lo) / 2,
        extent=aabb_max - aabb_min,
        n_gaussians=len(xyz),
        total_score=float(np.dot(scores, weights)),
        mean_score=float(scores.mean()),
        max_score=float(scores.max()),
        member_ids=ids.copy(),
    )


def _column_range(a: np.ndarray, trim: float) -> tuple[np.ndarray, np.ndarray]:
    """The [trim, 1 - trim] quantiles of each column of a [n, c] float array, n >= 1: the
    values of `np.quantile(a, (trim, 1 - trim), axis=0)` (its linear method, bit for bit),
    and the column minima and maxima for trim 0.

    With the columns copied into rows first: numpy reduces and partitions a [n, 6] array
    along its first axis 5-20x slower than its rows (on the 2-core machine, a 10k-point
    object's quantiles took 0.6 ms this way against numpy's 2.2)."""
    cols = np.ascontiguousarray(a.T)
    if trim <= 0:
        return cols.min(axis=1), cols.max(axis=1)
    n = cols.shape[1]
    at = (n - 1) * np.array([trim, 1.0 - trim])  # numpy's "virtual indexes"
    below = np.floor(at).astype(np.intp)
    above = np.minimum(below + 1, n - 1)
    cols.partition(np.unique(np.concatenate([below, above])), axis=1)
    x0, x1 = cols[:, below], cols[:, above]  # [c, 2]
    t = at - below
    d = x1 - x0
    # numpy's _lerp: from the nearer end, so that t = 1 gives x1 exactly
    q = np.where(t >= 0.5, x1 - d * (1.0 - t), x0 + d * t)
    return q[:, 0], q[:, 1]


def _groups(labels: np.ndarray, min_points: int) -> list[np.ndarray]:
    """Indices of the points of each label >= 0 (-1 is noise) that has at least min_points
    points, in input order within a group."""
    if len(labels) == 0:
        return []
    # Noise specks can be hundreds of one-point components: count first, slice only the kept.
    counts = np.bincount(labels + 1)
    kept = np.flatnonzero(counts[1:] >= min_points)
    if len(kept) == 0:
        return []
    # A stable sort of 16-bit integers is a radix sort: 0.2 ms for 10k labels, against 0.6.
    order = np.argsort(labels.astype(np.int16) if len(counts) <= 2**15 else labels, kind="stable")
    starts = np.cumsum(counts)[:-1]  # start of label l in `order` is starts[l]
    return [order[starts[l] : starts[l] + counts[l + 1]] for l in kept]


def _kmeans_labels(xyz, mass, radius, n_objects, min_points) -> np.ndarray:
    from sklearn.cluster import KMeans
    from sklearn.metrics import silhouette_score
    from threadpoolctl import threadpool_limits

    labels = np.full(len(xyz), -1, dtype=np.int64)
    keep = np.zeros(len(xyz), dtype=bool)
    for members in _groups(grid_components(xyz, radius), min_points):
        keep[members] = True
    pts, w = xyz[keep], mass[keep]
    if not w.sum() > 0:
        w = np.ones(len(pts))
    lo, hi = (n_objects, n_objects) if isinstance(n_objects, (int, np.integer)) else n_objects
    if len(pts) == 0:
        return labels
    # Never more objects than points; the silhouette needs 2 <= k <= n - 1.
    candidates = [k for k in range(lo, hi + 1) if k <= len(pts) - 1]

    def fit(k):
        # One OpenMP thread: on a busy machine scikit-learn's OpenMP workers spin-wait for
        # each other and a 1k-point fit takes seconds instead of milliseconds (measured on
        # the 2-core dev machine: 1.7 s vs 3 ms); at these sizes threads gain nothing.
        with threadpool_limits(1):
            return KMeans(n_clusters=k, n_init=3, random_state=0).fit_predict(pts, sample_weight=w)

    if lo == hi or not candidates:
        best = fit(min(lo, len(pts)))
    else:
        best, best_score = None, -np.inf
        for k in candidates:
            lab = fit(k)
            if len(np.unique(lab)) < 2:
                continue
            score = silhouette_score(
                pts, lab, sample_size=min(len(pts), _SILHOUETTE_SAMPLE), random_state=0
            )
            if score > best_score:
                best, best_score = lab, score
        if best is None:
            best = np.zeros(len(pts), dtype=np.int64)
    labels[keep] = best
    return labels


def _as_numpy(a, name):
    if hasattr(a, "detach"):  # a torch tensor, on any device; no torch import needed here
        a = a.detach().cpu().numpy()
    try:
        return np.asarray(a)
    except Exception as err:  # ragged lists and the like
        raise ValueError(f"{name} must be an array, got {type(a).__name__}: {err}") from None


def _points(xyz, name) -> np.ndarray:
    xyz = _as_numpy(xyz, name)
    if xyz.ndim != 2 or xyz.shape[1] != 3:
        raise ValueError(f"{name} must be [M, 3] points, got shape {xyz.shape}")
    if not np.issubdtype(xyz.dtype, np.number) or np.issubdtype(xyz.dtype, np.complexfloating):
        raise ValueError(f"{name} must be real numbers, got dtype {xyz.dtype}")
    xyz = xyz.astype(np.float64, copy=False)
    bad = ~np.isfinite(xyz).all(axis=1)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise ValueError(
            f"{name} has {int(bad.sum())} rows with NaN or inf (first: row {i} = "
            f"{xyz[i].tolist()}); drop those Gaussians before localizing"
        )
    return xyz


def _checked_inputs(xyz, scores, ids, weights):
    xyz = _points(xyz, "xyz")
    m = len(xyz)
    scores = _as_numpy(scores, "scores")
    ids = _as_numpy(ids, "ids")
    for name, a in (("scores", scores), ("ids", ids)):
        if a.shape != (m,):
            raise ValueError(f"{name} must be [M] = [{m}] like xyz {xyz.shape}, got shape {a.shape}")
    if m and not np.issubdtype(ids.dtype, np.integer):
        raise ValueError(f"ids must be integer Gaussian ids, got dtype {ids.dtype}")
    scores = scores.astype(np.float64, copy=False)
    if not np.isfinite(scores).all():
        i = int(np.flatnonzero(~np.isfinite(scores))[0])
        raise ValueError(f"scores must be finite, got {scores[i]} at index {i}")
    if weights is None:
        weights = np.ones(m)
    else:
        weights = _as_numpy(weights, "weights")
        if weights.shape != (m,):
            raise ValueError(
                f"weights must be [M] = [{m}] like xyz {xyz.shape}, got shape {weights.shape}"
            )
        weights = weights.astype(np.float64, copy=False)
        bad = ~np.isfinite(weights) | (weights < 0)
        if bad.any():
            i = int(np.flatnonzero(bad)[0])
            raise ValueError(
                f"weights must be finite and >= 0 (e.g. opacities after the sigmoid), got "
                f"{weights[i]} at index {i}"
            )
    return xyz, scores, ids.astype(np.int64, copy=False), weights


def _checked_options(method, radius, n_objects, min_points, min_extent, trim, sort_by):
    if method is None:
        method = "kmeans" if n_objects is not None else "grid"
    if method not in ("grid", "dbscan", "hdbscan", "kmeans"):
        raise ValueError(f"method must be 'grid', 'dbscan', 'hdbscan' or 'kmeans', got {method!r}")
    if method == "kmeans":
        _check_count(n_objects)
    elif n_objects is not None:
        raise ValueError(
            f"n_objects={n_objects!r} is for k-means; pass method='kmeans' (or leave method "
            f"out), or drop n_objects to let {method!r} find the count"
        )
    if radius is not None and not (np.isfinite(radius) and radius > 0):
        raise ValueError(f"radius must be a positive length in xyz units, or None, got {radius!r}")
    if isinstance(min_points, bool) or not isinstance(min_points, (int, np.integer)) or min_points < 1:
        raise ValueError(f"min_points must be an integer >= 1, got {min_points!r}")
    if not (np.isfinite(min_extent) and min_extent >= 0):
        raise ValueError(f"min_extent must be a length >= 0, got {min_extent!r}")
    if not (0 <= trim < 0.5):
        raise ValueError(f"trim must be in [0, 0.5) (a quantile per side), got {trim!r}")
    if sort_by not in ("total", "mean", "max", "count"):
        raise ValueError(f"sort_by must be 'total', 'mean', 'max' or 'count', got {sort_by!r}")
    return method


def _check_count(n_objects):
    def is_count(v):
        return isinstance(v, (int, np.integer)) and not isinstance(v, bool)

    if is_count(n_objects) and n_objects >= 1:
        return
    if (
        isinstance(n_objects, Sequence)
        and len(n_objects) == 2
        and all(is_count(v) for v in n_objects)
        and 2 <= n_objects[0] <= n_objects[1]
    ):
        return
    raise ValueError(
        f"k-means needs n_objects: a count >= 1 or a range (lo, hi) with 2 <= lo <= hi for "
        f"the silhouette score to choose from, got {n_objects!r}"
    )
