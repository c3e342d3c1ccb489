"""Drawing speed: tagsight's overlay and cube against the plain OpenCV way, on 1920x1080 BGR frames.

* overlay: a 512x512 template onto a tilted tag of about 100 / 300 / 600 px (sqrt of the quad's area).
  OpenCV: cv2.warpPerspective of the template to the full frame + a warped mask + cv2.copyTo composite
  (bilinear, no edge antialiasing, aliases when the tag is small). tagsight: tagsight.overlay(...,
  inplace=True) with a tagsight.Template (bilinear on the pyramid level with 1-2 texels per pixel,
  antialiased edges, only the quad's bounding box); also with the plain array (area-averaged per call
  when the template is more than twice the tag's size).
* cube: tagsight.draw_cube (back-face culling, flat shading, antialiased faces and edges) against
  cv2.projectPoints + back-face culling in numpy + cv2.fillConvexPoly per visible face +
  cv2.polylines(LINE_AA) for the edges.
* synth: frames per second of tagsight.synth's presets (render + degradations), for reference.

Prints a markdown table and writes it to bench/out/bench_render.md. Best of 40 interleaved runs (the
machine is shared: the minimum is the robust estimate); both libraries with their default threads
(OpenCV's pool, rayon's pool).
"""

from __future__ import annotations

import os
import pathlib
import statistics
import sys
import time

# numpy's OpenBLAS threads spin after every small matrix product and steal a core from both peers.
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")

import cv2
import numpy as np

import tagsight
from tagsight import synth

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import heap  # noqa: E402

heap.steady()  # OpenCV's per-call buffers as steady as ours (see heap.py)

W, H = 1920, 1080
K = tagsight.default_camera(W, H)
OUT = pathlib.Path(__file__).resolve().parent / "out"


def timeit(*fns, reps=40, warm=3):
    """Best-of-``reps`` ms per call of each function, the functions interleaved round by round so a
    load spike on this shared machine hits all of them alike (the minimum is the robust estimate of the
    cost when other processes compete for the cores)."""
    for _ in range(warm):
        for fn in fns:
            fn()
    best = [float("inf")] * len(fns)
    for _ in range(reps):
        for i, fn in enumerate(fns):
            t0 = time.perf_counter()
            fn()
            best[i] = min(best[i], time.perf_counter() - t0)
    return [b * 1e3 for b in best]


def pose_for(side_px):
    R = cv2.Rodrigues(np.array([0.45, -0.3, 0.35]))[0]
    dist = K[0, 0] / side_px
    t = np.array([0.0, 0.0, dist]) - R @ np.array([0.5, 0.5, 0.0])
    return R, t


def cv2_overlay(frame, Hs, tpl, ones):
    warped = cv2.warpPerspective(tpl, Hs, (W, H), flags=cv2.INTER_LINEAR)
    mask = cv2.warpPerspective(ones, Hs, (W, H), flags=cv2.INTER_NEAREST)
    cv2.copyTo(warped, mask, frame)


FACES = [([0, 1, 2, 3], [0, 0, 1]), ([4, 7, 6, 5], [0, 0, -1]), ([0, 4, 5, 1], [0, -1, 0]),
         ([1, 5, 6, 2], [1, 0, 0]), ([2, 6, 7, 3], [0, 1, 0]), ([3, 7, 4, 0], [-1, 0, 0])]
CUBE = np.array([[x, y, z] for z in (0, -1) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1))], np.float64)


def cv2_cube(frame, R, t, rvec):
    pts, _ = cv2.projectPoints(CUBE, rvec, t, K, None)
    pts = pts.reshape(-1, 2)
    cam = -R.T @ t
    ip = np.round(pts * 16).astype(np.int32)
    for idx, n in FACES:
        centre = CUBE[idx].mean(axis=0)
        v = cam - centre
        c = float(np.dot(n, v)) / np.linalg.norm(v)
        if c <= 0:
            continue
        s = 0.35 + 0.65 * c
        cv2.fillConvexPoly(frame, ip[idx], (60 * s, 180 * s, 255 * s), lineType=cv2.LINE_AA, shift=4)
        cv2.polylines(frame, [ip[idx]], True, (40, 40, 40), 2, lineType=cv2.LINE_AA, shift=4)


def main():
    rng = np.random.default_rng(0)
    tpl = cv2.resize(rng.integers(0, 256, (32, 32, 3), dtype=np.uint8), (512, 512), interpolation=cv2.INTER_CUBIC)
    ones = np.full(tpl.shape[:2], 255, np.uint8)
    S = np.array([[1 / 512, 0, 0.5 / 512], [0, 1 / 512, 0.5 / 512], [0, 0, 1]])
    frame = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    rows = []
    T = tagsight.Template(tpl)
    for side in (100, 300, 600):
        R, t = pose_for(side)
        Hm = synth.tag_homography(K, R, t)
        real = np.sqrt(synth._quad_area(synth.tag_corners(Hm)))
        f1, f2, f3 = frame.copy(), frame.copy(), frame.copy()
        ours, ours_arr, ours_copy, ref = timeit(
            lambda: tagsight.overlay(f1, Hm, T, inplace=True),
            lambda: tagsight.overlay(f3, Hm, tpl, inplace=True),
            lambda: tagsight.overlay(frame, Hm, T),
            lambda: cv2_overlay(f2, Hm @ S, tpl, ones),
        )
        rows.append(("overlay", f"{real:.0f} px", ours, ref,
                     f"plain array template: {ours_arr:.3f} ms; returning a copy: {ours_copy:.3f} ms"))
    for side in (100, 300, 600):
        R, t = pose_for(side)
        P = K @ np.column_stack([R, t])
        rvec = cv2.Rodrigues(R)[0]
        f1, f2 = frame.copy(), frame.copy()
        ours, ref = timeit(lambda: tagsight.draw_cube(f1, P, inplace=True), lambda: cv2_cube(f2, R, t, rvec))
        rows.append(("draw_cube", f"{side} px tag", ours, ref, "cv2: projectPoints + fillConvexPoly + polylines(LINE_AA)"))

    lines = [
        f"1920x1080 BGR frame, 512x512 template; best-of-40 ms per call (interleaved); tagsight with {os.cpu_count()} rayon threads, "
        f"OpenCV {cv2.__version__} with {cv2.getNumThreads()} threads. The tagsight column runs right after "
        "OpenCV's full-frame writes each round (cold caches, the conservative figure); the plain-array run "
        "follows it warm (same work when no prefilter is needed).",
        "",
        "| operation | size | tagsight ms | OpenCV ms | OpenCV / tagsight | note |",
        "|---|---|---:|---:|---:|---|",
    ]
    for op, size, ours, ref, note in rows:
        lines.append(f"| {op} | {size} | {ours:.3f} | {ref:.3f} | {ref / ours:.1f}x | {note} |")
    lines += ["", "| synth preset | frame size | ms per frame |", "|---|---|---:|"]
    for name, p in synth.PRESETS.items():
        n = 4
        t0 = time.perf_counter()
        for _ in synth.make_dataset(name, n, seed=1):
            pass
        lines.append(f"| {name} | {p.size[0]}x{p.size[1]} | {(time.perf_counter() - t0) / n * 1e3:.0f} |")
    t0 = time.perf_counter()
    for _ in synth.handheld_sequence(10):
        pass
    lines.append(f"| handheld | 1280x720 | {(time.perf_counter() - t0) / 10 * 1e3:.0f} |")
    text = "\n".join(lines)
    print(text)
    OUT.mkdir(exist_ok=True)
    (OUT / "bench_render.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
