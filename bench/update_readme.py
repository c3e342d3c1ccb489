"""Copies the tables of the last `make bench` run (bench/out/*.md) into README.md, between the
`<!-- bench:begin -->` and `<!-- bench:end -->` markers, so the README shows the numbers measured now; the
AR tables also go into docs/ar.md (between `<!-- bench_ar:begin -->` and `<!-- bench_ar:end -->`), so the
two documents always show the same run."""

from __future__ import annotations

import datetime
import pathlib
import sys

HERE = pathlib.Path(__file__).resolve().parent
README = HERE.parent / "README.md"
# Other documents showing one benchmark's tables: (file, the benchmark, heading level of its sections).
DOCS = [(HERE.parent / "docs" / "ar.md", "bench_ar", "### ")]
SECTIONS = [
    ("bench_detect", "Detector: accuracy, and speed against OpenCV ArUco and AprilTag 3", "bench/bench_detect.py"),
    ("bench_geometry", "Geometry: homography and pose", "bench/bench_geometry.py"),
    ("bench_render", "Drawing: overlay and cube against OpenCV", "bench/bench_render.py"),
    ("bench_ar", "AR on video: the whole `tagsight ar` against a plain OpenCV pipeline; tracking", "bench/bench_ar.py"),
    ("bench_session", "The video session on hand-held clips with truth: poses, errors, jitter, causal and offline",
     "bench/bench_session.py"),
    ("bench_batch", "Batch: `tagsight batch` with 1 and 2 workers and on Ray", "bench/bench_batch.py"),
    ("bench_families", "Marker families: tag36h11 against AprilTag 3 and OpenCV ArUco", "bench/bench_families.py"),
    ("bench_stress", "Decoding under stress: certain, unsure or not reported", "bench/bench_stress.py"),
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
    for doc, name, level in DOCS:
        f = HERE / "out" / f"{name}.md"
        text = doc.read_text() if doc.exists() else ""
        b, e = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
        if not f.exists() or b not in text or e not in text:
            continue
        body = "\n".join(line for line in f.read_text().strip().splitlines() if not line.startswith("Machine:")).strip()
        lines = [level + ln.lstrip("#").lstrip() if ln.startswith("#") else ln for ln in body.splitlines()]
        doc.write_text(text[: text.index(b) + len(b)] + "\n" + "\n".join(lines).strip() + "\n" + text[text.index(e):])
        print(f"{doc.relative_to(HERE.parent)}: {name} tables refreshed")
    return 0


if __name__ == "__main__":
    sys.path.insert(0, str(HERE))
    from run_all import machine

    raise SystemExit(main(machine()))
