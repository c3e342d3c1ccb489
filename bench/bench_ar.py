"""AR on video: speed of `tagsight ar` on Tag0.mp4 (1920x1080, 554 frames) per stage and end to end, against
a plain OpenCV pipeline doing the same (our detections, cv2.solvePnP IPPE_SQUARE, cv2.warpPerspective
overlay, cv2 drawing), and tracking quality (share of frames with a pose, pose flips, corner jitter) with
and without tracking; plus corner lag/error against ground truth on a synthetic hand-held clip.

Prints markdown tables and writes them to bench/out/bench_ar.md. Run from the project root:
`.venv/bin/python bench/bench_ar.py [--frames N] [--quick]`.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np
import tagsight

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))
import heap  # noqa: E402

heap.steady()  # the OpenCV pipeline's buffers as steady as ours (see heap.py)

ROOT = pathlib.Path(__file__).resolve().parent.parent
TAG0 = ROOT.parent / "shared" / "data" / "course_artag" / "Tag0.mp4"
K_TAG0 = np.array([[1406.08415449821, 2.20679787308599, 1014.13643417416],
                   [0, 1417.99930662800, 566.347754321696],
                   [0, 0, 1]])


def _angle(A, B) -> float:
    return math.degrees(math.acos(float(np.clip((np.trace(np.asarray(A).T @ np.asarray(B)) - 1) / 2, -1, 1))))


# ------------------------------------------------------------------------------------------- speed


def stage_breakdown(path, K, template, max_frames):
    """Our pipeline run sequentially (no I/O threads), each stage timed."""
    from tagsight.ar import run_ar

    with tempfile.TemporaryDirectory() as d:
        s = run_ar(path, os.path.join(d, "o.mp4"), template=template, cube=True, camera=K,
                   poses_path=os.path.join(d, "p.jsonl"), progress=False, threads=False, max_frames=max_frames)
    return s


def opencv_pipeline(path, K, template, max_frames):
    """The same job with OpenCV doing the work: cv2.VideoCapture decode, our detector (full frame every
    frame, as a plain pipeline would), cv2.solvePnP(IPPE_SQUARE), cv2.warpPerspective + mask composite,
    cv2.projectPoints + fillConvexPoly/polylines (antialiased) cube, PyAV libx264 encode (same encoder
    settings as ours: OpenCV's pip wheels cannot write H.264)."""
    import cv2

    import tagsight
    from tagsight.video import open_sink

    det = tagsight.Detector()
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise RuntimeError(f"cv2 cannot open {path}")
    fps = cap.get(cv2.CAP_PROP_FPS) or 30.0
    t = {k: 0.0 for k in ("decode", "detect", "pose", "overlay", "cube", "encode")}
    obj = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], np.float64)
    cube = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, -1], [1, 0, -1], [1, 1, -1], [0, 1, -1]],
                    np.float64)
    faces = [(0, 1, 2, 3), (4, 5, 6, 7), (0, 1, 5, 4), (1, 2, 6, 5), (2, 3, 7, 6), (3, 0, 4, 7)]
    th, tw = template.shape[:2]
    tsq = np.array([[0, 0], [tw - 1, 0], [tw - 1, th - 1], [0, th - 1]], np.float32)
    dist = np.zeros(5)
    n = 0
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory() as d:
        sink = open_sink(os.path.join(d, "cv.mp4"), fps=fps)
        try:
            while max_frames is None or n < max_frames:
                a = time.perf_counter()
                ok, frame = cap.read()
                b = time.perf_counter()
                t["decode"] += b - a
                if not ok:
                    break
                dets = det.detect(frame)
                c = time.perf_counter()
                t["detect"] += c - b
                for dd in dets:
                    corners = np.asarray(dd.corners, np.float64)
                    c0 = time.perf_counter()
                    okp, rvec, tvec = cv2.solvePnP(obj, corners, K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
                    c1 = time.perf_counter()
                    t["pose"] += c1 - c0
                    Hm = cv2.getPerspectiveTransform(tsq, corners.astype(np.float32))
                    warped = cv2.warpPerspective(template, Hm, (frame.shape[1], frame.shape[0]),
                                                 flags=cv2.INTER_LINEAR)
                    mask = np.zeros(frame.shape[:2], np.uint8)
                    cv2.fillConvexPoly(mask, np.round(corners * 16).astype(np.int32), 255, cv2.LINE_AA, 4)
                    m = cv2.merge([mask] * 3)
                    frame = cv2.add(cv2.multiply(frame, 255 - m, scale=1 / 255), cv2.multiply(warped, m, scale=1 / 255))
                    c2 = time.perf_counter()
                    t["overlay"] += c2 - c1
                    if okp:
                        p, _ = cv2.projectPoints(cube, rvec, tvec, K, dist)
                        p = p.reshape(-1, 2)
                        R = cv2.Rodrigues(rvec)[0]
                        cam = (R @ cube.T + tvec).T
                        order = []
                        for f in faces:
                            q = cam[list(f)]
                            nrm = np.cross(q[1] - q[0], q[2] - q[0])
                            if np.dot(nrm, q.mean(0)) < 0:  # facing the camera
                                order.append((q[:, 2].mean(), f, abs(np.dot(nrm, q.mean(0))) /
                                              (np.linalg.norm(nrm) * np.linalg.norm(q.mean(0)))))
                        for _, f, shade in sorted(order, reverse=True):
                            poly = np.round(p[list(f)] * 16).astype(np.int32)
                            col = tuple(int(v * (0.35 + 0.65 * shade)) for v in (60, 180, 255))
                            cv2.fillConvexPoly(frame, poly, col, cv2.LINE_AA, 4)
                            cv2.polylines(frame, [poly], True, (40, 40, 40), 2, cv2.LINE_AA, 4)
                    t["cube"] += time.perf_counter() - c2
                e = time.perf_counter()
                sink.write(frame)
                t["encode"] += time.perf_counter() - e
                n += 1
        finally:
            e = time.perf_counter()
            sink.close()
            t["encode"] += time.perf_counter() - e
            cap.release()
    total = time.perf_counter() - t0
    return {"frames": n, "seconds": total, "fps": n / total, "timings": t}


def whole_cli(path, cam_json, template_png, max_frames):
    """The real command, end to end (startup, decode, processing, encode, poses file), wall clock."""
    with tempfile.TemporaryDirectory() as d:
        args = [sys.executable, "-m", "tagsight", "ar", str(path), "-o", os.path.join(d, "o.mp4"), "--cube",
                "--template", str(template_png), "--camera", str(cam_json), "--poses", os.path.join(d, "p.jsonl"),
                "-q"]
        env = dict(os.environ)
        if max_frames is not None:
            # Cut the input for quick runs (the command has no frame limit).
            from tagsight.video import open_sink, open_source

            short = os.path.join(d, "short.mp4")
            with open_sink(short, fps=30, crf=18) as s:
                for i, fr in enumerate(open_source(path)):
                    if i >= max_frames:
                        break
                    s.write(fr.image)
            args[4] = short
        import resource

        best = None
        for _ in range(2):  # the better of two runs: a shared machine's other jobs only ever slow one down
            ru0 = resource.getrusage(resource.RUSAGE_CHILDREN)
            t0 = time.perf_counter()
            r = subprocess.run(args, capture_output=True, text=True, env=env, cwd=str(ROOT))
            dt = time.perf_counter() - t0
            ru1 = resource.getrusage(resource.RUSAGE_CHILDREN)
            if r.returncode != 0:
                raise RuntimeError(f"tagsight ar failed: {r.stderr.strip()}")
            cpu = (ru1.ru_utime - ru0.ru_utime) + (ru1.ru_stime - ru0.ru_stime)
            if best is None or dt < best[0]:
                best = (dt, cpu)
        recs = [json.loads(line) for line in open(os.path.join(d, "p.jsonl"))]
    frames = [r for r in recs if "frame" in r]  # the first line is the header record
    n = len(frames)
    dt, cpu = best
    return {"frames": n, "seconds": dt, "fps": n / dt, "cpu_ms": 1e3 * cpu / n, **pose_smoothness(frames)}


def pose_smoothness(frames):
    """What a viewer of the output sees, from the poses file of `tagsight ar`: frames with a pose of the tag,
    frames whose rotation is more than 5 degrees off the mean of its two neighbours' (a jump that comes
    back), and the largest rotation step between consecutive frames."""
    Rs = []
    for f in frames:
        d = [x for x in f["detections"] if x.get("pose")]
        Rs.append(np.asarray(d[0]["pose"]["R"]) if d else None)
    off = []
    for i in range(1, len(Rs) - 1):
        a, b, c = Rs[i - 1], Rs[i], Rs[i + 1]
        if a is None or b is None or c is None:
            continue
        # The mean of the neighbours' rotations: the midpoint of the geodesic from a to c.
        mid = tagsight.rodrigues(tagsight.rvec_from_matrix(c @ a.T) / 2) @ a
        off.append(_angle(b, mid))
    steps = [_angle(a, b) for a, b in zip(Rs, Rs[1:]) if a is not None and b is not None]
    return {"with_pose": sum(r is not None for r in Rs), "off5": sum(o > 5 for o in off),
            "max_off": max(off, default=float("nan")), "max_step": max(steps, default=float("nan"))}


# ------------------------------------------------------------------------------------------ quality


WIN = 7


def _windows(tracks):
    """Start indices of the 7-frame windows in which the tag is present in every frame."""
    return [k for k in range(len(tracks) - WIN + 1) if all(s is not None for s in tracks[k:k + WIN])]


def _sg_residual(tracks, windows):
    """Corner jitter: RMS residual of each corner coordinate from a local quadratic fit over 7 consecutive
    frames (Savitzky–Golay), over the given windows."""
    win = WIN
    x = np.arange(win) - win // 2
    A = np.vander(x, 3)
    P = A @ np.linalg.pinv(A)  # projection onto quadratics
    res = []
    for k in windows:
        seg = tracks[k:k + win]
        if any(s is None for s in seg):
            continue
        Y = np.asarray(seg).reshape(win, -1)
        res.append((Y - P @ Y)[win // 2])
    return float(np.sqrt(np.mean(np.square(res)))) if res else float("nan")


def tracking_quality(path, K, max_frames):
    """Runs the pipeline (no drawing) in three modes on the same frames; returns per-mode metrics."""
    from tagsight.ar import ARPipeline
    from tagsight.video import open_source

    modes = {"no tracking": dict(track=False), "tracking, no smoothing": dict(track=True, smooth=False),
             "tracking (default)": dict(track=True)}
    pipes = {m: ARPipeline(camera=K, cube=False, **kw) for m, kw in modes.items()}
    out = {m: {"corners": [], "R": [], "err": [], "bridged": 0} for m in modes}
    n = 0
    for fr in open_source(path):
        if max_frames is not None and n >= max_frames:
            break
        for m, p in pipes.items():
            _, recs = p.process(fr.image, fr.time, draw=False)
            r = recs[0] if recs else None
            o = out[m]
            o["corners"].append(None if r is None else np.asarray(r["corners"]))
            o["R"].append(None if r is None or r["pose"] is None else np.asarray(r["pose"]["R"]))
            if r is not None and r["pose"] is not None:
                o["err"].append(r["pose"]["reprojection_error"])
            o["bridged"] += r is not None and r["state"] == "bridged"
        n += 1
    # Jitter is compared on the same frames for every mode: where the detector alone saw the tag.
    common = _windows(out["no tracking"]["corners"])
    rows = {}
    for m, o in out.items():
        Rs = o["R"]
        steps = [_angle(a, b) for a, b in zip(Rs, Rs[1:]) if a is not None and b is not None]
        rows[m] = {
            "frames": n,
            "with_pose": sum(r is not None for r in Rs),
            "bridged": o["bridged"],
            "flips": sum(s > 20 for s in steps),
            "max_step": max(steps) if steps else float("nan"),
            "jitter": _sg_residual(o["corners"], common),
            "err": float(np.median(o["err"])) if o["err"] else float("nan"),
        }
    return rows


def synthetic_lag(n_frames, seed=7):
    """Corner error against ground truth on a synthetic 1280x720 hand-held clip (blur, noise), per mode;
    the same frames with extra Gaussian noise (0.5 px) on the detected corners is not possible through the
    detector, so the clip itself is the test."""
    from tagsight import synth
    from tagsight.ar import ARPipeline

    K = tagsight.default_camera(1280, 720)
    frames = list(synth.handheld_sequence(n_frames, 1280, 720, seed=seed, K=K))
    rows = {}
    for m, kw in {"no tracking": dict(track=False), "tracking, no smoothing": dict(track=True, smooth=False),
                  "tracking (default)": dict(track=True)}.items():
        p = ARPipeline(camera=K, cube=False, **kw)
        errs, rots = [], []
        for f, tr in frames:
            _, recs = p.process(f, tr["time"], draw=False)
            if recs:
                gt = tr["tags"][0]
                errs.append(np.abs(np.asarray(recs[0]["corners"]) - gt["corners"]).max())
                if recs[0]["pose"]:
                    rots.append(_angle(recs[0]["pose"]["R"], gt["R"]))
        rows[m] = {"frames": len(frames), "found": len(errs), "median": float(np.median(errs)),
                   "p95": float(np.percentile(errs, 95)), "rot": float(np.median(rots)) if rots else float("nan")}
    return rows


# --------------------------------------------------------------------------------------------- main


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=None, help="limit Tag0 frames (default all 554)")
    ap.add_argument("--quick", action="store_true", help="150 frames, short synthetic clip")
    args = ap.parse_args()
    if args.quick and args.frames is None:
        args.frames = 150
    if not TAG0.exists():
        print(f"bench_ar: {TAG0} not found; skipping", file=sys.stderr)
        return 0
    from tagsight import synth
    from tagsight.video import write_image

    template = synth.make_template_image(512)
    md = []

    def emit(s=""):
        print(s, flush=True)
        md.append(s)

    with tempfile.TemporaryDirectory() as d:
        cam = pathlib.Path(d) / "cam.json"
        cam.write_text(json.dumps({"K": K_TAG0.tolist()}))
        tpl = pathlib.Path(d) / "tpl.png"
        write_image(tpl, template)

        whole = whole_cli(TAG0, cam, tpl, args.frames)
        ours = stage_breakdown(TAG0, K_TAG0, template, args.frames)
        cv = opencv_pipeline(TAG0, K_TAG0, template, args.frames)

    n = ours["frames"]
    emit(f"### Speed: `tagsight ar` on Tag0.mp4 (1920x1080, {n} frames, template + cube + poses file)\n")
    emit(f"Whole command, wall clock, including start-up, decode and encode: **{whole['fps']:.1f} fps** "
         f"({whole['seconds']:.1f} s for {whole['frames']} frames, the better of two runs; decode and encode in "
         f"background threads). CPU time: {whole['cpu_ms']:.1f} ms per frame over all threads (FFmpeg's "
         f"decoder and x264's encoder included), so two free cores could run it at most at "
         f"{2000 / whole['cpu_ms']:.0f} fps.\n")
    emit("Per stage (ms per frame, pipelines run sequentially for the breakdown):\n")
    emit("| stage | tagsight | plain OpenCV | what OpenCV does there |")
    emit("|---|---:|---:|---|")
    to, tc = ours["timings"], cv["timings"]
    nc = cv["frames"]
    rows = [
        ("decode", to["decode"], tc["decode"], "cv2.VideoCapture.read (to BGR); ours keeps YUV 4:2:0 and the luma"),
        ("detect", to["detect"] + to["align"], tc["detect"], "our detector on the full frame (no tracking)"),
        ("pose", to["pose"], tc["pose"], "cv2.solvePnP IPPE_SQUARE"),
        ("overlay", to["overlay"], tc["overlay"], "cv2.warpPerspective + AA mask composite"),
        ("cube", to["cube"], tc["cube"], "cv2.projectPoints + fillConvexPoly/polylines AA"),
        ("draw: YUV <-> BGR of the drawn region", to["copy"], 0.0, "(draws on the BGR frame)"),
        ("encode (H.264)", to["encode"], tc["encode"], "PyAV libx264 ultrafast (same), from BGR via swscale"),
    ]
    for name, a, b, what in rows:
        emit(f"| {name} | {1e3 * a / n:.2f} | {1e3 * b / nc:.2f} | {what} |")
    emit(f"| **whole (sequential)** | **{ours['fps']:.1f} fps** | **{cv['fps']:.1f} fps** | |")
    emit(f"\nours/OpenCV whole-pipeline speed ratio (sequential): {ours['fps'] / cv['fps']:.2f}x. "
         f"tagsight's detect row includes tracking (search in a crop around the predicted tag, "
         f"{ours['stats']['full_searches']} full-frame searches in {n} frames, and bridging by alignment: "
         f"{1e3 * to['align'] / n:.2f} ms/frame of it).\n")

    q = tracking_quality(TAG0, K_TAG0, args.frames)
    emit(f"### Tracking quality on Tag0.mp4 ({n} frames, real K)\n")
    emit("| mode | frames with a pose | bridged | pose flips (>20°/frame) | largest rotation step | "
         "corner jitter (px RMS) | median reprojection error (px) |")
    emit("|---|---:|---:|---:|---:|---:|---:|")
    for m, r in q.items():
        emit(f"| {m} | {r['with_pose']} ({100.0 * r['with_pose'] / r['frames']:.1f}%) | {r['bridged']} | "
             f"{r['flips']} | {r['max_step']:.1f}° | {r['jitter']:.3f} | {r['err']:.3f} |")
    emit("\nCorner jitter: RMS residual of each corner coordinate from a local quadratic fit over 7 consecutive "
         "frames, on the same windows for every mode (those where the detector alone sees the tag in all 7); "
         "real hand-held motion that is not locally quadratic counts too, equally for every mode.\n")
    emit(f"What the real command writes (`tagsight ar` on the file: tracking and the offline smoother, the poses "
         f"file of the speed run above): a pose in **{whole['with_pose']} of {whole['frames']}** frames; "
         f"**{whole['off5']}** frames more than 5° off the mean of their two neighbours' rotations (the largest "
         f"{whole['max_off']:.2f}°); the largest rotation step between consecutive frames {whole['max_step']:.2f}°.\n")

    nf = 45 if args.quick else 90
    s = synthetic_lag(nf)
    emit(f"### Corner error against ground truth: synthetic 1280x720 hand-held clip ({nf} frames, "
         "motion blur, noise)\n")
    emit("| mode | frames found | corner error median (px) | 95th percentile (px) | rotation error median |")
    emit("|---|---:|---:|---:|---:|")
    for m, r in s.items():
        emit(f"| {m} | {r['found']}/{r['frames']} | {r['median']:.3f} | {r['p95']:.3f} | {r['rot']:.2f}° |")
    emit("\nThe One-Euro filter's lag shows here: the detector's corners on this clip are already within a few "
         "hundredths of a pixel, so smoothing can only add error while the camera moves.")

    outdir = ROOT / "bench" / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "bench_ar.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
