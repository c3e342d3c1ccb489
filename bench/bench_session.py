"""The video session on hard hand-held clips with exact truth (issue #11's measure): `tagsight.synth.handheld_clip`
(1080p, 300 frames, tremor, motion blur by temporal supersampling, paper over-exposed 1.3-1.6x, tags of
50-210 px, one and two tags), encoded to H.264 and decoded back, then run through `tagsight.ARPipeline`
(the Rust session): frames with a pose of the right tag among those where it is in view, rotation error
(median, p95, frames off by more than 5 degrees), and frame-to-frame jitter (the angle between the
estimated and the true frame-to-frame rotation, p95) — with the session's corner smoothing and without.

The clips are rendered once and kept in bench/out/clips/ (rendering takes ~0.5 s a frame).
Prints markdown tables and writes them to bench/out/bench_session.md.
"""

from __future__ import annotations

import json
import math
import pathlib
import sys
import time

import numpy as np

import tagsight
import tagsight.track
from tagsight import synth, video

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
from run_all import machine  # noqa: E402

CLIPS = {"one tag (seed 1)": dict(tags=1, seed=1), "two tags (seed 2)": dict(tags=2, seed=2)}
N_FRAMES = 300


def clip(name: str, spec: dict):
    """(mp4 path, truth list) of a clip, rendered and encoded on first use."""
    d = HERE / "out" / "clips"
    d.mkdir(parents=True, exist_ok=True)
    # v2: as many renders per frame as keep every tag's streak continuous (synth.handheld_clip)
    stem = f"handheld_t{spec['tags']}_s{spec['seed']}_n{N_FRAMES}_v2"
    mp4, js = d / f"{stem}.mp4", d / f"{stem}.json"
    if not (mp4.exists() and js.exists()):
        print(f"rendering {name}: {N_FRAMES} frames ...", flush=True)
        truths = []
        with video.open_sink(mp4, fps=30, preset="veryfast", crf=20) as sink:
            for frame, truth in synth.handheld_clip(N_FRAMES, seed=spec["seed"], tags=spec["tags"]):
                sink.write(frame)
                truths.append({"K": np.asarray(truth["K"]).tolist(),
                               "tags": [{"id": int(t["id"]), "R": np.asarray(t["R"]).tolist(),
                                         "corners": np.asarray(t["corners"]).tolist(), "inside": bool(t["inside"]),
                                         "side_px": float(t["side_px"])} for t in truth["tags"]]})
        js.write_text(json.dumps(truths))
    return mp4, json.loads(js.read_text())


def angle(A, B) -> float:
    return math.degrees(tagsight.rotation_angle(np.asarray(A), np.asarray(B)))


def run(mp4, truths, **kw):
    """[(time, records)] of ARPipeline on the clip, and the frames per second of the loop."""
    K = np.asarray(truths[0]["K"])
    pipe = tagsight.ARPipeline(camera=K, cube=False, **kw)
    frames = []
    t0 = time.perf_counter()
    with video.open_source(mp4) as src:
        for fr in src:
            _, recs = pipe.process(fr.image, fr.index / 30.0, draw=False)
            frames.append((fr.index / 30.0, recs))
    return frames, len(frames) / (time.perf_counter() - t0)


def score(frames, truths):
    est = []  # per frame: {tag index: R}
    for (_, recs), tv in zip(frames, truths):
        got = {}
        for r in recs:
            if r["_pose"] is None:
                continue
            c = np.asarray(r["corners"]).mean(0)
            for j, t in enumerate(tv["tags"]):
                if t["id"] == r["id"] and np.linalg.norm(c - np.asarray(t["corners"]).mean(0)) < t["side_px"]:
                    got[j] = r["_pose"].R
        est.append(got)
    in_view = with_pose = 0
    errs, jit = [], []
    for i, tr in enumerate(truths):
        for j, t in enumerate(tr["tags"]):
            if not t["inside"]:
                continue
            in_view += 1
            if j not in est[i]:
                continue
            with_pose += 1
            errs.append(angle(est[i][j], t["R"]))
            if i > 0 and j in est[i - 1]:
                Re = np.asarray(est[i][j]) @ np.asarray(est[i - 1][j]).T
                Rt = np.asarray(t["R"]) @ np.asarray(truths[i - 1]["tags"][j]["R"]).T
                jit.append(angle(Re, Rt))
    e, j = np.array(errs), np.array(jit)
    return dict(in_view=in_view, with_pose=with_pose, med=float(np.median(e)), p95=float(np.percentile(e, 95)),
                off5=int((e > 5).sum()), jit95=float(np.percentile(j, 95)))


def main() -> int:
    lines = []

    def emit(s=""):
        print(s, flush=True)
        lines.append(s)

    emit(f"Machine: {machine()}.\n")
    emit(f"### Hand-held clips with truth ({N_FRAMES} frames, 1920x1080, H.264): `ARPipeline` (the Rust session)\n")
    emit("| clip | smoothing | pose of the right tag (in view) | rotation error median | p95 | frames > 5° | "
         "jitter p95 | speed (fps, 1 thread decode+session) |")
    emit("|---|---|---:|---:|---:|---:|---:|---:|")
    for name, spec in CLIPS.items():
        mp4, truths = clip(name, spec)
        K = np.asarray(truths[0]["K"])
        for label, kw in (("causal: corners (One-Euro)", {}), ("causal: none", {"smooth": False})):
            frames, fps = run(mp4, truths, **kw)
            rows = [(label, score(frames, truths), f"{fps:.1f}")]
            if kw:  # what `tagsight ar` does on a file: raw corners, then the poses smoothed offline
                t0 = time.perf_counter()
                smoothed = tagsight.track.smooth_poses(frames, K)
                ms = (time.perf_counter() - t0) / len(frames) * 1e3
                rows.append(("offline (`tagsight ar` on a file): raw corners + `smooth_poses`", score(smoothed, truths),
                             f"+{ms:.2f} ms/frame"))
            for lab, r, speed in rows:
                emit(f"| {name} | {lab} | {r['with_pose']}/{r['in_view']} ({100 * r['with_pose'] / r['in_view']:.1f}%) | "
                     f"{r['med']:.2f}° | {r['p95']:.2f}° | {r['off5']} | {r['jit95']:.2f}° | {speed} |")
    emit()
    emit("Targets (issue #11): a pose in ≥ 99.5% of the frames in view, rotation error p95 ≤ 1.0°, no frame off "
         "by more than 5°, jitter p95 ≤ 0.8° causal, ≤ 0.4° offline.")
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_session.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
