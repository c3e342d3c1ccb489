"""Copies the tables of the last `make bench` run (bench/out/*.md) into README.md, between the
`<!-- bench:begin -->` and `<!-- bench:end -->` markers, so the README shows the numbers measured now."""

from __future__ import annotations

import datetime
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
README = HERE.parent / "README.md"
SECTIONS = [
    ("bench_detect", "Detector: accuracy, and speed against OpenCV ArUco and AprilTag 3", "bench/bench_detect.py"),
    ("bench_geometry", "Geometry: homography and pose", "bench/bench_geometry.py"),
    ("bench_render", "Drawing: overlay and cube against OpenCV", "bench/bench_render.py"),
    ("bench_ar", "AR on video: the whole `tagsight ar` against a plain OpenCV pipeline; tracking", "bench/bench_ar.py"),
    ("bench_families", "Marker families: tag36h11 against AprilTag 3 and OpenCV ArUco", "bench/bench_families.py"),
]


def main(machine: str) -> int:
    text = README.read_text()
    begin, end = "<!-- bench:begin -->", "<!-- bench:end -->"
    if begin not in text or end not in text:
        print("README.md has no bench markers", file=sys.stderr)
        return 1
    parts = ["## Benchmarks", "",
             f"Measured by `make bench` on {datetime.date.today().isoformat()}: {machine}. The machine is shared "
             "(other builds may run at the same time), so absolute times drift; every table compares "
             "tagsight with its peers in one run, and the ratios are the numbers to read.", ""]
    for name, title, script in SECTIONS:
        f = HERE / "out" / f"{name}.md"
        if not f.exists():
            continue
        body = f.read_text().strip()
        # Each file names the machine too; the README says it once.
        body = "\n".join(line for line in body.splitlines() if not line.startswith("Machine:")).strip()
        body = body.replace("\n### ", "\n#### ").replace("\n## ", "\n#### ")
        if body.startswith("### ") or body.startswith("## "):
            body = "#### " + body.split(" ", 1)[1]
        parts += [f"### {title}", "", f"(`{script}`)", "", body, ""]
    new = text[: text.index(begin) + len(begin)] + "\n" + "\n".join(parts) + "\n" + text[text.index(end):]
    README.write_text(new)
    print(f"README.md: benchmark tables refreshed from {HERE / 'out'}")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    from run_all import machine

    raise SystemExit(main(machine()))
