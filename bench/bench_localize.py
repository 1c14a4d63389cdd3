"""Speed and agreement of the clustering methods of `lang_splat_vdb.localize`, in one process.

    .venv/bin/python bench/bench_localize.py                 # 1k, 10k, 100k matches
    .venv/bin/python bench/bench_localize.py --sizes 1000 10000 --repeats 11
    git show HEAD~1:lang_splat_vdb/localize.py > /tmp/localize_before.py
    .venv/bin/python bench/bench_localize.py --baseline /tmp/localize_before.py --out /tmp/loc.json

The data stand in for the matches of one query in a room: six objects of different shapes,
sizes and densities (surfaces of a mug, a book, a chair-sized box, a ball and a table top,
and a filled blob) plus 5% of the points as uniform noise over the 8 x 6 x 3 m room. The
same scene is sampled at each size, so the spacing of the points (and the derived radius)
shrinks as the size grows.

Sections of bench/results/localize.json:
- timing: median (and min) wall-clock ms, and median CPU ms of this thread (what a call costs
  on an idle core, whatever the other users of the machine do), over repeats of the grid
  components alone, of the derived radius
  alone, of the whole `localize(method="grid")` (radius + components + per-object
  description), of sklearn DBSCAN at the same radius, and of HDBSCAN (skipped where one run
  would pass --hdbscan-max-s).
- agreement: adjusted Rand index between the methods' labels (dropped specks and noise = -1)
  and against the ground truth (noise = -1).
- radius_sweep: ARI of the grid method against the truth when the radius is f x the measured
  spacing, for several f: where the default RADIUS_FACTOR comes from.
- trim: the relative error of a box's extent, clean and with 2% and 5% floaters, for several
  trims, on a box surface and an ellipsoid surface: where the default trim comes from.
- baseline (with --baseline FILE, another version of localize.py): that version's whole
  `localize` timed in turn with this one's at each size (the same calls alternated, so both
  see the same machine), their ratio, and whether both give the same objects.
Plus bench/results/localize.png (four panels).

BLAS, OpenMP and numexpr are held to one thread (set below, before numpy loads): the machine
is shared, and the figures are per core.
"""

from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS"):
    os.environ[_var] = "1"

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import scipy  # noqa: E402
import sklearn  # noqa: E402
from sklearn.cluster import DBSCAN, HDBSCAN  # noqa: E402
from sklearn.metrics import adjusted_rand_score  # noqa: E402

from lang_splat_vdb import localize as L  # noqa: E402

RESULTS = Path(__file__).resolve().parent / "results"
ROOM = np.array([8.0, 6.0, 3.0])
NOISE_FRACTION = 0.05


def box_surface(rng, n, size):
    """n points uniform on the surface of a box of the given [3] size, centred at 0."""
    size = np.asarray(size, dtype=np.float64)
    areas = np.array([size[1] * size[2], size[0] * size[2], size[0] * size[1]])
    face_axis = rng.choice(3, n, p=areas / areas.sum())
    pts = (rng.random((n, 3)) - 0.5) * size
    side = rng.choice([-0.5, 0.5], n)
    pts[np.arange(n), face_axis] = side * size[face_axis]
    return pts


def sphere_surface(rng, n, radius):
    v = rng.normal(size=(n, 3))
    return radius * v / np.linalg.norm(v, axis=1, keepdims=True)


def cylinder_surface(rng, n, radius, height):
    theta = rng.random(n) * 2 * np.pi
    z = (rng.random(n) - 0.5) * height
    return np.stack([radius * np.cos(theta), radius * np.sin(theta), z], axis=1)


# (name, centre [m], fraction of the object points, sampler(rng, n) -> [n, 3] around 0)
OBJECTS = [
    ("mug", (1.0, 1.0, 0.8), 0.10, lambda r, n: cylinder_surface(r, n, 0.04, 0.10)),
    ("book", (1.6, 1.2, 0.8), 0.10, lambda r, n: box_surface(r, n, (0.25, 0.18, 0.04))),
    ("chair", (4.0, 3.0, 0.45), 0.25, lambda r, n: box_surface(r, n, (0.5, 0.5, 0.9))),
    ("ball", (6.0, 1.0, 0.15), 0.10, lambda r, n: sphere_surface(r, n, 0.12)),
    ("plant", (2.0, 4.5, 0.5), 0.15, lambda r, n: r.normal(size=(n, 3)) * 0.12),
    ("table", (6.0, 4.5, 0.75), 0.30, lambda r, n: box_surface(r, n, (1.2, 0.8, 0.04))),
]


def make_scene(n_total, seed=0):
    """xyz [n, 3], truth labels [n] (-1 = noise), scores [n], opacities [n]."""
    rng = np.random.default_rng(seed)
    n_noise = int(round(NOISE_FRACTION * n_total))
    n_obj = n_total - n_noise
    counts = np.floor(np.array([f for _, _, f, _ in OBJECTS]) * n_obj).astype(int)
    counts[-1] += n_obj - counts.sum()
    xyz, labels = [], []
    for k, ((_, centre, _, sample), n) in enumerate(zip(OBJECTS, counts)):
        xyz.append(sample(rng, n) + np.asarray(centre))
        labels.append(np.full(n, k))
    xyz.append(rng.random((n_noise, 3)) * ROOM)
    labels.append(np.full(n_noise, -1))
    xyz, labels = np.concatenate(xyz), np.concatenate(labels)
    perm = rng.permutation(len(xyz))
    xyz, labels = xyz[perm], labels[perm]
    scores = np.where(labels >= 0, rng.uniform(0.27, 0.35, len(xyz)), rng.uniform(0.26, 0.3, len(xyz)))
    opacity = rng.uniform(0.2, 1.0, len(xyz))
    return xyz, labels, scores, opacity


def labels_of(objects, n):
    out = np.full(n, -1, dtype=np.int64)
    for k, obj in enumerate(objects):
        out[obj.member_ids] = k
    return out


def drop_specks(labels, min_points):
    labels = labels.copy()
    values, counts = np.unique(labels[labels >= 0], return_counts=True)
    labels[np.isin(labels, values[counts < min_points])] = -1
    return labels


def timed(fn, repeats):
    """Wall-clock and this thread's CPU time per call, in ms. On a shared machine the wall
    clock includes time other processes held the core; the CPU time does not, and with one
    thread it is what the call costs on an idle core."""
    wall, cpu = [], []
    for _ in range(repeats):
        c, t = time.thread_time(), time.perf_counter()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.thread_time() - c)
    return {"median_ms": 1e3 * float(np.median(wall)), "min_ms": 1e3 * float(np.min(wall)),
            "cpu_median_ms": 1e3 * float(np.median(cpu)), "repeats": repeats}


def load_baseline(path: Path):
    """Another version's localize.py, imported under its own name beside this one's."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("lang_splat_vdb._localize_baseline", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up while they are built
    spec.loader.exec_module(module)
    return module


def against_baseline(base, xyz, scores, ids, opacity, repeats) -> dict:
    """This `localize` and the baseline's, alternated call by call: median wall and CPU ms
    of each, the baseline / this ratio, and whether the objects are the same."""
    runs = {"this": (L.localize, [], []), "baseline": (base.localize, [], [])}
    for _ in range(repeats):
        for fn, wall, cpu in runs.values():
            c, t = time.thread_time(), time.perf_counter()
            fn(xyz, scores, ids, opacity)
            wall.append(time.perf_counter() - t)
            cpu.append(time.thread_time() - c)
    out = {k: {"median_ms": 1e3 * float(np.median(w)), "cpu_median_ms": 1e3 * float(np.median(c))}
           for k, (_, w, c) in runs.items()}
    out["baseline_over_this"] = out["baseline"]["median_ms"] / out["this"]["median_ms"]
    mine = [o.to_dict() for o in L.localize(xyz, scores, ids, opacity)]
    theirs = [o.to_dict() for o in base.localize(xyz, scores, ids, opacity)]
    out["same_objects"] = mine == theirs
    return out


def spacing_per_object(xyz, labels):
    from scipy.spatial import cKDTree

    out = {}
    for k, (name, *_rest) in enumerate(OBJECTS):
        pts = xyz[labels == k]
        d, _ = cKDTree(pts).query(pts, k=L.MIN_PTS)
        out[name] = float(np.median(d[:, -1]))
    return out


def bench_size(n, repeats, hdbscan_max_s, min_points, baseline=None):
    xyz, truth, scores, opacity = make_scene(n)
    ids = np.arange(n)
    radius = L.neighbourhood_radius(xyz, ids)  # the radius localize derives
    row = {"n": n, "radius_m": radius, "spacing_5th_nn_m": spacing_per_object(xyz, truth)}
    # Warm the imports and caches once before timing.
    L.localize(xyz, scores, ids, opacity)

    t = {}
    t["radius"] = timed(lambda: L.neighbourhood_radius(xyz, ids), repeats)
    t["grid_components"] = timed(lambda: L.grid_components(xyz, radius), repeats)
    t["localize_grid"] = timed(lambda: L.localize(xyz, scores, ids, opacity), repeats)
    db_repeats = max(1, repeats // 4) if n >= 100_000 else repeats
    t["dbscan"] = timed(lambda: DBSCAN(eps=radius, min_samples=L.MIN_PTS).fit_predict(xyz), db_repeats)
    t0 = time.perf_counter()
    hdb = HDBSCAN(min_cluster_size=min_points, copy=True).fit_predict(xyz[: min(n, 1000)])
    est = (time.perf_counter() - t0) * (n / min(n, 1000)) ** 1.3
    if est <= hdbscan_max_s:
        t["hdbscan"] = timed(
            lambda: HDBSCAN(min_cluster_size=min_points, copy=True).fit_predict(xyz), 3 if n <= 10_000 else 1
        )
    else:
        t["hdbscan"] = {"skipped": f"one run estimated at {est:.0f} s > --hdbscan-max-s {hdbscan_max_s}"}
    row["timing"] = t
    if baseline is not None:
        row["baseline"] = against_baseline(baseline, xyz, scores, ids, opacity, repeats)

    grid = labels_of(L.localize(xyz, scores, ids, opacity, min_points=min_points), n)
    dbs = L.localize(xyz, scores, ids, opacity, method="dbscan", radius=radius, min_points=min_points)
    dbs = labels_of(dbs, n)
    agree = {
        "grid_vs_dbscan": adjusted_rand_score(dbs, grid),
        "grid_vs_truth": adjusted_rand_score(truth, grid),
        "dbscan_vs_truth": adjusted_rand_score(truth, dbs),
        "n_objects": {"truth": len(OBJECTS), "grid": int(grid.max() + 1), "dbscan": int(dbs.max() + 1)},
    }
    if "skipped" not in t["hdbscan"]:
        hdb = drop_specks(HDBSCAN(min_cluster_size=min_points, copy=True).fit_predict(xyz), min_points)
        agree["hdbscan_vs_truth"] = adjusted_rand_score(truth, hdb)
        agree["grid_vs_hdbscan"] = adjusted_rand_score(hdb, grid)
        agree["n_objects"]["hdbscan"] = int(len(np.unique(hdb[hdb >= 0])))
    row["agreement"] = agree
    del hdb
    return row


def radius_sweep(sizes, factors, min_points):
    out = []
    for n in sizes:
        xyz, truth, scores, opacity = make_scene(n)
        spacing = L.neighbourhood_radius(xyz, np.arange(n)) / L.RADIUS_FACTOR
        for f in factors:
            objs = L.localize(xyz, scores, np.arange(n), opacity, radius=f * spacing, min_points=min_points)
            out.append(
                {"n": n, "factor": f, "radius_m": f * spacing, "n_objects": len(objs),
                 "ari_vs_truth": adjusted_rand_score(truth, labels_of(objs, n))}
            )
    return out


def ellipsoid_surface(rng, n, semi_axes):
    """n points on an ellipsoid surface (directions uniform on the sphere, then stretched)."""
    return sphere_surface(rng, n, 1.0) * np.asarray(semi_axes)


def trim_study(trims, n=10_000, floater_fractions=(0.02, 0.05), seed=1):
    """Relative error of the box extents of one object, clean and with floaters.

    Two shapes bracket what trimming costs: a box surface (many points lie exactly on the
    extreme faces, so trimming costs nothing) and an ellipsoid surface (few points near the
    extremes, so trimming shrinks it most). Floaters are Gaussians pushed off the surface by
    |N(0, 10 cm)| in a random direction, as the loose Gaussians 3DGS leaves around objects;
    the radius is large enough that all of them join the object, so the boxes see them all.
    """
    rng = np.random.default_rng(seed)
    size = np.array([1.0, 0.5, 0.3])
    shapes = {
        "box": lambda k: box_surface(rng, k, size),
        "ellipsoid": lambda k: ellipsoid_surface(rng, k, size / 2),
    }
    out = []
    for trim in trims:
        row = {"trim": trim}
        for shape, sample in shapes.items():
            clean = sample(n)
            clouds = [("clean", clean)]
            for fraction in floater_fractions:
                n_f = int(fraction * n)
                d = rng.normal(size=(n_f, 3))
                d /= np.linalg.norm(d, axis=1, keepdims=True)
                floaters = sample(n_f) + d * np.abs(rng.normal(0, 0.10, (n_f, 1)))
                dirty = np.concatenate([clean[: n - n_f], floaters])
                clouds.append((f"floaters{round(100 * fraction)}pct", dirty))
            for name, pts in clouds:
                obj = L.localize(pts, np.ones(len(pts)), np.arange(len(pts)), radius=1.0, trim=trim)[0]
                row[f"{shape}_{name}_extent_m"] = obj.extent.tolist()
                row[f"{shape}_{name}_max_rel_error"] = float(np.max(np.abs(obj.extent - size) / size))
        out.append(row)
    return {"true_size_m": size.tolist(), "floater_fractions": list(floater_fractions), "rows": out}


def plot(result, path):
    """Four panels: time vs size, agreement, the radius sweep, the trim study."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(2, 2, figsize=(11, 8.5))
    rows = result["sizes"]
    ns = [r["n"] for r in rows]
    for key, label in [("grid_components", "grid components"), ("radius", "derived radius"),
                       ("localize_grid", "localize (grid, all)"), ("dbscan", "sklearn DBSCAN"),
                       ("hdbscan", "sklearn HDBSCAN")]:
        pts = [(r["n"], r["timing"][key]["median_ms"]) for r in rows if "median_ms" in r["timing"][key]]
        if pts:
            ax[0, 0].plot(*zip(*pts), "o-", label=label)
    pts = [(r["n"], r["timing"]["localize_grid"]["cpu_median_ms"]) for r in rows]
    ax[0, 0].plot(*zip(*pts), "o--", color="C2", alpha=0.6, label="localize, CPU time")
    ax[0, 0].axhline(10, color="grey", ls=":", label="10 ms target")
    ax[0, 0].set(xscale="log", yscale="log", xlabel="matched Gaussians", ylabel="median ms (1 thread)",
                 title="Clustering time")
    ax[0, 0].legend(fontsize=8)

    width = 0.25
    keys = [("grid_vs_truth", "grid vs truth"), ("dbscan_vs_truth", "DBSCAN vs truth"),
            ("grid_vs_dbscan", "grid vs DBSCAN")]
    for j, (key, label) in enumerate(keys):
        values = [r["agreement"][key] for r in rows]
        ax[0, 1].bar(np.arange(len(ns)) + (j - 1) * width, values, width, label=label)
    ax[0, 1].set_xticks(range(len(ns)), [f"{n:,}" for n in ns])
    ax[0, 1].set(ylim=(0.9, 1.0), ylabel="adjusted Rand index", xlabel="matched Gaussians",
                 title="Agreement (dropped specks and noise = -1)")
    ax[0, 1].legend(fontsize=8, loc="lower right")

    sweep = result["radius_sweep"]
    for n in sorted({r["n"] for r in sweep}):
        s = [r for r in sweep if r["n"] == n]
        ax[1, 0].plot([r["factor"] for r in s], [r["ari_vs_truth"] for r in s], "o-", label=f"{n:,} points")
    ax[1, 0].axvline(L.RADIUS_FACTOR, color="grey", ls=":", label=f"default {L.RADIUS_FACTOR:g}")
    factors = sorted({r["factor"] for r in sweep})
    ax[1, 0].set(xscale="log", xlabel="radius / median 5th-NN distance", ylabel="ARI grid vs truth",
                 title="Radius rule", ylim=(0.8, 1.005))
    ax[1, 0].set_xticks(factors, [f"{f:g}" for f in factors])
    ax[1, 0].minorticks_off()
    ax[1, 0].legend(fontsize=8)

    tr = result["trim"]["rows"]
    for shape in ("box", "ellipsoid"):
        for name, style, label in (("clean", "o-", "clean"), ("floaters2pct", "s--", "2% floaters"),
                                   ("floaters5pct", "^:", "5% floaters")):
            ax[1, 1].plot([r["trim"] for r in tr], [100 * r[f"{shape}_{name}_max_rel_error"] for r in tr],
                          style, label=f"{shape} surface, {label}")
    ax[1, 1].axvline(0.01, color="grey", ls=":", label="default 0.01")
    ax[1, 1].set_yscale("symlog", linthresh=1.0)
    ax[1, 1].set(xlabel="trim (quantile per side)", ylabel="max relative AABB extent error (%)",
                 ylim=(0, 200), title="Box trimming")
    ax[1, 1].legend(fontsize=8)
    m = result["machine"]
    fig.suptitle(f"bench_localize: {m['cpu_count']} cores, 1 thread, load average "
                 f"{m['loadavg_start'][0]:.1f} -> {m['loadavg_end'][0]:.1f} (shared machine)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10_000, 100_000])
    ap.add_argument("--repeats", type=int, default=21)
    ap.add_argument("--min-points", type=int, default=10)
    ap.add_argument("--hdbscan-max-s", type=float, default=60.0)
    ap.add_argument("--out", type=Path, default=RESULTS / "localize.json")
    ap.add_argument("--baseline", type=Path, default=None,
                    help="another version's localize.py, timed in turn with this one")
    args = ap.parse_args()
    baseline = load_baseline(args.baseline) if args.baseline else None

    result = {
        "command": ".venv/bin/python " + " ".join([Path(sys.argv[0]).as_posix(), *sys.argv[1:]]),
        "machine": {
            "cpu_count": os.cpu_count(),
            "loadavg_start": os.getloadavg(),
            "threads": {v: os.environ[v] for v in
                        ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMEXPR_NUM_THREADS")},
            "python": platform.python_version(),
            "numpy": np.__version__,
            "scipy": scipy.__version__,
            "sklearn": sklearn.__version__,
        },
        "settings": {"MIN_PTS": L.MIN_PTS, "RADIUS_FACTOR": L.RADIUS_FACTOR, "min_points": args.min_points,
                     "noise_fraction": NOISE_FRACTION, "objects": [o[0] for o in OBJECTS]},
        "sizes": [],
    }
    for n in args.sizes:
        row = bench_size(n, args.repeats, args.hdbscan_max_s, args.min_points, baseline)
        result["sizes"].append(row)
        if baseline is not None:
            c = row["baseline"]
            print(f"n={n:>7,}  localize {c['this']['median_ms']:.2f} ms, baseline {c['baseline']['median_ms']:.2f} "
                  f"(baseline / this {c['baseline_over_this']:.2f}), same objects: {c['same_objects']}", flush=True)
        t = row["timing"]
        print(f"n={n:>7,}  radius {row['radius_m']:.4f} m  grid {t['grid_components']['median_ms']:.2f} ms  "
              f"radius {t['radius']['median_ms']:.2f} ms  localize {t['localize_grid']['median_ms']:.2f} ms "
              f"(cpu {t['localize_grid']['cpu_median_ms']:.2f})  "
              f"dbscan {t['dbscan']['median_ms']:.1f} ms  "
              f"hdbscan {t['hdbscan'].get('median_ms', float('nan')):.1f} ms  "
              f"ARI grid/dbscan {row['agreement']['grid_vs_dbscan']:.3f} "
              f"grid/truth {row['agreement']['grid_vs_truth']:.3f}",
              flush=True)
    result["radius_sweep"] = radius_sweep([s for s in args.sizes if s <= 100_000],
                                          [0.75, 1.0, 1.5, 2.0, 2.5, 3.0, 4.0, 6.0, 8.0], args.min_points)
    for r in result["radius_sweep"]:
        print(f"sweep n={r['n']:>7,} factor {r['factor']:>4}: {r['n_objects']} objects, "
              f"ARI {r['ari_vs_truth']:.3f}")
    result["trim"] = trim_study([0.0, 0.0025, 0.005, 0.01, 0.02, 0.05])
    for r in result["trim"]["rows"]:
        print(f"trim {r['trim']:<6} " + "  ".join(
            f"{shape} {name} {100 * r[f'{shape}_{name}_max_rel_error']:.1f}%"
            for shape in ("box", "ellipsoid") for name in ("clean", "floaters2pct", "floaters5pct")))
    result["machine"]["loadavg_end"] = os.getloadavg()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2))
    plot(result, args.out.with_suffix(".png"))
    print(f"wrote {args.out} and {args.out.with_suffix('.png')}")


if __name__ == "__main__":
    main()
