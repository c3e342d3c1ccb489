"""Decoding under degradations that could hide black ID cells: per stress set, how many tags are read
with a certain ID (right / wrong), with an unsure ID (the truth among the candidates or not), or not
reported. The target (issue #10): no wrong certain ID in any set, over >= 10,000 readings in all.

The sets are those of tests/test_detect.py rendered afresh: over-exposure with motion blur, small tags
with a lone black ID cell under blur and over-exposure, crushed blacks, S-shaped tone curves, limited
range (16-235) video and its expansion back to full range (clipping both ends). 320x240 renders of one
tag of 22-90 px (the lone-black-cell set: 640x480, 22-40 px), seeded per set and frame.

    .venv/bin/python bench/bench_stress.py [--scale 1.0] [--workers 2] [--param decode_tau_id=25 ...]

Prints a markdown table and writes it to bench/out/bench_stress.md.
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import pathlib
import sys
import time
import zlib

import numpy as np

import tagsight
from tagsight import synth
from tagsight.evaluate import match

HERE = pathlib.Path(__file__).resolve().parent
SETS = {
    "over-exposed + motion blur": 4500,
    "lone black ID cell (22-40 px, blur, over-exposed)": 4500,
    "crushed blacks": 4500,
    "S-shaped tone curve": 4500,
    "limited range (16-235)": 3500,
    "limited range expanded (both ends clipped)": 3500,
}  # about 25,000 renders: over 10,000 readings, since about half the tags are too degraded to report


def _s_curve(img, k, m):
    f = lambda v: 1 / (1 + np.exp(-k * (v - m)))  # noqa: E731
    y = (f(img / 255.0) - f(0)) / (f(1) - f(0))
    return (y * 255).round().clip(0, 255).astype(np.uint8)


def stress_frame(kind: str, i: int):
    """Frame `i` of stress set `kind`: (image, truth)."""
    rng = np.random.default_rng([zlib.crc32(kind.encode()), i, 7])
    if kind.startswith("lone black"):
        W, H = 640, 480
        K = tagsight.default_camera(W, H)
        sheet = synth.random_sheet(rng, K, W, H, (22, 40), 50)
        sheet["id"] = int((7, 11, 13, 14)[i % 4])  # one black ID cell among three white ones
        return synth.render_scene(W, H, K, [sheet], gaussian_blur=float(rng.uniform(1.0, 2.2)),
                                  exposure=float(rng.uniform(1.2, 1.9)), seed=rng)
    W, H = 320, 240
    K = tagsight.default_camera(W, H)
    sheet = synth.random_sheet(rng, K, W, H, (22, 90), 45)
    sheet["id"] = int(rng.integers(0, 16))
    if kind.startswith("over-exposed"):
        return synth.render_scene(W, H, K, [sheet], background=120,
                                  motion_blur=(float(rng.uniform(4, 20)), float(rng.uniform(0, 180))),
                                  exposure=float(rng.uniform(1.3, 2.8)), seed=rng)
    mb = (float(rng.uniform(4, 20)), float(rng.uniform(0, 180))) if rng.random() < 0.5 else None
    img, tr = synth.render_scene(W, H, K, [sheet], background=120, gaussian_blur=float(rng.uniform(0.5, 3.5)),
                                 motion_blur=mb, exposure=float(rng.uniform(1.0, 2.5)), seed=rng)
    if kind.startswith("crushed"):
        t = float(rng.uniform(40, 140))
        img = np.clip((img.astype(np.float64) - t) * 255.0 / (255.0 - t), 0, 255).astype(np.uint8)
    elif kind.startswith("S-shaped"):
        img = _s_curve(img, float(rng.uniform(5, 13)), float(rng.uniform(0.4, 0.65)))
    elif kind.endswith("(16-235)"):
        img = (16 + img.astype(np.float64) * 219 / 255).round().astype(np.uint8)
    else:
        img = np.clip((img.astype(np.float64) - 16) * 255 / 219, 0, 255).round().astype(np.uint8)
    return img, tr


COUNTS = ("certain_right", "certain_wrong", "unsure_in", "unsure_out", "missed", "false_pos")


def count(job):
    kind, lo, hi, params = job
    det = tagsight.Detector(**params)
    c = dict.fromkeys(COUNTS, 0)
    for i in range(lo, hi):
        img, truth = stress_frame(kind, i)
        dets = det.detect(img)
        pairs, extra = match(dets, truth["tags"])
        c["false_pos"] += len(extra)
        for t, d in pairs:
            if d is None:
                c["missed"] += 1
            elif d.id_certain:
                c["certain_right" if d.id == t["id"] else "certain_wrong"] += 1
            else:
                c["unsure_in" if t["id"] in (d.id_candidates or [d.id]) else "unsure_out"] += 1
    return kind, c


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scale", type=float, default=1.0, help="fraction of each set's size (default 1)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                    help="a Detector parameter (number or true/false), e.g. decode_tau_id=25; repeatable")
    args = ap.parse_args()
    params = {}
    for kv in args.param:
        name, _, value = kv.partition("=")
        params[name] = {"true": True, "false": False}.get(value.lower(), None)
        if params[name] is None:
            params[name] = float(value)
    sizes = {kind: max(1, int(n * args.scale)) for kind, n in SETS.items()}
    jobs = []
    for kind, n in sizes.items():
        step = max(1, n // (4 * args.workers))
        jobs += [(kind, lo, min(n, lo + step), params) for lo in range(0, n, step)]
    t0 = time.perf_counter()
    totals = {k: dict.fromkeys(COUNTS, 0) for k in SETS}
    with mp.get_context("spawn").Pool(args.workers) as pool:
        for kind, c in pool.imap_unordered(count, jobs):
            for k, v in c.items():
                totals[kind][k] += v
    lines = []

    def emit(s=""):
        print(s, flush=True)
        lines.append(s)

    frames = sum(sizes.values())
    emit(f"### Decoding under stress: certain / unsure / not reported ({frames} renders, one tag each; "
         f"{time.perf_counter() - t0:.0f} s)\n")
    emit("| set | renders | certain, right ID | certain, wrong ID | unsure, truth among the candidates | "
         "unsure, truth not among them | not reported | false positives |")
    emit("|---|---:|---:|---:|---:|---:|---:|---:|")
    all_ = dict.fromkeys(COUNTS, 0)
    for kind, c in totals.items():
        for k, v in c.items():
            all_[k] += v
        emit(f"| {kind} | {sizes[kind]} | {c['certain_right']} | {c['certain_wrong']} | {c['unsure_in']} | "
             f"{c['unsure_out']} | {c['missed']} | {c['false_pos']} |")
    read = all_["certain_right"] + all_["certain_wrong"] + all_["unsure_in"] + all_["unsure_out"]
    emit(f"| **all** | **{frames}** | **{all_['certain_right']}** | **{all_['certain_wrong']}** | "
         f"**{all_['unsure_in']}** | **{all_['unsure_out']}** | **{all_['missed']}** | **{all_['false_pos']}** |")
    emit(f"\n{read} readings (tags reported); target: no wrong certain ID. A tag is \"unsure\" when blur or "
         "clipping could hide a black ID cell: it is reported with `id_certain: false` and its candidate IDs.")
    (HERE / "out").mkdir(exist_ok=True)
    (HERE / "out" / "bench_stress.md").write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
