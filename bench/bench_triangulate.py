"""Triangulation side by side, in one run (speeds are ratios against peers measured in the same run).

1. n rays: ``triangulate.closest_point`` vs a plain numpy normal-equations solver (einsum +
   np.linalg.solve), 1e6 three-ray points.
2. The harness paper's formulation: Nelder-Mead (scipy) on the sum of squared point-to-ray
   distances, per point - same answer within 1e-6 mm, and the speed ratio.
3. Two views, pinhole cameras with pixel noise: OpenCV's ``triangulatePoints`` (DLT), OpenCV's
   ``correctMatches`` + DLT, and ours (midpoint of closest approach; optimal correction).
4. mrcal's two-view triangulators (geometric, Lindstrom, Lee-Civera L1/Linf/mid2/wmid2) on the
   same rays, run by the system Python (Debian ``python3-mrcal``) in a subprocess; skipped with a
   message where it is not installed.

Run: ``.venv/bin/python bench/bench_triangulate.py [--points 1000000] [--json out.json]``
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from rigs import PinholeCamera, invert, look_at, transform_points  # noqa: E402
from triangulate import closest_point, two_view  # noqa: E402
from timing import best_of  # noqa: E402  (bench/timing.py, beside this script)



def random_rays(rng, n, c, sigma_mm=0.05):
    """Rays from cameras ~600 mm away through points in a 300 mm cube, lines displaced by sigma_mm."""
    X = rng.uniform(-150, 150, (n, 3))
    az = rng.uniform(0, 2 * np.pi, (n, c))
    el = rng.uniform(np.deg2rad(35), np.deg2rad(80), (n, c))
    o = 600 * np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], axis=2)
    o += rng.normal(0, 1.0, o.shape)  # non-central: every ray its own origin
    d = X[:, None] - o
    d /= np.linalg.norm(d, axis=2, keepdims=True)
    o += rng.normal(0, sigma_mm, o.shape)
    return X, o, d


def plain_numpy(o, d):
    P = np.eye(3) - np.einsum("nci,ncj->ncij", d, d)
    A = P.sum(axis=1)
    b = np.einsum("ncij,ncj->ni", P, o)
    return np.linalg.solve(A, b[..., None])[..., 0]


def nelder_mead(o, d):
    from scipy.optimize import minimize

    out = np.empty((len(o), 3))
    for i in range(len(o)):
        def cost(p, o=o[i], d=d[i]):
            v = p - o
            r = v - (v * d).sum(axis=1)[:, None] * d
            return float((r * r).sum())
        start = o[i].mean(axis=0) + 600 * d[i].mean(axis=0)
        res = minimize(cost, start, method="Nelder-Mead",
                       options={"xatol": 1e-9, "fatol": 1e-18, "maxiter": 20000, "maxfev": 40000})
        out[i] = res.x
    return out


MRCAL_SCRIPT = r"""
import sys, time, json
import numpy as np
import mrcal
data = np.load(sys.argv[1])
v0, v1, t01, Rt01 = data["v0"], data["v1"], data["t01"], data["Rt01"]
v1_local = data["v1_local"]
out, times = {}, {}
calls = {
    "geometric": lambda: mrcal.triangulate_geometric(v0, v1, t01),
    "lindstrom": lambda: mrcal.triangulate_lindstrom(v0, v1_local, Rt01),
    "leecivera_l1": lambda: mrcal.triangulate_leecivera_l1(v0, v1, t01),
    "leecivera_linf": lambda: mrcal.triangulate_leecivera_linf(v0, v1, t01),
    "leecivera_mid2": lambda: mrcal.triangulate_leecivera_mid2(v0, v1, t01),
    "leecivera_wmid2": lambda: mrcal.triangulate_leecivera_wmid2(v0, v1, t01),
}
for name, fn in calls.items():
    best = 1e9
    for _ in range(3):
        t = time.perf_counter(); p = fn(); best = min(best, time.perf_counter() - t)
    out[name] = p
    times[name] = best
np.savez(sys.argv[2], **out)
print(json.dumps(times))
"""


def run_mrcal(v0, v1, T01, tmp: Path):
    """mrcal's triangulators in the system Python; returns {name: (seconds, points)} or a reason string."""
    python = Path("/usr/bin/python3")
    if not python.exists():
        return "no /usr/bin/python3"
    probe = subprocess.run([str(python), "-c", "import mrcal"], capture_output=True, text=True)
    if probe.returncode != 0:
        return "mrcal is not importable by /usr/bin/python3 (apt-get install -y python3-mrcal)"
    R, t = T01[:3, :3], T01[:3, 3]
    Rt01 = np.vstack([R, t])  # mrcal Rt: rotation rows then translation
    np.savez(tmp / "in.npz", v0=v0, v1=v1 @ R.T, v1_local=v1, t01=t, Rt01=Rt01)
    script = tmp / "mrcal_tri.py"
    script.write_text(MRCAL_SCRIPT)
    res = subprocess.run([str(python), str(script), str(tmp / "in.npz"), str(tmp / "out.npz")], capture_output=True, text=True)
    if res.returncode != 0:
        return f"mrcal run failed: {res.stderr.strip().splitlines()[-1] if res.stderr.strip() else res.returncode}"
    times = json.loads(res.stdout.strip().splitlines()[-1])
    pts = np.load(tmp / "out.npz")
    return {k: (times[k], pts[k]) for k in times}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--points", type=int, default=1_000_000, help="three-ray points for the speed test")
    ap.add_argument("--nm-points", type=int, default=50, help="points for the Nelder-Mead comparison (about 0.7 s each)")
    ap.add_argument("--two-view", type=int, default=50_000, help="points for the two-view comparison")
    ap.add_argument("--json", help="also write the figures here")
    args = ap.parse_args(argv)
    rng = np.random.default_rng(0)
    results: dict = {}

    # 1. n-ray speed
    X, o, d = random_rays(rng, args.points, 3)
    t_ours, (x, _) = best_of(lambda: closest_point(o, d, allow_behind=True))
    t_plain, xp = best_of(lambda: plain_numpy(o, d))
    results["n_ray"] = {"points": args.points, "ours_s": t_ours, "plain_numpy_s": t_plain,
                        "ours_points_per_s": args.points / t_ours, "speedup_vs_plain": t_plain / t_ours,
                        "max_diff_vs_plain_mm": float(np.max(np.abs(x - xp)))}
    print(f"1. closest point, {args.points:.0e} points x 3 non-central rays")
    print(f"   ours          {t_ours:7.3f} s  {args.points / t_ours / 1e6:6.2f} M points/s")
    print(f"   plain numpy   {t_plain:7.3f} s  {args.points / t_plain / 1e6:6.2f} M points/s   -> ours {t_plain / t_ours:.1f}x faster; "
          f"max |diff| {results['n_ray']['max_diff_vs_plain_mm']:.1e} mm")

    # 2. Nelder-Mead (harness paper)
    n = args.nm_points
    t_nm, x_nm = best_of(lambda: nelder_mead(o[:n], d[:n]), repeat=1)
    t_small, (x_small, _) = best_of(lambda: closest_point(o[:n], d[:n], allow_behind=True), repeat=5)
    diff = float(np.max(np.linalg.norm(x_nm - x_small, axis=1)))
    per_nm, per_ours = t_nm / n, t_ours / args.points
    results["nelder_mead"] = {"points": n, "nm_s_per_point": per_nm, "ours_s_per_point_batched": per_ours,
                              "ours_s_per_point_small_batch": t_small / n, "speedup": per_nm / per_ours,
                              "speedup_same_batch": t_nm / t_small, "max_diff_mm": diff}
    print(f"\n2. harness paper's Nelder-Mead (scipy) on the sum of squared distances, {n} points")
    print(f"   Nelder-Mead   {per_nm * 1e3:8.3f} ms/point;  ours {per_ours * 1e9:6.0f} ns/point (batched)  -> "
          f"{per_nm / per_ours:,.0f}x faster ({t_nm / t_small:,.0f}x on the same {n} points); max |diff| {diff:.1e} mm")

    # 3. two views: OpenCV
    n2 = args.two_view
    K = np.array([[3882.0, 0, 2027.5], [0, 3882.0, 1519.5], [0, 0, 1]]) / 4
    K[2, 2] = 1
    cam = PinholeCamera((1014, 760), K)
    world_from_c0 = look_at([0, -344, 551], [0, 0, 0])
    world_from_c1 = look_at([298, 172, 551], [0, 0, 0])
    c0_from_c1 = invert(world_from_c0) @ world_from_c1
    Xw = np.column_stack([rng.uniform(-150, 150, n2), rng.uniform(-100, 100, n2), rng.uniform(0, 150, n2)])
    X0 = transform_points(invert(world_from_c0), Xw)
    uv0 = cam.project(X0) + rng.normal(0, 0.3, (n2, 2))
    uv1 = cam.project(transform_points(invert(world_from_c1), Xw)) + rng.normal(0, 0.3, (n2, 2))
    import cv2

    c1_from_c0 = invert(c0_from_c1)
    P0 = K @ np.hstack([np.eye(3), np.zeros((3, 1))])
    P1 = K @ c1_from_c0[:3]

    def cv_dlt():
        H = cv2.triangulatePoints(P0, P1, uv0.T, uv1.T)
        return (H[:3] / H[3]).T

    def cv_optimal():
        tx = c1_from_c0[:3, 3]
        S = np.array([[0, -tx[2], tx[1]], [tx[2], 0, -tx[0]], [-tx[1], tx[0], 0]])
        F = np.linalg.inv(K).T @ S @ c1_from_c0[:3, :3] @ np.linalg.inv(K)
        a, b = cv2.correctMatches(F, uv0[None], uv1[None])
        H = cv2.triangulatePoints(P0, P1, a[0].T, b[0].T)
        return (H[:3] / H[3]).T

    def ours_mid():
        return two_view(cam, cam, c0_from_c1, uv0, uv1, optimal=False, allow_behind=True)[0]

    def ours_opt():
        return two_view(cam, cam, c0_from_c1, uv0, uv1, optimal=True, allow_behind=True)[0]

    def rms(P):
        return float(np.sqrt(np.nanmean(np.sum((P - X0) ** 2, axis=1))))

    rows = {}
    for name, fn in [("opencv triangulatePoints (DLT)", cv_dlt), ("opencv correctMatches + DLT", cv_optimal),
                     ("ours midpoint (closest_point)", ours_mid), ("ours optimal (correctMatches)", ours_opt)]:
        t, P = best_of(fn)
        rows[name] = {"s": t, "rms_mm": rms(P)}
    # ours on precomputed rays (the triangulation alone, comparable to the DLT call)
    _, d0 = cam.pixel_to_ray(uv0)
    _, d1 = cam.pixel_to_ray(uv1)
    origins = np.stack([np.zeros((n2, 3)), np.broadcast_to(c0_from_c1[:3, 3], (n2, 3))], axis=1)
    dirs = np.stack([d0, d1 @ c0_from_c1[:3, :3].T], axis=1)
    t, (P, _) = best_of(lambda: closest_point(origins, dirs, allow_behind=True))
    rows["ours closest_point on rays"] = {"s": t, "rms_mm": rms(P)}
    print(f"\n3. two views, {n2:.0e} points, 1014x760 pinholes 600 mm away, 0.3 px noise (camera-0 frame)")
    print("   method                              time (s)   RMS error (mm)")
    for name, r in rows.items():
        print(f"   {name:34s} {r['s']:8.3f}   {r['rms_mm']:8.4f}")

    # 4. mrcal
    with tempfile.TemporaryDirectory() as tmp:
        mr = run_mrcal(d0, d1, c0_from_c1, Path(tmp))
    if isinstance(mr, str):
        print(f"\n4. mrcal: skipped ({mr})")
        results["mrcal"] = {"skipped": mr}
    else:
        print("\n4. mrcal two-view triangulators on the same rays (system Python)")
        for name, (t, P) in mr.items():
            P = np.where(np.all(P == 0, axis=1, keepdims=True), np.nan, P)
            rows[f"mrcal {name}"] = {"s": t, "rms_mm": rms(P)}
            print(f"   mrcal {name:28s} {t:8.3f}   {rms(P):8.4f}   (ours on rays {rows['ours closest_point on rays']['s'] / t:.2f}x the time)")
    results["two_view"] = rows
    if args.json:
        Path(args.json).write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
