"""Tag0.mp4 frame by frame (tagsight.Detector() defaults): which frames miss the tag, and why.

For each missed frame: whether a candidate quad formed near the tag (its position and size from the
nearest frames where it was found) and, if one did, the reason the reading rejected it (the checks'
reason; such a quad also failed the likelihood reading, docs/detect.md step 9). Also checks that every
frame found has the orientation of the last one found before it (top edge within 30 degrees).

    .venv/bin/python bench/tag0_misses.py [PATH]      (default ../shared/data/course_artag/Tag0.mp4)
"""

from __future__ import annotations

import pathlib
import sys
import time

import numpy as np

import tagsight
from tagsight.video import open_source

HERE = pathlib.Path(__file__).resolve().parent


def main() -> None:
    path = sys.argv[1] if len(sys.argv) > 1 else HERE.parent.parent / "shared" / "data" / "course_artag" / "Tag0.mp4"
    det = tagsight.Detector()
    missed, found, n = {}, {}, 0
    t = 0.0
    with open_source(path) as src:
        for fr in src:
            n += 1
            t0 = time.perf_counter()
            dets = det.detect(fr.image)
            t += time.perf_counter() - t0
            if dets:
                found[fr.index] = dets
            else:
                missed[fr.index] = fr.image
    wrong = [i for i, ds in found.items() if any(d.id_certain and d.id != 15 for d in ds)]
    certain = sum(any(d.id_certain for d in ds) for ds in found.values())
    print(f"{path}: the tag in {len(found)} of {n} frames, {certain} certain, "
          f"wrong certain IDs in {len(wrong)} {wrong}; {1000 * t / n:.1f} ms / frame")
    seen = sorted(found)
    turned, last = [], None
    for i in seen:
        c = found[i][0].corners
        if last is not None:
            a, b = c[1] - c[0], last[1] - last[0]
            if np.degrees(np.arccos(np.clip(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b), -1, 1))) > 30:
                turned.append(i)
        last = c
    print(f"orientation turned against the last frame found: {turned}")
    for i, image in missed.items():
        refs = [found[j][0].corners for j in (max((j for j in seen if j < i), default=None),
                                              min((j for j in seen if j > i), default=None)) if j is not None]
        centre = np.mean([r.mean(axis=0) for r in refs], axis=0)
        side = np.mean([np.linalg.norm(r[1] - r[0]) for r in refs])
        near = []
        for q, outcome in det.debug(image):
            d = np.linalg.norm(q.mean(axis=0) - centre)
            s = np.mean(np.linalg.norm(q - np.roll(q, 1, axis=0), axis=1))
            if d < 0.6 * side and 0.5 * side < s < 1.6 * side:
                near.append(f"quad of side {s:.0f} px (tag ~{side:.0f}), {d:.0f} px off: {outcome}")
        print(f"{i:4d}  " + ("; ".join(near) if near else "no quad near the tag"))


if __name__ == "__main__":
    main()
