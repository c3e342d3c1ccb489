"""Detector accuracy on `tagsight.synth` presets against exact ground truth: recall, false positives,
wrong IDs and orientations, corner RMS error and pose rotation error.

``tagsight.evaluate.evaluate("hard", 100)`` measures the default detector on 100 frames of a preset;
``summary(...)`` condenses it. bench/bench_detect.py makes the README table with it; the tests assert
on smaller sets. ``python -m tagsight.evaluate [N] [PRESET...]`` prints summaries.
"""

from __future__ import annotations

import math
import time

import numpy as np

import tagsight
from tagsight import synth


__all__ = ["evaluate", "match", "rotation_error_deg", "summary"]


def rotation_error_deg(R1, R2) -> float:
    """The angle between two rotations, degrees."""
    return math.degrees(tagsight.rotation_angle(R1, R2))


def match(dets, truth_tags):
    """Pairs each true tag with the detection whose centre is inside it and closest; returns
    (pairs, unmatched_detections)."""
    pairs, used = [], set()
    for t in truth_tags:
        tc = np.asarray(t["corners"])
        centre = tc.mean(axis=0)
        side = t["side_px"]
        best, bd = None, None
        for j, d in enumerate(dets):
            if j in used:
                continue
            dist = np.linalg.norm(d.corners.mean(axis=0) - centre)
            if dist < 0.35 * side and (bd is None or dist < bd):
                best, bd = j, dist
        if best is not None:
            used.add(best)
        pairs.append((t, None if best is None else dets[best]))
    extra = [d for j, d in enumerate(dets) if j not in used]
    return pairs, extra


def evaluate(preset: str, n: int, seed: int = 0, detector=None, with_pose: bool = True) -> dict:
    """Runs `detector` (default: a new `tagsight.Detector()`) on `n` frames of `preset` (seeded) and counts
    against the truth; corner RMS and rotation errors are lists, one entry per correctly read tag."""
    det = detector or tagsight.Detector()
    stats = dict(preset=preset, frames=n, tags=0, found=0, false_positives=0, wrong_id=0, wrong_orientation=0,
                 unsure=0, unsure_missing_truth=0, corner_rms=[], rot_err=[], seconds=0.0)
    for img, truth in synth.make_dataset(preset, n, seed=seed):
        K = truth["K"]
        t0 = time.perf_counter()
        dets = det.detect(img)
        stats["seconds"] += time.perf_counter() - t0
        pairs, extra = match(dets, truth["tags"])
        stats["false_positives"] += len(extra)
        for t, d in pairs:
            stats["tags"] += 1
            if d is None:
                continue
            stats["found"] += 1
            if not d.id_certain:
                # Reported with an unsure ID: right when the truth is among its candidates.
                stats["unsure"] += 1
                stats["unsure_missing_truth"] += t["id"] is not None and t["id"] not in d.id_candidates
            elif t["id"] is not None and d.id != t["id"]:
                stats["wrong_id"] += 1
                continue
            tc = np.asarray(t["corners"])
            err = np.linalg.norm(d.corners - tc, axis=1)
            # A wrong orientation shows as the corners matching a rotation of the truth.
            if err.max() > 0.25 * t["side_px"]:
                stats["wrong_orientation"] += 1
                continue
            stats["corner_rms"].append(float(np.sqrt(np.mean(err ** 2))))
            if with_pose:
                side = float(t.get("side", 1.0))
                p = tagsight.estimate_pose(d.corners, K, side=side)
                stats["rot_err"].append(rotation_error_deg(p.R, t["R"]))
    return stats


def summary(s: dict) -> dict:
    """Recall (tags found, with a certain or an unsure ID), error counts (``wrong_id``: certain and wrong;
    ``unsure``: reported with id_certain=False; ``unsure_missing_truth``: of those, the true ID not among
    the candidates), median and 90th-percentile corner RMS, median rotation error, ms per frame."""
    cr = np.asarray(s["corner_rms"]) if s["corner_rms"] else np.asarray([np.nan])
    re = np.asarray(s["rot_err"]) if s["rot_err"] else np.asarray([np.nan])
    return dict(
        preset=s["preset"], frames=s["frames"], tags=s["tags"],
        recall=s["found"] / s["tags"] if s["tags"] else float("nan"),
        false_positives=s["false_positives"], wrong_id=s["wrong_id"], wrong_orientation=s["wrong_orientation"],
        unsure=s.get("unsure", 0), unsure_missing_truth=s.get("unsure_missing_truth", 0),
        corner_rms_median=float(np.median(cr)), corner_rms_p90=float(np.percentile(cr, 90)),
        rot_err_median=float(np.median(re)), ms_per_frame=1000 * s["seconds"] / max(1, s["frames"]),
    )


if __name__ == "__main__":
    import sys

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 40
    presets = sys.argv[2:] or list(synth.PRESETS)
    for p in presets:
        print(summary(evaluate(p, n, seed=1)), flush=True)
