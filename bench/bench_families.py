"""Marker-family benchmark: tagsight vs AprilTag 3 (pupil-apriltags) and OpenCV ArUco on tag36h11.

1. Synthetic: the tagsight.synth presets rendered with AprilTag 36h11 marker number `id` in place of
   each course tag (poses, backgrounds, lighting, degradations identical to the course-tag sets), gray,
   one thread each: tagsight (family tag36h11, decimate 2), AprilTag 3 (tag36h11, quad_decimate 2,
   refine_edges), cv2.aruco.ArucoDetector (DICT_APRILTAG_36h11, default parameters). Recall, wrong IDs,
   detections outside the true tags (on the decoys set the backgrounds and decoys include real tag36h11
   markers, which all three may read), corner error (RMS over the 4 corners, median over tags; the
   peers' corners matched whatever their order, AprilTag's shifted by -0.5 px to our pixel-centre
   origin), and time per frame.
2. Real photos: ../shared/data/apriltag_test (AprilTag's own expected detections, decimate 1,
   refine_edges off: not truth) and ../shared/data/aruco_photos (OpenCV's gold corners, integer px).
"""

from __future__ import annotations

import pathlib
import re
import sys
import time

import numpy as np

HERE = pathlib.Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

import heap  # noqa: E402

heap.steady()  # no detector's time a page-fault artefact (see heap.py)

import cv2  # noqa: E402

import tagsight  # noqa: E402
import tagsight.family as tf  # noqa: E402
from tagsight import synth  # noqa: E402
from tagsight.evaluate import match  # noqa: E402
from tagsight.peers import apriltag_detector  # noqa: E402

DATA = HERE.parent.parent / "shared" / "data"
N = {"standard": 60, "hard": 200, "hard_tilted": 120, "motion": 40, "lighting": 40, "multi": 20, "cut": 30,
     "overexposed": 60, "decoys": 40}


class Det:
    """A detection of any of the three, in our conventions (corners pixel-centre origin)."""

    def __init__(self, tag_id, corners):
        self.id = int(tag_id)
        self.corners = np.asarray(corners, np.float64).reshape(4, 2)


def run_tagsight(det):
    return lambda g: [Det(d.id, d.corners) for d in det.detect(g)]


def run_april(det):
    return lambda g: [Det(d.tag_id, np.asarray(d.corners) - 0.5) for d in det.detect(g)]


def run_aruco(det):
    def f(g):
        corners, ids, _ = det.detectMarkers(g)
        if ids is None:
            return []
        return [Det(i, c) for c, i in zip(corners, ids.ravel())]
    return f


def order_free_rms(found, truth):
    """RMS corner error with the corners of `found` in whichever cyclic order fits (each detector's own
    corner convention)."""
    best = np.inf
    for f in (found, found[::-1]):  # AprilTag's corners go counter-clockwise on screen
        for k in range(4):
            e = np.linalg.norm(np.roll(f, k, axis=0) - truth, axis=1)
            best = min(best, float(np.sqrt(np.mean(e ** 2))))
    return best


def inside_any(d, quads):
    c = d.corners.mean(axis=0)
    for q in quads:
        if cv2.pointPolygonTest(np.asarray(q, np.float32), (float(c[0]), float(c[1])), False) >= 0:
            return True
    return False


def score(frames, fn):
    """recall, wrong IDs, detections outside the true tags, corner RMS median, small-tag recall, ms."""
    tags = found = wrong = extra = small = small_found = 0
    rms = []
    t_total = 0.0
    for g, truth in frames:
        t0 = time.perf_counter()
        dets = fn(g)
        t_total += time.perf_counter() - t0
        pairs, rest = match(dets, truth["tags"])
        marker_decoys = [d["corners"] for d in truth.get("decoys", []) if d.get("kind") == "apriltag"]
        extra += sum(1 for d in rest if not inside_any(d, marker_decoys))
        for t, d in pairs:
            tags += 1
            is_small = 14 <= t["side_px"] <= 40
            small += is_small
            if d is None:
                continue
            if d.id != t["id"]:
                wrong += 1
                continue
            e = order_free_rms(d.corners, np.asarray(t["corners"]))
            if e > 0.25 * t["side_px"]:
                wrong += 1
                continue
            found += 1
            small_found += is_small
            rms.append(e)
    return dict(tags=tags, recall=found / tags if tags else float("nan"), wrong=wrong, extra=extra,
                rms=float(np.median(rms)) if rms else float("nan"),
                small=small_found / small if small else float("nan"), ms=1000 * t_total / len(frames))


def fmt(x, spec):
    return "-" if x != x else format(x, spec)


def synthetic(lines, ours, april, aruco):
    lines += ["### tag36h11 on the synthetic sets (same frames for all three; gray, one thread)", "",
              "| set | frames | tags | detector | recall | recall 14-40 px | wrong ID | outside true tags | "
              "corner RMS median (px) | ms / frame |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for preset, n in N.items():
        frames = [(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY), t)
                  for im, t in synth.make_dataset(preset, n, seed=300, marker="tag36h11")]
        for name, fn in (("tagsight", ours), ("AprilTag 3", april), ("OpenCV ArUco", aruco)):
            fn(frames[0][0])  # warm-up
            s = score(frames, fn)
            lines.append(f"| {preset} | {n} | {s['tags']} | {name} | {fmt(s['recall'], '.3f')} | "
                         f"{fmt(s['small'], '.3f')} | {s['wrong']} | {s['extra']} | {fmt(s['rms'], '.4f')} | "
                         f"{s['ms']:.2f} |")
            print(lines[-1], flush=True)


def speed(lines, ours, april, aruco):
    frames = [cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)
              for im, _ in synth.make_dataset("standard", 30, seed=301, marker="tag36h11")]
    lines += ["", "### Time per 1280x720 frame (standard set, 30 frames, best of 3, one thread)", "",
              "| detector | ms / frame | vs ArUco |", "|---|---|---|"]
    res = {}
    for name, fn in (("tagsight (tag36h11)", ours), ("AprilTag 3", april), ("OpenCV ArUco", aruco)):
        for f in frames[:2]:
            fn(f)
        best = np.inf
        for _ in range(3):
            t0 = time.perf_counter()
            for f in frames:
                fn(f)
            best = min(best, (time.perf_counter() - t0) / len(frames) * 1000)
        res[name] = best
    for name, ms in res.items():
        lines.append(f"| {name} | {ms:.2f} | {ms / res['OpenCV ArUco']:.2f} |")
        print(lines[-1], flush=True)


def apriltag_photos(lines):
    lines += ["", "### ../shared/data/apriltag_test (3 photos, 47 tags listed by AprilTag 3 at decimate 1, "
              "refine_edges off)", "",
              "Corner error: the largest of the 4 corners' distances to AprilTag's listed corners (+0.5 px origin "
              "shift), median over the tags found. AprilTag's own refined corners differ from its listed ones "
              "too.", "",
              "| detector | listed tags found (right ID) | corners within 0.5 px | corner error median (px) | "
              "other detections | ms / photo |", "|---|---|---|---|---|---|"]
    photos = sorted((DATA / "apriltag_test").glob("*.jpg"))
    if not photos:
        lines.append("| (data missing) | | | | | |")
        return
    runs = [
        ("tagsight, decimate 1", run_tagsight(tagsight.Detector(family="tag36h11", decimate=1, threads=1))),
        ("tagsight, decimate 2", run_tagsight(tagsight.Detector(family="tag36h11", threads=1))),
        ("AprilTag 3, decimate 1, refine_edges", run_april(apriltag_detector(
            families="tag36h11", nthreads=1, quad_decimate=1.0, refine_edges=True))),
        ("AprilTag 3, decimate 2, refine_edges", run_april(apriltag_detector(
            families="tag36h11", nthreads=1, quad_decimate=2.0, refine_edges=True))),
        ("OpenCV ArUco", run_aruco(cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11), cv2.aruco.DetectorParameters()))),
    ]
    for name, fn in runs:
        total = found = within = other = 0
        errs, t_total = [], 0.0
        for p in photos:
            g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            truth = []
            for line in open(p.with_suffix(".txt")):
                nums = [float(x) for x in re.findall(r"[-\d.]+", line)]
                truth.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2) - 0.5))
            t0 = time.perf_counter()
            dets = fn(g)
            t_total += time.perf_counter() - t0
            used = set()
            for tid, c in truth:
                total += 1
                best = None
                for j, d in enumerate(dets):
                    # Any corner order: AprilTag lists BL, BR, TR, TL (counter-clockwise on screen).
                    e = min(np.linalg.norm(np.roll(d.corners, k, axis=0) - cc, axis=1).max()
                            for k in range(4) for cc in (c, c[::-1]))
                    if e < 3 and (best is None or e < best[0]):
                        best = (e, j, d)
                if best is not None and best[2].id == tid:
                    found += 1
                    used.add(best[1])
                    errs.append(best[0])
                    within += best[0] < 0.5
            other += len(dets) - len(used)
        lines.append(f"| {name} | {found} / {total} | {within} | {fmt(np.median(errs) if errs else np.nan, '.3f')} | "
                     f"{other} | {1000 * t_total / len(photos):.1f} |")
        print(lines[-1], flush=True)


def aruco_photos(lines):
    gold = {}
    path = DATA / "aruco_photos" / "gold_corners.txt"
    lines += ["", "### ../shared/data/aruco_photos (OpenCV's gold corners, integer px)", "",
              "| photo | dictionary | gold markers | detector | found, right ID | wrong ID | corner error median (px) |",
              "|---|---|---|---|---|---|---|"]
    if not path.exists():
        lines.append("| (data missing) | | | | | | |")
        return
    for line in open(path):
        p = line.split()
        if not p or p[0].startswith("#") or not p[2].isdigit():
            continue
        gold.setdefault((p[0], p[1]), []).append((int(p[2]), np.array(p[3:11], float).reshape(4, 2)))
    for (image, dictionary), truth in gold.items():
        img = cv2.imread(str(DATA / "aruco_photos" / image), cv2.IMREAD_GRAYSCALE)
        if dictionary.endswith(".yml"):
            fam = tf.load_dictionary(DATA / "aruco_photos" / dictionary)
            fs = cv2.FileStorage(str(DATA / "aruco_photos" / dictionary), cv2.FILE_STORAGE_READ)
            cvd = cv2.aruco.Dictionary()
            cvd.readDictionary(fs.root())
        else:
            fam = dictionary
            cvd = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dictionary))
        runs = [("tagsight, decimate 1", run_tagsight(tagsight.Detector(family=fam, decimate=1, threads=1))),
                ("tagsight, decimate 2", run_tagsight(tagsight.Detector(family=fam, threads=1))),
                ("OpenCV ArUco", run_aruco(cv2.aruco.ArucoDetector(cvd, cv2.aruco.DetectorParameters())))]
        for name, fn in runs:
            dets = fn(img)
            ok = wrong = 0
            errs = []
            for tid, c in truth:
                best = None
                for d in dets:
                    e = np.linalg.norm(d.corners - c, axis=1).max()
                    if e < 3 and (best is None or e < best[0]):
                        best = (e, d)
                if best is None:
                    continue
                if best[1].id == tid:
                    ok += 1
                    errs.append(best[0])
                else:
                    wrong += 1
            lines.append(f"| {image} | {dictionary} | {len(truth)} | {name} | {ok} | {wrong} | "
                         f"{fmt(np.median(errs) if errs else np.nan, '.2f')} |")
            print(lines[-1], flush=True)


def main() -> None:
    cv2.setNumThreads(1)
    ours = run_tagsight(tagsight.Detector(family="tag36h11", threads=1))
    april = run_april(apriltag_detector(families="tag36h11", nthreads=1, quad_decimate=2.0, refine_edges=True))
    aruco = run_aruco(cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11),
                                              cv2.aruco.DetectorParameters()))
    lines: list[str] = []
    only = sys.argv[1:]
    if not only or "synthetic" in only:
        synthetic(lines, ours, april, aruco)
    if not only or "speed" in only:
        speed(lines, ours, april, aruco)
    if not only or "photos" in only:
        apriltag_photos(lines)
        aruco_photos(lines)
    out = HERE / "out"
    out.mkdir(exist_ok=True)
    if not only:
        (out / "bench_families.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
