"""Geometry benchmark: (a) batch homographies against OpenCV in a Python loop and a numpy-vectorised
DLT; (b) the handout's raw DLT conditioning; (c) pose accuracy on noisy synthetic tag corners against
cv2.solvePnP(SOLVEPNP_IPPE_SQUARE) and the handout's plain method.

Prints markdown tables and writes them to bench/out/bench_geometry.md. Sizes are kept modest (the
machine is shared); set TAGSIGHT_BENCH_SCALE=4 for a longer run.
"""

from __future__ import annotations

import os
import pathlib
import sys
import time

import cv2
import numpy as np

import tagsight as ts

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from run_all import machine  # noqa: E402
import heap  # noqa: E402

heap.steady()  # OpenCV's buffers as steady as ours (see heap.py)

SCALE = float(os.environ.get("TAGSIGHT_BENCH_SCALE", "1"))
cv2.setNumThreads(1)

# The course video's intrinsics (../shared/data/course_artag/README.md) without the skew term, because
# OpenCV's projectPoints / undistortPoints / solvePnP ignore K[0,1]; with skew the comparison would
# penalise OpenCV for a model it does not have.
K = np.array([[1406.08415449821, 0.0, 1014.13643417416], [0.0, 1417.99930662800, 566.347754321696], [0.0, 0.0, 1.0]])
W, H_IMG = 1920, 1080
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])

out_lines: list[str] = []


def emit(s: str = "") -> None:
    print(s, flush=True)
    out_lines.append(s)


def best_time(f, repeat=3):
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        f()
        best = min(best, time.perf_counter() - t0)
    return best


# --------------------------------------------------------------------------------------------------
# (a) batch homography


def numpy_dlt_4pt(src, dst):
    """Vectorised 4-point DLT with h33 = 1: one batched 8x8 solve (np.linalg.solve), Hartley-normalised."""
    def norm(p):
        c = p.mean(1, keepdims=True)
        s = np.sqrt(2) / np.linalg.norm(p - c, axis=2).mean(1)
        T = np.zeros((len(p), 3, 3))
        T[:, 0, 0] = T[:, 1, 1] = s
        T[:, 0, 2] = -s * c[:, 0, 0]
        T[:, 1, 2] = -s * c[:, 0, 1]
        T[:, 2, 2] = 1
        return (p - c) * s[:, None, None], T

    s, Ts = norm(src)
    d, Td = norm(dst)
    B = len(src)
    A = np.zeros((B, 8, 8))
    b = np.zeros((B, 8))
    x, y = s[..., 0], s[..., 1]
    u, v = d[..., 0], d[..., 1]
    A[:, 0::2, 0] = x
    A[:, 0::2, 1] = y
    A[:, 0::2, 2] = 1
    A[:, 0::2, 6] = -u * x
    A[:, 0::2, 7] = -u * y
    A[:, 1::2, 3] = x
    A[:, 1::2, 4] = y
    A[:, 1::2, 5] = 1
    A[:, 1::2, 6] = -v * x
    A[:, 1::2, 7] = -v * y
    b[:, 0::2] = u
    b[:, 1::2] = v
    h = np.linalg.solve(A, b[..., None])[..., 0]
    Hn = np.concatenate([h, np.ones((B, 1))], axis=1).reshape(B, 3, 3)
    Hs = np.linalg.inv(Td) @ Hn @ Ts
    return Hs / Hs[:, 2:3, 2:3]


def random_quads(rng, B):
    """B random convex tag images in a 1920x1080 frame."""
    c = rng.uniform([200, 200], [W - 200, H_IMG - 200], size=(B, 1, 2))
    size = rng.uniform(30, 300, size=(B, 1, 1))
    ang = rng.uniform(0, 2 * np.pi, size=B)
    rot = np.stack([np.stack([np.cos(ang), -np.sin(ang)], -1), np.stack([np.sin(ang), np.cos(ang)], -1)], -2)
    base = (SQUARE - 0.5)[None] * size
    q = np.einsum("bij,bnj->bni", rot, base) + c
    q += rng.uniform(-0.12, 0.12, size=(B, 4, 2)) * size  # perspective-like irregularity
    return q


def cpu_steal() -> tuple:
    """(steal, total) jiffies of all CPUs from /proc/stat ((0, 1) where there is none): the time the
    hypervisor gave this VM's virtual cores to others."""
    try:
        f = [int(v) for v in pathlib.Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
        return f[7], sum(f[:8])
    except (OSError, ValueError, IndexError):
        return 0, 1


def interleaved(f, rounds=25):
    """Best and median seconds of ``f(1)`` (one thread) and ``f(0)`` (all cores), run alternately in one
    process so both see the same machine; and the CPU steal (%) over the runs. On a shared VM the second
    virtual core is often half taken (steal), so one-off timings of the two scatter by up to 2x; the
    best of many alternating rounds is the machine's capacity, the median what a run meets."""
    f(1), f(0)
    t = {1: [], 0: []}
    s0, a0 = cpu_steal()
    for _ in range(rounds):
        for n in (1, 0):
            t0 = time.perf_counter()
            f(n)
            t[n].append(time.perf_counter() - t0)
    s1, a1 = cpu_steal()
    steal = 100.0 * (s1 - s0) / max(a1 - a0, 1)
    return (min(t[1]), float(np.median(t[1]))), (min(t[0]), float(np.median(t[0]))), steal


def bench_batch():
    rng = np.random.default_rng(0)
    B = int(200_000 * SCALE)
    src = np.broadcast_to(SQUARE, (B, 4, 2)).copy()
    dst = random_quads(rng, B)
    src32, dst32 = src.astype(np.float32), dst.astype(np.float32)
    ts.homographies(src[:1000], dst[:1000])  # warm the thread pool

    rows = []
    cores = os.cpu_count() or 1
    (t_ts1, m_ts1), (t_ts, m_ts), steal = interleaved(lambda n: ts.homographies(src, dst, threads=n))
    (t_raw1, _), (t_raw2, _), _ = interleaved(lambda n: ts.homographies(src, dst, normalize=False, threads=n), 8)
    t_ts32 = best_time(lambda: ts.homographies(src32, dst32))
    t_raw = t_raw2
    t_np = best_time(lambda: numpy_dlt_4pt(src, dst), repeat=2)
    n_loop = min(B, int(20_000 * SCALE))

    def cv_loop():
        for i in range(n_loop):
            cv2.findHomography(src[i], dst[i], 0)

    def cv_gpt_loop():
        for i in range(n_loop):
            cv2.getPerspectiveTransform(src32[i], dst32[i])

    t_cv = best_time(cv_loop, repeat=2) / n_loop * B
    t_gpt = best_time(cv_gpt_loop, repeat=2) / n_loop * B

    # Accuracy: max corner transfer error of each method on these (exact) correspondences.
    def max_err(Hs, n=2000):
        p = np.einsum("bij,bnj->bni", Hs[:n], np.concatenate([src[:n], np.ones((n, 4, 1))], 2))
        return np.abs(p[..., :2] / p[..., 2:] - dst[:n]).max()

    Hts = ts.homographies(src, dst)
    e_ts = max_err(Hts)
    e_ts32 = max_err(ts.homographies(src32, dst32))
    e_raw = max_err(ts.homographies(src, dst, normalize=False))
    e_np = max_err(numpy_dlt_4pt(src[:2000], dst[:2000]))
    e_cv = max_err(np.stack([cv2.findHomography(src[i], dst[i], 0)[0] for i in range(2000)]))
    e_gpt = max_err(np.stack([cv2.getPerspectiveTransform(src32[i], dst32[i]) for i in range(2000)]))

    for name, t, e in [
        (f"`tagsight.homographies` float64 (Rust, {cores} threads)", t_ts, e_ts),
        ("`tagsight.homographies` float64, 1 thread", t_ts1, e_ts),
        ("`tagsight.homographies` float32 input", t_ts32, e_ts32),
        ("`tagsight.homographies(normalize=False)` (the handout's raw DLT)", t_raw, e_raw),
        ("numpy vectorised DLT (batched 8x8 solve)", t_np, e_np),
        ("`cv2.findHomography(src, dst, 0)` Python loop", t_cv, e_cv),
        ("`cv2.getPerspectiveTransform` Python loop", t_gpt, e_gpt),
    ]:
        rows.append((name, t / B * 1e9, B / t / 1e6, t_cv / t, e))

    emit(f"{cores}-thread / 1-thread speed-up: **{t_ts1 / t_ts:.2f}x** best of 25 alternating rounds "
         f"({B / t_ts1 / 1e6:.2f} → {B / t_ts / 1e6:.2f} M/s; medians {B / m_ts1 / 1e6:.2f} → {B / m_ts / 1e6:.2f} M/s, "
         f"{m_ts1 / m_ts:.2f}x), CPU steal {steal:.0f}% during the runs; raw DLT {t_raw1 / t_raw2:.2f}x. "
         "2.00 is perfect; on a shared VM the steal takes it from the second core.\n")
    emit(f"### Batch homography: {B} four-point homographies (tag square → random 1080p quads)\n")
    emit("| method | ns / homography | million / s | speed-up vs cv2.findHomography loop | max corner error (px) |")
    emit("|---|---:|---:|---:|---:|")
    for name, ns, mps, ratio, e in rows:
        emit(f"| {name} | {ns:,.0f} | {mps:.2f} | {ratio:.1f}x | {e:.1e} |")
    emit()

    # N = 20 noisy points per homography: the LM path.
    Bn = int(5_000 * SCALE)
    s20 = rng.uniform(0, 1, size=(Bn, 20, 2))
    Ht = np.stack([ts.homography(SQUARE, q) for q in dst[:Bn]])
    p = np.einsum("bij,bnj->bni", Ht, np.concatenate([s20, np.ones((Bn, 20, 1))], 2))
    d20 = p[..., :2] / p[..., 2:] + rng.normal(scale=1.0, size=(Bn, 20, 2))
    t_lm = best_time(lambda: ts.homographies(s20, d20))
    t_cv20 = best_time(lambda: [cv2.findHomography(s20[i], d20[i], 0) for i in range(Bn)], repeat=2)
    H_lm = ts.homographies(s20, d20)
    H_cv = [cv2.findHomography(s20[i], d20[i], 0)[0] for i in range(Bn)]

    def cost(Hm, i):
        q = np.c_[s20[i], np.ones(20)] @ Hm.T
        return ((q[:, :2] / q[:, 2:] - d20[i]) ** 2).sum()

    c_ts = np.array([cost(H_lm[i], i) for i in range(Bn)])
    c_cv = np.array([cost(H_cv[i], i) for i in range(Bn)])
    emit(f"### {Bn} homographies from 20 noisy points each (σ = 1 px): DLT + Levenberg–Marquardt\n")
    emit("| method | µs / homography | speed-up | mean Σ‖dst − H(src)‖² | items where worse than cv2 (rel. 1e-9) |")
    emit("|---|---:|---:|---:|---:|")
    emit(f"| `tagsight.homographies` | {t_lm / Bn * 1e6:.2f} | {t_cv20 / t_lm:.1f}x | {c_ts.mean():.4f} | {(c_ts > c_cv * (1 + 1e-9)).sum()} |")
    emit(f"| `cv2.findHomography(src, dst, 0)` loop | {t_cv20 / Bn * 1e6:.2f} | 1.0x | {c_cv.mean():.4f} | – |")
    emit()


# --------------------------------------------------------------------------------------------------
# (b) conditioning of the raw DLT


def cond8(A):
    """σ1 / σ8 of the DLT matrix: the conditioning of its 1-D null space (σ9 = 0 on exact data)."""
    sv = np.linalg.svd(A, compute_uv=False)
    return sv[0] / sv[7]


def bench_conditioning():
    rng = np.random.default_rng(1)
    emit("### The handout's raw DLT (`normalize=False`) vs Hartley normalisation (exact data, no refinement)\n")
    emit("| correspondences | cond(A) raw | cond(A) normalised | max error raw (px) | max error normalised (px) |")
    emit("|---|---:|---:|---:|---:|")
    Hpp = np.array([[0.9, 0.1, 300.0], [0.05, 1.1, 200.0], [1e-4, 2e-4, 1.0]])
    cases = []
    quads = random_quads(rng, 50)
    cases.append(("tag square (unit) → 1080p corners, N = 4", [(SQUARE, q) for q in quads]))
    pp = []
    for _ in range(50):
        s = rng.uniform(0, [W, H_IMG], size=(20, 2))
        q = np.c_[s, np.ones(20)] @ Hpp.T
        pp.append((s, q[:, :2] / q[:, 2:]))
    cases.append(("1080p pixels → pixels, N = 20", pp))
    for name, pairs in cases:
        cr, cn, er, en = [], [], [], []
        for s, d in pairs:
            cr.append(cond8(ts.dlt_matrix(s, d)))
            cn.append(cond8(ts.dlt_matrix(ts.hartley_normalize(s)[0], ts.hartley_normalize(d)[0])))
            for norm, acc in ((False, er), (True, en)):
                Hm = ts.homography(s, d, normalize=norm, refine=False)
                q = np.c_[s, np.ones(len(s))] @ Hm.T
                acc.append(np.abs(q[:, :2] / q[:, 2:] - d).max())
        emit(f"| {name} | {np.median(cr):.1e} | {np.median(cn):.1e} | {np.median(er):.1e} | {np.median(en):.1e} |")
    emit("\n(medians over 50 cases; cond(A) = σ1/σ8 of the DLT matrix A, the conditioning of its null space.)\n")


# --------------------------------------------------------------------------------------------------
# (c) pose accuracy


def random_pose(rng):
    """A camera 3–15 tag sides away, tilt up to 60°, tag fully inside the 1920x1080 frame."""
    obj = ts.tag_object_points(1.0)
    while True:
        ax = rng.normal(size=3)
        ax /= np.linalg.norm(ax)
        R = ts.rodrigues(ax * np.radians(rng.uniform(0, 60)))
        d = rng.uniform(3, 15)
        t = np.array([rng.uniform(-0.35, 0.35) * d, rng.uniform(-0.2, 0.2) * d, d]) - R @ [0.5, 0.5, 0]
        img = ts.project(obj, K, R, t)
        if np.all((img > 5) & (img < [W - 5, H_IMG - 5])):
            return R, t, img


def rot_err(A, B):
    return np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


def ippe_square(img):
    s = 1.0
    obj = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
    _, rv, tv = cv2.solvePnP(obj, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    Rc = cv2.Rodrigues(rv)[0]
    return Rc @ np.diag([1.0, -1.0, -1.0]), tv.ravel() + Rc @ [-s / 2, s / 2, 0]


def handout(img):
    Hm = ts.homography(SQUARE, img, normalize=False, refine=False)
    p = ts.pose_from_homography(Hm, K, method="handout")
    ortho_err.append(np.abs(p.R.T @ p.R - np.eye(3)).max())
    return ts.rodrigues(p.rvec), p.t  # its R is not orthonormal: measured by its nearest rotation


ortho_err: list = []


def tagsight_plain(img):
    p = ts.pose_from_homography(ts.homography(SQUARE, img), K)
    return p.R, p.t


def tagsight_full(img):
    p = ts.estimate_pose(img, K)
    return p.R, p.t


def bench_pose():
    rng = np.random.default_rng(2)
    n = int(1000 * SCALE)
    methods = [
        ("`tagsight.estimate_pose` (IPPE + LM, both solutions)", tagsight_full),
        ("`cv2.solvePnP(SOLVEPNP_IPPE_SQUARE)`", ippe_square),
        ("tagsight `pose_from_homography` (fixed, no refinement)", tagsight_plain),
        ("handout's plain method (raw DLT, det rule, no orthogonalisation)", handout),
    ]
    emit(f"### Pose accuracy: {n} random poses per noise level (tag 3–15 sides away, tilt 0–60°, 1920x1080, "
         "real K without skew), Gaussian corner noise σ\n")
    emit("| σ (px) | method | median rot. err (°) | mean rot. err (°) | median transl. err (% of distance) | flips (rot. err > 10°) | µs / pose |")
    emit("|---:|---|---:|---:|---:|---:|---:|")
    poses = [random_pose(rng) for _ in range(n)]
    summary = {}
    for sigma in (0.1, 0.5, 1.0, 2.0):
        noisy = [img + rng.normal(scale=sigma, size=(4, 2)) for _, _, img in poses]
        for name, f in methods:
            t0 = time.perf_counter()
            est = [f(img) for img in noisy]
            us = (time.perf_counter() - t0) / n * 1e6
            re = np.array([rot_err(Re, R) for (Re, _), (R, _, _) in zip(est, poses)])
            te = np.array([np.linalg.norm(te_ - t) / np.linalg.norm(t + R @ [0.5, 0.5, 0]) for (_, te_), (R, t, _) in zip(est, poses)])
            summary[(sigma, name)] = np.median(re)
            emit(f"| {sigma} | {name} | {np.median(re):.3f} | {re.mean():.3f} | {100 * np.median(te):.3f} | "
                 f"{100 * (re > 10).mean():.1f}% | {us:.1f} |")
    emit()
    emit(f"The handout's R = [r1, r2, r1×r2] is not a rotation on noisy corners: median max|RᵀR − I| = "
         f"{np.median(ortho_err):.3f} over all its estimates above (its rotation error is measured on the nearest "
         "rotation, which is exactly what the fixed method returns; the two rows differ only there, since in the "
         "handout's own frame the det rule and t_z > 0 agree).\n")
    ok = all(summary[(s, methods[0][0])] <= summary[(s, methods[1][0])] for s in (0.1, 0.5, 1.0, 2.0))
    emit(f"Median rotation error of `estimate_pose` no worse than IPPE_SQUARE at every noise level: **{'yes' if ok else 'NO'}**.\n")


def main():
    emit(f"Machine: {machine()}; OpenCV {cv2.__version__} (1 thread), numpy {np.__version__}.\n")
    bench_batch()
    bench_conditioning()
    bench_pose()
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_geometry.md").write_text("\n".join(out_lines) + "\n")


if __name__ == "__main__":
    main()
