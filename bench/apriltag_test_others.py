"""The apriltag_test photos (../shared/data/apriltag_test): what tagsight (tag36h11, decimate 1) finds that
AprilTag's list does not have, and which listed tags it misses — crops to look at.

Writes bench/out/apriltag_test_others.png: one row per detection whose centre is not within 4 px of a
listed tag (left: the photo, 5x; right: our corners, the first (TL) dotted), then one row per listed tag
not found within 3 px (green: AprilTag's listed corners). Prints one line per crop.

    .venv/bin/python bench/apriltag_test_others.py [DECIMATE]     (default 1)
"""

from __future__ import annotations

import pathlib
import re
import sys

import cv2
import numpy as np

import tagsight

HERE = pathlib.Path(__file__).resolve().parent
DATA = HERE.parent.parent / "shared" / "data" / "apriltag_test"
SCALE, HALF = 5, 30


def crop(g, centre, quads):
    """A 2*HALF px crop of `g` around `centre`, SCALE times, plain and with `quads` ((corners, BGR)) drawn."""
    pad = np.pad(g, HALF, mode="constant", constant_values=128)
    x0, y0 = int(centre[0]), int(centre[1])
    sub = pad[y0:y0 + 2 * HALF, x0:x0 + 2 * HALF]
    big = cv2.cvtColor(cv2.resize(sub, None, fx=SCALE, fy=SCALE, interpolation=cv2.INTER_CUBIC), cv2.COLOR_GRAY2BGR)
    drawn = big.copy()
    for corners, colour in quads:
        pts = ((np.asarray(corners) - [x0 - HALF, y0 - HALF] + 0.5) * SCALE).round().astype(np.int32)
        cv2.polylines(drawn, [pts], True, colour, 1)
        cv2.circle(drawn, tuple(int(v) for v in pts[0]), 4, colour, -1)
    return np.hstack([big, drawn])


def main() -> None:
    det = tagsight.Detector(family="tag36h11", decimate=int(sys.argv[1]) if len(sys.argv) > 1 else 1, threads=1)
    tiles = []
    for p in sorted(DATA.glob("*.jpg")):
        g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        listed = [np.array([float(x) for x in re.findall(r"[-\d.]+", line)][1:]).reshape(4, 2) - 0.5
                  for line in open(p.with_suffix(".txt"))]
        dets = det.detect(g)
        for d in dets:
            c = d.corners.mean(axis=0)
            if any(np.linalg.norm(t.mean(axis=0) - c) < 4 for t in listed):
                continue
            label = f"{p.stem[:11]} ({c[0]:.0f},{c[1]:.0f}) not listed: id {d.id} hamming {d.hamming} llr {d.llr_margin:.0f}"
            print(label)
            tiles.append((label, crop(g, c, [(d.corners, (0, 0, 255))])))
        for t in listed:
            err = min((min(np.linalg.norm(np.roll(d.corners, k, axis=0) - tt, axis=1).max()
                           for k in range(4) for tt in (t, t[::-1])) for d in dets), default=np.inf)
            if err >= 3:
                c = t.mean(axis=0)
                near = [(d.corners, (0, 0, 255)) for d in dets if np.linalg.norm(d.corners.mean(axis=0) - c) < 4]
                label = f"{p.stem[:11]} ({c[0]:.0f},{c[1]:.0f}) listed, not matched within 3 px (nearest {err:.1f} px)"
                print(label)
                tiles.append((label, crop(g, c, [(t, (0, 200, 0)), *near])))
    rows = []
    for label, tile in tiles:
        cv2.putText(tile, label, (3, 14), cv2.FONT_HERSHEY_SIMPLEX, 0.42, (0, 255, 255), 1)
        rows.append(tile)
    out = HERE / "out"
    out.mkdir(exist_ok=True)
    if rows:
        cv2.imwrite(str(out / "apriltag_test_others.png"), np.vstack(rows))
        print(f"wrote {out / 'apriltag_test_others.png'} ({len(rows)} crops)")


if __name__ == "__main__":
    main()
