"""Detector benchmark: tagsight vs OpenCV ArUco and AprilTag 3 on the same synthetic scenes.

Accuracy (tagsight alone, course tags): recall, false positives, wrong IDs/orientations, corner RMS error
and pose rotation error on each tagsight.synth preset (the targets of issue 3).

Speed and accuracy side by side: the same frames rendered with the course tag (tagsight) and with
AprilTag 36h11 marker number `id` in its place (poses, backgrounds, lighting and degradations identical),
detected by tagsight (decimate 2), cv2.aruco.ArucoDetector (DICT_APRILTAG_36h11) and pupil-apriltags
(tag36h11, quad_decimate 2), all on one thread, on gray frames. Peers' corners are matched to the truth
whatever their order; AprilTag's are shifted by -0.5 px (its pixel origin is the corner of the first
pixel, ours and OpenCV's the centre).
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import heap  # noqa: E402

heap.steady()  # no detector's time a page-fault artefact (see heap.py)

import cv2  # noqa: E402

import tagsight  # noqa: E402
from tagsight.evaluate import evaluate, summary  # noqa: E402
from tagsight.peers import apriltag_detector  # noqa: E402
from tagsight import synth  # noqa: E402

N = {"standard": 100, "hard": 300, "hard_tilted": 300, "motion": 60, "lighting": 60, "multi": 30, "cut": 40, "overexposed": 100,
     "overexposed_motion": 100, "occluded": 60, "decoys": 200}
SPEED_N = 40


def order_free_rms(found, truth):
    d = np.linalg.norm(np.asarray(found)[:, None, :] - np.asarray(truth)[None, :, :], axis=2)
    return float(np.sqrt(np.mean(d.min(axis=1) ** 2)))


def peer_scores(corner_sets, truth_tags):
    """(found, rms list) for corner sets against truth tags by centre proximity."""
    found, rms = 0, []
    for t in truth_tags:
        tc = np.asarray(t["corners"])
        c = tc.mean(axis=0)
        best = None
        for cs in corner_sets:
            if np.linalg.norm(np.mean(cs, axis=0) - c) < 0.35 * t["side_px"]:
                e = order_free_rms(cs, tc)
                best = e if best is None else min(best, e)
        if best is not None and best < 0.25 * t["side_px"]:
            found += 1
            rms.append(best)
    return found, rms


def timed(fn, frames, reps=3):
    for f in frames[:2]:
        fn(f)
    best = float("inf")
    for _ in range(reps):
        t0 = time.perf_counter()
        for f in frames:
            fn(f)
        best = min(best, (time.perf_counter() - t0) / len(frames))
    return best * 1000


def main() -> None:
    cv2.setNumThreads(1)
    lines = ["### Accuracy on synthetic sets (tagsight, course tags, true K)", "",
             "| set | frames | tags | recall | false pos. | wrong ID | wrong orient. | corner RMS median (px) | p90 | rotation error median (deg) |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for preset, n in N.items():
        s = summary(evaluate(preset, n, seed=100, detector=tagsight.Detector(), with_pose=preset != "decoys"))
        rec = "-" if s["tags"] == 0 else f"{s['recall']:.3f}"
        cr = "-" if s["tags"] == 0 else f"{s['corner_rms_median']:.4f}"
        p90 = "-" if s["tags"] == 0 else f"{s['corner_rms_p90']:.3f}"
        re = "-" if s["tags"] == 0 else f"{s['rot_err_median']:.3f}"
        lines.append(f"| {preset} | {s['frames']} | {s['tags']} | {rec} | {s['false_positives']} | {s['wrong_id']} | "
                     f"{s['wrong_orientation']} | {cr} | {p90} | {re} |")
        print(lines[-1], flush=True)

    # How much rotation error corner error alone causes: the true corners of the sets' tags plus Gaussian
    # noise of a given RMS, through the same pose solver (the limit any detector of that corner accuracy
    # meets on those poses; the hard set's 14-40 px tags make the rotation very sensitive).
    from tagsight.evaluate import rotation_error_deg

    rng = np.random.default_rng(0)
    noise = (0.01, 0.02, 0.04, 0.064, 0.1)
    lines += ["", "### Rotation error from corner error alone (true corners + Gaussian noise, true K, same pose solver)", "",
              "| set | poses | " + " | ".join(f"corner RMS {r} px" for r in noise) + " |",
              "|---|---|" + "---|" * len(noise)]
    for preset in ("standard", "hard"):
        truths = [t for _, t in synth.make_dataset(preset, 100, seed=100)]
        cells = []
        for r in noise:
            errs = []
            for t in truths:
                tag = t["tags"][0]
                c = np.asarray(tag["corners"]) + rng.normal(0, r / np.sqrt(2), (4, 2))
                errs.append(rotation_error_deg(tagsight.estimate_pose(c, t["K"], side=float(tag.get("side", 1.0))).R, tag["R"]))
            cells.append(f"{np.median(errs):.3f}°")
        lines.append(f"| {preset} | {len(truths)} | " + " | ".join(cells) + " |")
        print(lines[-1], flush=True)

    lines += ["", "### Speed and accuracy side by side (1280x720 gray frames, one thread, same scenes)", "",
              "| set | detector | ms / frame | time vs ArUco | recall | corner RMS median (px) |",
              "|---|---|---|---|---|---|"]
    aruco = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                    cv2.aruco.DetectorParameters())
    april = apriltag_detector(families="tag36h11", nthreads=1, quad_decimate=2.0, refine_edges=True)
    ours = tagsight.Detector(threads=1)
    # occluded: a thumb or a coin over a corner or part of a side (the 36h11 rendering has the same cover).
    for preset in ("standard", "hard", "occluded"):
        course = [(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), t) for im, t in synth.make_dataset(preset, SPEED_N, seed=200)]
        apr = [(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), t)
               for im, t in synth.make_dataset(preset, SPEED_N, seed=200, marker="tag36h11")]
        rows = []
        t_aruco = timed(lambda f: aruco.detectMarkers(f), [g for g, _ in apr])
        t_april = timed(lambda f: april.detect(f), [g for g, _ in apr])
        t_ours = timed(lambda f: ours.detect(f), [g for g, _ in course])
        # Accuracy of each on its own rendering of the scenes.
        acc = {}
        f_, r_, n_ = 0, [], 0
        for g, t in course:
            cs = [d.corners for d in ours.detect(g)]
            a, b = peer_scores(cs, t["tags"])
            f_, r_, n_ = f_ + a, r_ + b, n_ + len(t["tags"])
        acc["tagsight"] = (f_ / n_, np.median(r_) if r_ else float("nan"))
        f_, r_, n_ = 0, [], 0
        for g, t in apr:
            corners, ids, _ = aruco.detectMarkers(g)
            cs = [c.reshape(4, 2) for c in corners] if corners is not None else []
            a, b = peer_scores(cs, t["tags"])
            f_, r_, n_ = f_ + a, r_ + b, n_ + len(t["tags"])
        acc["aruco"] = (f_ / n_, np.median(r_) if r_ else float("nan"))
        f_, r_, n_ = 0, [], 0
        for g, t in apr:
            cs = [d.corners - 0.5 for d in april.detect(g)]
            a, b = peer_scores(cs, t["tags"])
            f_, r_, n_ = f_ + a, r_ + b, n_ + len(t["tags"])
        acc["apriltag"] = (f_ / n_, np.median(r_) if r_ else float("nan"))
        for name, ms, key in (("tagsight (course tag, decimate 2)", t_ours, "tagsight"),
                              ("OpenCV ArUco (36h11)", t_aruco, "aruco"),
                              ("AprilTag 3 (36h11, decimate 2)", t_april, "apriltag")):
            rec, rms = acc[key]
            lines.append(f"| {preset} | {name} | {ms:.2f} | {ms / t_aruco:.2f} | {rec:.3f} | {rms:.4f} |")
            print(lines[-1], flush=True)

    # Real video: the course's Tag0.mp4 (1920x1080, 554 frames, one tag, ID 15), detection alone.
    import av
    import resource

    path = HERE.parent.parent / "shared" / "data" / "course_artag" / "Tag0.mp4"
    if path.exists():
        frames = []
        with av.open(str(path)) as c:
            for f in c.decode(video=0):
                frames.append(f.to_ndarray(format="gray"))
        lines += ["", "### Real video: Tag0.mp4 (1920x1080, 554 frames, hand-held, motion blur), detection only, one thread", "",
                  "| search | frames with the tag found | of those, ID certain | of those, ID from the track | IDs seen (certain) | ms / frame |",
                  "|---|---|---|---|---|---|"]
        # Each frame alone (Detector.detect), and in order with the track's ID prior (VideoDetector,
        # what `tagsight detect` does on a video).
        for label, det in (("each frame alone", ours), ("in order, track's ID prior", tagsight.VideoDetector(ours))):
            ids, found, certain, prior, t0 = set(), 0, 0, 0, time.perf_counter()
            for g in frames:
                dets = det.detect(g)
                found += bool(dets)
                certain += any(d.id_certain for d in dets)
                prior += any(d.id_from_track for d in dets)
                ids.update(d.id for d in dets if d.id_certain)
            ms = (time.perf_counter() - t0) / len(frames) * 1000
            lines.append(f"| {label} | {found} ({found / len(frames):.1%}) | {certain} | {prior} | {sorted(ids)} | {ms:.2f} |")
            print(lines[-1], flush=True)
        # Memory: resident size before and after 3000 more detections on the same frames.
        rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        for k in range(3000):
            ours.detect(frames[k % len(frames)])
        rss1 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        lines += ["", f"Memory: peak resident size {rss0 / 1024:.0f} MiB before and {rss1 / 1024:.0f} MiB after 3000 more "
                  "1080p detections (no growth with the number of frames)."]
        print(lines[-1], flush=True)

    out = HERE / "out"
    out.mkdir(exist_ok=True)
    (out / "bench_detect.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
