"""Batch processing: `tagsight batch` throughput with 1 and 2 worker processes over a set of videos, the
Ray engine against the local one, and one worker's memory over a long video.

Prints markdown tables and writes them to bench/out/bench_batch.md. Run from the project root:
`.venv/bin/python bench/bench_batch.py [--quick] [--copies N] [--long-frames N]`.

The set of videos is Tag0.mp4 (1920x1080, 554 frames, real hand-held footage) under several names (each
name is one input; falls back to synthetic 1280x720 clips when ../shared/data is absent). Frames per second
are whole runs, wall clock, start-up included. The worker processes' CPU time per frame says whether a
lower-than-linear speed-up comes from the code (more CPU per frame with more workers) or from the machine
(the same CPU per frame, fewer free cores: the machine is shared).
"""

from __future__ import annotations

import argparse
import os
import pathlib
import resource
import sys
import tempfile
import threading
import time

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parent.parent
TAG0 = ROOT.parent / "shared" / "data" / "course_artag" / "Tag0.mp4"


def _loadavg() -> float:
    try:
        return os.getloadavg()[0]
    except OSError:
        return float("nan")


def video_set(d: pathlib.Path, copies: int) -> tuple:
    """`copies` inputs: Tag0.mp4 linked under as many names, or synthetic clips."""
    d.mkdir(parents=True, exist_ok=True)
    if TAG0.exists():
        for i in range(copies):
            os.symlink(TAG0, d / f"tag0_{i}.mp4")
        return "Tag0.mp4 (1920x1080, 554 frames)", copies * 554
    from tagsight import synth

    for i in range(copies):
        synth.write_dataset(d / f"clip{i}", "handheld", 150, seed=i, video=True)
    return "synthetic hand-held clips (1280x720, 150 frames)", copies * 150


def _children_cpu() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def timed_run(inputs, out, **kw) -> dict:
    from tagsight import batch

    load0, cpu0, t0 = _loadavg(), _children_cpu(), time.perf_counter()
    m = batch.run(inputs, out, progress=False, **kw)
    wall = time.perf_counter() - t0
    r = m["last_run"]
    assert m["summary"]["failed"] == 0 and r["to_process"] == r["inputs"], m["summary"]
    return {"wall": wall, "frames": r["frames"], "fps": r["frames"] / wall, "cpu": _children_cpu() - cpu0,
            "load": load0}


def _spin(_=None) -> float:
    t0 = time.perf_counter()
    x = 0
    for i in range(12_000_000):
        x += i
    return time.perf_counter() - t0


def machine_scaling() -> float:
    """How much faster 2 processes get a fixed CPU-bound job done than 1, on this machine right now:
    2.0 on 2 free cores, less when other jobs hold some (the ceiling for any 2-worker speed-up)."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        pool.map(_spin, [0, 0])  # start-up
        t0 = time.perf_counter()
        pool.map(_spin, [0])
        one = time.perf_counter() - t0
        t0 = time.perf_counter()
        pool.map(_spin, [0, 0], chunksize=1)
        two = time.perf_counter() - t0
    return 2 * one / two


def _worker_pids() -> list:
    out = []
    for task in pathlib.Path(f"/proc/{os.getpid()}/task").iterdir():
        try:
            out += [int(c) for c in (task / "children").read_text().split()]
        except OSError:
            pass
    pids = []
    for c in out:
        try:
            if b"spawn_main" in pathlib.Path(f"/proc/{c}/cmdline").read_bytes():
                pids.append(c)
        except OSError:
            pass
    return pids


def _status_kib(pid: int, key: str):
    try:
        for line in open(f"/proc/{pid}/status"):
            if line.startswith(key + ":"):
                return int(line.split()[1])
    except OSError:
        return None
    return None


def long_video(path: pathlib.Path, n: int, size=(320, 240)) -> None:
    """A long clip: 60 rendered hand-held frames played forwards and backwards (the detector works on
    every frame; rendering each of tens of thousands anew would take far longer than the test)."""
    from tagsight import synth, video

    frames = [f for f, _ in synth.handheld_sequence(60, size[0], size[1], seed=11)]
    with video.open_sink(path, fps=30) as sink:
        for i in range(n):
            k = i % 120
            sink.write(frames[k] if k < 60 else frames[119 - k])


def memory_over_long_video(path: pathlib.Path, out: pathlib.Path, n: int) -> dict:
    """One worker over the long clip; its resident size sampled every 0.2 s."""
    samples = []  # (seconds since start, RSS KiB)
    peak = [0]
    stop = threading.Event()

    def sampler():
        t0 = time.perf_counter()
        while not stop.is_set():
            for pid in _worker_pids():
                rss, hwm = _status_kib(pid, "VmRSS"), _status_kib(pid, "VmHWM")
                if rss:
                    samples.append((time.perf_counter() - t0, rss))
                if hwm:
                    peak[0] = max(peak[0], hwm)
            time.sleep(0.2)

    th = threading.Thread(target=sampler, daemon=True)
    th.start()
    try:
        r = timed_run([path], out, workers=1)
    finally:
        stop.set()
        th.join()
    if len(samples) < 5:
        return {"frames": n, "fps": r["fps"], "samples": len(samples)}
    ts = np.array([s[0] for s in samples])
    rs = np.array([s[1] for s in samples]) / 1024.0
    span = ts[-1] - ts[0]

    def at(frac):
        return float(np.median(rs[np.abs(ts - (ts[0] + frac * span)) <= 0.05 * span + 0.2]))

    return {"frames": n, "fps": r["fps"], "samples": len(samples), "rss10": at(0.1), "rss50": at(0.5),
            "rss95": at(0.95), "peak": peak[0] / 1024.0}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="2 copies, a 6000-frame long clip, no Ray")
    ap.add_argument("--copies", type=int, default=None, help="inputs in the set (default 4)")
    ap.add_argument("--long-frames", type=int, default=None, help="frames of the long clip (default 20000)")
    ap.add_argument("--no-ray", action="store_true")
    args = ap.parse_args()
    copies = args.copies or (2 if args.quick else 4)
    n_long = args.long_frames or (6000 if args.quick else 20000)
    from tagsight import batch

    md = []

    def emit(s=""):
        print(s, flush=True)
        md.append(s)

    with tempfile.TemporaryDirectory() as d:
        d = pathlib.Path(d)
        what, n_frames = video_set(d / "set", copies)
        # Warm the page cache and the imports once (the first run would pay for them alone).
        timed_run([d / "set"], d / "warm", workers=2)
        scale = [machine_scaling()]
        one = timed_run([d / "set"], d / "w1", workers=1)
        scale.append(machine_scaling())
        two = timed_run([d / "set"], d / "w2", workers=2)
        scale.append(machine_scaling())
        ray_warm = ray_init = None
        ray_same = None
        if not (args.quick or args.no_ray):
            try:
                import ray
            except ImportError:
                ray = None
            if ray is not None:
                t0 = time.perf_counter()
                ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
                ray_init = time.perf_counter() - t0
                try:
                    ray_warm = timed_run([d / "set"], d / "ray", engine="ray", workers=2)
                finally:
                    t0 = time.perf_counter()
                    ray.shutdown()
                    ray_init += time.perf_counter() - t0
                ray_same = batch.load(d / "ray").equals(batch.load(d / "w2"))
        assert batch.load(d / "w1").equals(batch.load(d / "w2"))

        emit(f"### Throughput over a set of videos: {copies} inputs of {what}, {n_frames} frames\n")
        emit("| engine | workers | seconds | frames / s | speed-up vs 1 worker | worker CPU s / frame (ms) | "
             "load average before |")
        emit("|---|---:|---:|---:|---:|---:|---:|")
        rows = [("local", 1, one), ("local", 2, two)]
        if ray_warm is not None:
            rows.append(("ray (local instance, already running)", 2, ray_warm))
        for engine, w, r in rows:
            cpu = f"{1e3 * r['cpu'] / r['frames']:.1f}" if engine == "local" else "–"
            emit(f"| {engine} | {w} | {r['wall']:.1f} | {r['fps']:.1f} | {r['fps'] / one['fps']:.2f}x | {cpu} | "
                 f"{r['load']:.1f} |")
        ratio = two["fps"] / one["fps"]
        cpu_ratio = (two["cpu"] / two["frames"]) / (one["cpu"] / one["frames"])
        emit(f"\n`--workers 2` / `--workers 1`: **{ratio:.2f}x** (target ≥ 1.8x). CPU time per frame with 2 workers "
             f"/ with 1: {cpu_ratio:.2f} (1.00 = the work per frame does not grow with the number of workers: "
             "each worker is one process, decoder and detector single-threaded).")
        emit(f"\nThe machine itself, measured between the runs: 2 processes of a fixed pure-Python loop finish "
             f"{', '.join(f'{x:.2f}x' for x in scale)} as fast as 1 (2.00x on 2 free cores; less when other jobs "
             f"hold some). The 2-worker speed-up relative to that ceiling: {ratio / np.mean(scale[1:]):.2f}.")
        if ray_warm is not None:
            emit(f"\nRay engine / local engine (2 workers each): **{ray_warm['fps'] / two['fps']:.2f}x** the frames "
                 f"per second (target within 15%: ≥ 0.85x); the same rows: {'yes' if ray_same else 'NO'}. Starting "
                 f"and stopping the local Ray instance costs another {ray_init:.1f} s, paid once per run when "
                 "`tagsight batch --engine ray` starts it itself (not when it joins a running cluster).")

        long_path = d / "long.mp4"
        long_video(long_path, n_long)
        mem = memory_over_long_video(long_path, d / "long_out", n_long)
        emit(f"\n### Memory of one worker over a long video (320x240, {n_long} frames, one input)\n")
        if "rss10" in mem:
            emit("| resident size at 10% of the run | at 50% | at 95% | peak | frames / s |")
            emit("|---:|---:|---:|---:|---:|")
            emit(f"| {mem['rss10']:.0f} MiB | {mem['rss50']:.0f} MiB | {mem['rss95']:.0f} MiB | {mem['peak']:.0f} MiB | "
                 f"{mem['fps']:.0f} |")
            emit(f"\nGrowth from 10% to 95% of the run: {mem['rss95'] - mem['rss10']:+.1f} MiB over "
                 f"{int(0.85 * n_long)} frames (rows leave the worker every {batch.ROW_GROUP_ROWS} rows as a "
                 "Parquet row group; nothing else is kept per frame).")
        else:
            emit(f"(too few samples: {mem['samples']}; the run took {n_long / mem['fps']:.1f} s)")

    outdir = ROOT / "bench" / "out"
    outdir.mkdir(exist_ok=True)
    (outdir / "bench_batch.md").write_text("\n".join(md) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
