"""Runs every benchmark in bench/ (files bench_*.py), one after another, in one process each.

Each benchmark prints its own side-by-side table (markdown) and writes it to bench/out/<name>.md, so the
README tables can be refreshed from one `make bench` run.
"""

from __future__ import annotations

import pathlib
import platform
import subprocess
import sys

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parent))

HERE = pathlib.Path(__file__).resolve().parent


def machine() -> str:
    cpu = platform.processor() or "unknown CPU"
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import os

    return f"{cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, {platform.system()} {platform.machine()}"


def main() -> int:
    only = sys.argv[1:]
    print(f"# tagsight benchmarks\n\nMachine: {machine()}\n", flush=True)
    (HERE / "out").mkdir(exist_ok=True)
    status = 0
    for script in sorted(HERE.glob("bench_*.py")):
        if only and script.stem not in only and script.stem.removeprefix("bench_") not in only:
            continue
        print(f"\n## {script.stem}\n", flush=True)
        r = subprocess.run([sys.executable, str(script)], cwd=HERE.parent)
        if r.returncode != 0:
            print(f"{script.name} failed with exit code {r.returncode}", file=sys.stderr)
            status = 1
    if not only and status == 0:
        from update_readme import main as update_readme

        status = update_readme(machine())
    return status


if __name__ == "__main__":
    raise SystemExit(main())
