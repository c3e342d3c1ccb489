"""Batch processing: every tag pose of every frame of many recordings, to Parquet, resumable.

``tagsight batch INPUT... -o RESULTS/`` and the Python API :func:`run` / :func:`load`.

* **Inputs**: video files, image files, folders (scanned recursively) and globs. In a folder, each video
  is one input, and the images directly in one folder together are one input (one Parquet file for the
  folder; each image is searched on its own). An image named on the command line is an input by itself.
* **Outputs**, in ``RESULTS/``: one Parquet file per input (``<name>-<hash>.parquet``, the hash of the
  input's absolute path), one row per detection plus one row with ``state == "none"`` for each frame in
  which nothing was found (a frame with no tag differs from a frame not processed); and
  ``_manifest.json``, each input's status (``done``, ``partial``: some frames could not be read, the
  others are in the file, ``failed`` + the error), frames, detections, seconds, tagsight version and
  parameters. The file names keep ``pyarrow.dataset.dataset(RESULTS)`` working on the folder as it is
  (files starting with ``.`` or ``_`` are not data).
* **Resumable**: every file is written under a temporary name (``.<name>.tmp`` in the same folder),
  flushed to disk and renamed when complete, so a killed run never leaves a half file that looks done.
  A rerun skips an input whose Parquet file is complete (its footer says so), made from the same input
  (size and modification time) with the same parameters; it redoes every other one. The Parquet footers
  are the truth; the manifest can lag behind a killed run and is rebuilt from them.
* **Engines**: ``local`` (default): ``workers`` processes on this machine, one input at a time each,
  every worker single-threaded (decoder and detector), so N workers fill N cores. ``ray``: the same
  work as Ray tasks, one per input, on a local Ray instance or a cluster (``address``); the workers
  write the same files (the output folder must be on a filesystem every node sees at the same path).

The columns are listed in :data:`COLUMNS`; camera, tag size, tagsight version and detector parameters
are in each file's metadata (key ``tagsight``, JSON; its result under ``tagsight.result``).
"""

from __future__ import annotations

import dataclasses
import datetime
import glob
import hashlib
import json
import os
import re
import sys
import time
import warnings
from typing import Any, Callable, Iterable, Iterator, Optional

import numpy as np

__all__ = ["run", "load", "read_manifest", "file_metadata", "COLUMNS", "MANIFEST", "BatchUsageError"]

FORMAT = "tagsight-batch/1"
MANIFEST = "_manifest.json"
_LOCK = ".tagsight-batch.lock"
SIDECAR_SUFFIXES = (".camera.json", ".camera.yml", ".camera.yaml")
ROW_GROUP_ROWS = 8192
"""Rows buffered per worker before they are written as one Parquet row group (memory stays flat)."""

# (name, Arrow type name, meaning). The one list of the table's columns.
COLUMNS = [
    ("source", "string", "the file the frame comes from (absolute path: the video, or the image)"),
    ("frame", "int64", "0-based frame index in the source (0 for an image)"),
    ("time", "float64", "presentation time in seconds (videos; null for images)"),
    ("id", "int32", "tag ID; null on a frame's \"none\" row"),
    ("id_certain", "bool", "False when the reading alone could not rule out other IDs"),
    ("occluded", "bool", "part of the black border was covered (corners from the visible parts of its sides)"),
    ("family", "string", "tag family"),
    ("state", "string", "\"detected\", \"from_track\" (ID from the video prior), \"bridged\", or \"none\" (no tag)"),
    ("margin", "float64", "decoding confidence 0..1"),
    *[(f"{a}{i}", "float64", f"corner {i} ({'TL TR BR BL'.split()[i]}) {a}, px") for i in range(4) for a in "xy"],
    *[(f"rvec_{a}", "float64", f"Rodrigues vector of R, {a} (world -> camera; null without a camera)") for a in "xyz"],
    *[(f"t_{a}", "float64", f"translation {a}, in tag sides x tag_size (null without a camera)") for a in "xyz"],
    ("reprojection_error", "float64", "RMS corner reprojection error of the pose, px"),
]
_NAMES = [c[0] for c in COLUMNS]


class BatchUsageError(ValueError):
    """A problem with the run's arguments (inputs, output folder, options): nothing was processed."""


# ------------------------------------------------------------------------------------------ helpers


def _pa():
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        raise ImportError("tagsight batch needs pyarrow: pip install 'tagsight[batch]'") from None
    return pa, pq


def _schema(meta: Optional[dict] = None):
    pa, _ = _pa()
    schema = pa.schema([pa.field(name, pa.type_for_alias(kind)) for name, kind, _ in COLUMNS])
    if meta is not None:
        schema = schema.with_metadata({"tagsight": json.dumps(meta, sort_keys=True)})
    return schema


def _now() -> str:
    return datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")


def _fsync_dir(path: str) -> None:
    try:
        fd = os.open(path, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass
    finally:
        os.close(fd)


def _commit(tmp: str, final: str) -> None:
    """Flushes `tmp` to disk and renames it to `final` (atomic on one filesystem)."""
    fd = os.open(tmp, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
    os.replace(tmp, final)
    _fsync_dir(os.path.dirname(final) or ".")


def _write_json_atomic(path: str, data: Any) -> None:
    tmp = os.path.join(os.path.dirname(path), "." + os.path.basename(path) + ".tmp")
    with open(tmp, "w", encoding="utf-8") as f:
        f.write(_manifest_text(data))
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    _fsync_dir(os.path.dirname(path) or ".")


def _manifest_text(m: dict) -> str:
    """The manifest as JSON: one line per key, and per entry of its "inputs" list (grep-friendly)."""
    lines = []
    for k, v in m.items():
        if k == "inputs":
            body = ",\n".join("  " + json.dumps(e, sort_keys=False) for e in v)
            lines.append(f' "inputs": [\n{body}\n ]' if v else ' "inputs": []')
        else:
            lines.append(f" {json.dumps(k)}: {json.dumps(v, sort_keys=False)}")
    return "{\n" + ",\n".join(lines) + "\n}\n"


def _canonical(obj: Any) -> Any:
    """`obj` as it reads back from JSON (so parameters compare equal to those in a footer)."""
    return json.loads(json.dumps(obj, sort_keys=True))


# ------------------------------------------------------------------------------------------- inputs


@dataclasses.dataclass
class _Input:
    key: str  # absolute path: the video / image file, or the folder of images
    kind: str  # "video" or "images"
    files: list  # images: their absolute paths, in name order; video: [key]
    output: str = ""  # the Parquet file's name in the output folder

    def fingerprint(self) -> str:
        """Changes when the input's files change (size, modification time, for images also names)."""
        if self.kind == "video":
            st = os.stat(self.key)
            return f"{st.st_size}:{st.st_mtime_ns}"
        h = hashlib.sha1()
        for f in self.files:
            try:
                st = os.stat(f)
                h.update(f"{os.path.basename(f)}\0{st.st_size}\0{st.st_mtime_ns}\n".encode())
            except OSError:
                h.update(f"{os.path.basename(f)}\0missing\n".encode())
        return f"{len(self.files)}:{h.hexdigest()[:16]}"


_GLOB_CHARS = re.compile(r"[*?\[]")
_TMP_NAME = re.compile(r"^\.(.+-[0-9a-f]{10}\.parquet|_manifest\.json)\.tmp$")  # what a killed run leaves


def _output_name(key: str) -> str:
    base = re.sub(r"[^A-Za-z0-9._-]+", "_", os.path.basename(key.rstrip(os.sep)) or "input")[:80].lstrip(".")
    return f"{base or 'input'}-{hashlib.sha1(key.encode('utf-8', 'surrogateescape')).hexdigest()[:10]}.parquet"


def _is_within(path: str, folder: str) -> bool:
    path, folder = os.path.realpath(path), os.path.realpath(folder)
    return path == folder or path.startswith(folder.rstrip(os.sep) + os.sep)


def discover(inputs, out: Optional[str] = None) -> list:
    """The inputs named by `inputs` (paths and globs), as a sorted, de-duplicated list of `_Input`.

    Raises BatchUsageError when a path does not exist, a glob or folder holds nothing to process, or the
    output folder `out` lies inside a folder to scan."""
    from .video import IMAGE_EXTENSIONS, VIDEO_EXTENSIONS

    if isinstance(inputs, (str, os.PathLike)):
        inputs = [inputs]
    found: dict = {}

    def add(inp: _Input) -> None:
        found.setdefault(inp.key, inp)

    def add_file(p: str) -> None:
        ext = os.path.splitext(p)[1].lower()
        if ext in IMAGE_EXTENSIONS:
            add(_Input(p, "images", [p]))
        else:  # videos, and any other file named explicitly: tried as a video (a failure says why)
            add(_Input(p, "video", [p]))

    def scan(folder: str) -> int:
        n = 0
        for root, dirs, files in os.walk(folder):
            dirs[:] = sorted(d for d in dirs if not d.startswith("."))
            if out is not None and _is_within(root, out):
                dirs[:] = []
                continue
            images = []
            for name in sorted(files):
                if name.startswith("."):
                    continue
                ext = os.path.splitext(name)[1].lower()
                p = os.path.join(root, name)
                if ext in VIDEO_EXTENSIONS:
                    add(_Input(p, "video", [p]))
                    n += 1
                elif ext in IMAGE_EXTENSIONS:
                    images.append(p)
            if images:
                add(_Input(root, "images", images))
                n += 1
        return n

    def one(p: str, given: str) -> None:
        p = os.path.abspath(p)
        if os.path.isdir(p):
            if out is not None and _is_within(out, p):
                raise BatchUsageError(
                    f"the output folder {out} is inside the input folder {given}: its results would be scanned "
                    "as inputs; choose an output folder outside the inputs")
            if scan(p) == 0:
                raise BatchUsageError(f"{given}: folder holds no videos or images")
        elif os.path.exists(p):
            if out is not None and os.path.realpath(p) == os.path.realpath(out):
                raise BatchUsageError(f"{given}: is the output folder")
            add_file(p)
        else:
            raise BatchUsageError(f"{given}: no such file or folder")

    for arg in inputs:
        a = os.fspath(arg)
        if not a:
            raise BatchUsageError("an input path is empty")
        if not os.path.exists(a) and _GLOB_CHARS.search(a):
            matches = sorted(glob.glob(a, recursive=True))
            if not matches:
                raise BatchUsageError(f"{a}: no file matches")
            for m in matches:
                one(m, m)
        else:
            one(a, a)
    if not found:
        raise BatchUsageError("no inputs")
    result = [found[k] for k in sorted(found)]
    for inp in result:
        inp.output = _output_name(inp.key)
    return result


def sidecar_camera(key: str) -> Optional[str]:
    """The camera file beside an input, if any: ``video.mp4`` -> ``video.camera.json`` (or ``.yml`` /
    ``.yaml``); for a folder of images ``frames/`` -> ``frames.camera.json`` beside the folder."""
    base = key.rstrip(os.sep) if os.path.isdir(key) else os.path.splitext(key)[0]
    for suffix in SIDECAR_SUFFIXES:
        if os.path.isfile(base + suffix):
            return base + suffix
    return None


def _camera_record(K, dist, source: str) -> dict:
    return {"K": np.asarray(K, dtype=np.float64).tolist(), "dist": None if dist is None else [float(v) for v in dist],
            "source": source}


# ------------------------------------------------------------------------------------ the worker side


def _rows_for_frame(source: str, frame: int, time_s: Optional[float], dets: list) -> list:
    """The table rows of one frame: one per detection, or one ``state == "none"`` row when nothing was
    found. The one place that maps a `tagsight.Detection` to columns: fields that Detection does not
    have (yet) get their default here (``id_certain`` True, ``family`` "course")."""
    base = {"source": source, "frame": int(frame), "time": None if time_s is None else float(time_s)}
    if not dets:
        return [dict(base, state="none")]
    rows = []
    for d in dets:
        if getattr(d, "bridged", False):
            state = "bridged"
        elif getattr(d, "state", None) in ("detected", "from_track", "bridged"):
            state = d.state
        elif getattr(d, "id_from_track", False):
            state = "from_track"
        else:
            state = "detected"
        row = dict(base, id=int(d.id), id_certain=bool(getattr(d, "id_certain", True)),
                   occluded=bool(getattr(d, "occluded", False)),
                   family=str(getattr(d, "family", None) or "course"), state=state, margin=float(d.margin))
        c = np.asarray(d.corners, dtype=np.float64)
        for i in range(4):
            row[f"x{i}"], row[f"y{i}"] = float(c[i, 0]), float(c[i, 1])
        pose = d.pose
        if pose is not None:
            for a, v in zip("xyz", np.asarray(pose.rvec, dtype=np.float64)):
                row[f"rvec_{a}"] = float(v)
            for a, v in zip("xyz", np.asarray(pose.t, dtype=np.float64)):
                row[f"t_{a}"] = float(v)
            if pose.reprojection_error is not None:
                row["reprojection_error"] = float(pose.reprojection_error)
        rows.append(row)
    return rows


class _Parent:
    """Stops a local worker whose parent (the run) has died, so it never outlives a killed run."""

    def __init__(self, pid: Optional[int]):
        self.pid = pid

    def check(self) -> None:
        if self.pid is not None and os.getppid() != self.pid:
            os._exit(3)


def _frames(task: dict, errors: list, state: dict) -> Iterator:
    """(source, frame, time, image) of the input; unreadable parts go to `errors`."""
    from .video import TruncatedVideoWarning, open_source, read_image

    if task["kind"] == "video":
        if os.path.isfile(task["key"]) and os.path.getsize(task["key"]) == 0:
            raise ValueError(f"{task['key']}: empty file")
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TruncatedVideoWarning)
            src = open_source(task["key"], threads=False)
            state["total"] = src.frame_count
            try:
                for fr in src:
                    yield task["key"], fr.index, fr.time, fr.image
            finally:
                src.close()
            for w in caught:
                if issubclass(w.category, TruncatedVideoWarning):
                    errors.append(str(w.message))
        if src.truncated and not errors:
            errors.append(f"{task['key']}: video is truncated or corrupt after {src.frames_read} frames")
    else:
        state["total"] = len(task["files"])
        for f in task["files"]:
            try:
                img = read_image(f)
            except (OSError, ValueError) as e:
                errors.append(str(e))
                continue
            yield f, 0, None, img


def process(task: dict, report: Optional[Callable[[tuple], None]] = None) -> dict:
    """Processes one input (a task made by `run`): writes its Parquet file and returns its result
    {key, status, frames, detections, seconds, error}. Never raises for a bad input: the error is in
    the result."""
    t0 = time.perf_counter()
    parent = _Parent(task.get("parent_pid"))
    out_dir = task["out"]
    final = os.path.join(out_dir, task["output"])
    tmp = os.path.join(out_dir, "." + task["output"] + ".tmp")
    result = {"key": task["key"], "status": "failed", "frames": 0, "detections": 0, "seconds": 0.0, "error": None}
    writer = None
    errors: list = []
    try:
        from .detect import Detector, VideoDetector

        pa, pq = _pa()
        params = task["parameters"]
        cam = params.get("camera")
        K = None if cam is None else np.asarray(cam["K"], dtype=np.float64)
        dist = None if cam is None else cam["dist"]
        tag_size = float(params["tag_size"])
        detector = Detector(decimate=params["decimate"], threads=1)
        video_prior = task["kind"] == "video" and not params["independent_frames"]
        meta = {"format": FORMAT, "tagsight_version": task["version"], "input": task["key"], "kind": task["kind"],
                "fingerprint": task["fingerprint"], "parameters": params}
        schema = _schema(meta)
        row_group = int(task.get("row_group_rows") or ROW_GROUP_ROWS)
        buf: dict = {name: [] for name in _NAMES}
        nbuf = 0

        def flush():
            nonlocal nbuf, writer
            if writer is None:
                writer = pq.ParquetWriter(tmp, schema, compression="zstd")
            if nbuf:
                writer.write_table(pa.Table.from_pydict(buf, schema=schema), row_group_size=row_group)
                for v in buf.values():
                    v.clear()
                nbuf = 0

        state: dict = {"total": None}
        started = False
        last_report, unreported = time.perf_counter(), 0
        per_frame = None
        for source, index, t, image in _frames(task, errors, state):
            parent.check()
            if not started:
                started = True
                if report is not None:
                    report(("start", task["key"], state["total"]))
                flush()  # creates the file: unwritable output folders fail here, before any work
                per_frame = VideoDetector(detector) if video_prior else detector
            dets = per_frame.detect(image, camera=K, tag_size=tag_size, dist=dist)
            for row in _rows_for_frame(source, index, t, dets):
                for name in _NAMES:
                    buf[name].append(row.get(name))
                nbuf += 1
            result["frames"] += 1
            result["detections"] += len(dets)
            unreported += 1
            if nbuf >= row_group:
                flush()
            if report is not None and time.perf_counter() - last_report > 0.25:
                report(("frames", task["key"], unreported))
                last_report, unreported = time.perf_counter(), 0
        if report is not None and unreported:
            report(("frames", task["key"], unreported))
        if result["frames"] == 0:
            result["error"] = errors[0] if errors else f"{task['key']}: no frames"
            if task["kind"] == "images" and len(errors) > 1:
                result["error"] = f"none of the {len(errors)} images could be read; first: {errors[0]}"
        else:
            flush()
            parent.check()
            if errors:
                result["status"] = "partial"
                result["error"] = errors[0] if len(errors) == 1 or task["kind"] != "images" else \
                    f"{len(errors)} of {len(task['files'])} images could not be read; first: {errors[0]}"
            else:
                result["status"] = "done"
            result["seconds"] = round(time.perf_counter() - t0, 3)
            done = dict(result, finished=_now())
            del done["key"]
            writer.add_key_value_metadata({"tagsight.result": json.dumps(done, sort_keys=True)})
            writer.close()
            writer = None
            _commit(tmp, final)
    except Exception as e:  # noqa: BLE001 - any failure of one input is recorded, the run goes on
        msg = str(e) or e.__class__.__name__
        if task["key"] not in msg:
            msg = f"{task['key']}: {msg}"
        result.update(status="failed", error=msg)
    finally:
        if writer is not None:
            try:
                writer.close()
            except Exception:  # noqa: BLE001 - the real error is already recorded
                pass
        if os.path.exists(tmp):
            try:
                os.remove(tmp)
            except OSError:
                pass
    if result["status"] == "failed":
        # A complete file from an earlier run of a changed input is stale now.
        if os.path.exists(final):
            try:
                os.remove(final)
            except OSError:
                pass
        result["frames"] = result["detections"] = 0
    result["seconds"] = round(time.perf_counter() - t0, 3)
    return result


def _set_parent_death_signal() -> None:
    """Linux: the kernel kills this process when its parent dies (a killed run leaves no worker)."""
    if not sys.platform.startswith("linux"):
        return
    try:
        import ctypes
        import signal

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def _worker_main(conn, parent_pid: int) -> None:
    """A local worker process: receives tasks, sends progress and results, until it gets None."""
    import signal

    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the run handles Ctrl-C and stops its workers
    _set_parent_death_signal()
    _Parent(parent_pid).check()
    warnings.simplefilter("ignore")
    while True:
        try:
            task = conn.recv()
        except (EOFError, OSError):
            return
        if task is None:
            return
        result = process(task, report=conn.send)
        conn.send(("result", task["key"], result))


# ---------------------------------------------------------------------------------------- the engines


class _Worker:
    def __init__(self, ctx, parent_pid: int):
        self.conn, child = ctx.Pipe()
        self.proc = ctx.Process(target=_worker_main, args=(child, parent_pid), daemon=True,
                                name="tagsight-batch-worker")
        self.proc.start()
        child.close()
        self.task: Optional[dict] = None

    def stop(self, kill: bool = False) -> None:
        if self.proc.is_alive():
            if kill:
                self.proc.kill()
            else:
                try:
                    self.conn.send(None)
                except OSError:
                    self.proc.kill()
        self.proc.join(timeout=None if not kill else 5)
        self.conn.close()


def _failed(task: dict, why: str) -> dict:
    return {"key": task["key"], "status": "failed", "frames": 0, "detections": 0, "seconds": 0.0,
            "error": f"{task['key']}: {why}"}


def _run_local(tasks: list, workers: int, on_event: Callable[[tuple], None]) -> None:
    import multiprocessing as mp
    from multiprocessing.connection import wait

    ctx = mp.get_context("spawn")
    pending = list(tasks)
    pool: list = []
    me = os.getpid()
    try:
        for _ in range(min(workers, len(pending))):
            pool.append(_Worker(ctx, me))
        resent: dict = {}
        while pending or any(w.task is not None for w in pool):
            for w in list(pool):
                if w.task is None and pending:
                    task = pending.pop(0)
                    try:
                        w.conn.send(task)
                        w.task = task
                    except OSError:  # the worker died while idle: replace it, the task waits for the next
                        w.stop(kill=True)
                        pool.remove(w)
                        pool.append(_Worker(ctx, me))
                        resent[task["key"]] = resent.get(task["key"], 0) + 1
                        if resent[task["key"]] > 2:
                            on_event(("result", task["key"], _failed(task, "worker processes keep dying at start-up")))
                        else:
                            pending.insert(0, task)
            busy = [w for w in pool if w.task is not None]
            ready = wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=0.5)
            for w in busy:
                died = False
                while w.task is not None:
                    try:
                        if not w.conn.poll():
                            break
                        msg = w.conn.recv()
                    except (EOFError, OSError):
                        died = True
                        break
                    if msg[0] == "result":
                        on_event(msg)
                        w.task = None
                    else:
                        on_event(msg)
                if w.task is not None and (died or (w.proc.sentinel in ready and not w.proc.is_alive())):
                    w.proc.join()
                    code = w.proc.exitcode
                    how = f"killed by signal {-code}" if code is not None and code < 0 else f"exit code {code}"
                    on_event(("result", w.task["key"], _failed(w.task, f"the worker process died ({how}; out of memory?)")))
                    w.task = None
                    w.conn.close()
                    pool.remove(w)
                    if pending:
                        pool.append(_Worker(ctx, me))
    except BaseException:
        for w in pool:
            w.stop(kill=True)
        for w in pool:
            if w.task is not None:
                tmp = os.path.join(w.task["out"], "." + w.task["output"] + ".tmp")
                if os.path.exists(tmp):
                    os.remove(tmp)
        raise
    for w in pool:
        w.stop()


def _ray_task(task: dict, progress) -> dict:
    """A Ray task: one input (progress events go to the run's actor, at most a few per second)."""
    warnings.simplefilter("ignore")

    def report(event):
        progress.add.remote(event)

    return process(task, report=report)


def _run_ray(tasks: list, workers: Optional[int], address: Optional[str], on_event) -> dict:
    try:
        import ray
    except ImportError:
        raise ImportError("--engine ray needs Ray: pip install 'tagsight[ray]'") from None
    import logging

    started = False
    if not ray.is_initialized():
        kw = dict(include_dashboard=False, log_to_driver=False, logging_level=logging.WARNING,
                  configure_logging=True)
        if address:
            ray.init(address=address, **kw)
        else:
            try:
                cores = len(os.sched_getaffinity(0))
            except AttributeError:
                cores = os.cpu_count() or 1
            ray.init(num_cpus=workers or cores, **kw)
        started = True
    try:
        @ray.remote(num_cpus=0)
        class _Progress:
            def __init__(self):
                self.events = []

            def add(self, event):
                self.events.append(event)

            def take(self):
                events, self.events = self.events, []
                return events

        progress = _Progress.remote()
        remote = ray.remote(num_cpus=1, max_retries=0)(_ray_task)
        limit = workers or max(1, int(ray.cluster_resources().get("CPU", 1)))
        pending = list(tasks)
        running: dict = {}
        try:
            while pending or running:
                while pending and len(running) < limit:
                    t = pending.pop(0)
                    running[remote.remote(t, progress)] = t
                done, _ = ray.wait(list(running), num_returns=1, timeout=0.25)
                for ev in ray.get(progress.take.remote()):
                    on_event(ev)
                for ref in done:
                    t = running.pop(ref)
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # noqa: BLE001 - a dead worker or node: this input failed
                        first = str(e).strip().splitlines()[0] if str(e).strip() else ""
                        result = _failed(t, f"Ray task failed ({e.__class__.__name__}: {first})")
                    for ev in ray.get(progress.take.remote()):
                        on_event(ev)
                    on_event(("result", t["key"], result))
        except BaseException:
            for ref in running:
                ray.cancel(ref, force=True)
            raise
        return {"cluster_cpus": ray.cluster_resources().get("CPU")}
    finally:
        if started:
            ray.shutdown()


# ------------------------------------------------------------------------------------------ the run


def file_metadata(path) -> dict:
    """The tagsight metadata of one result file: {format, tagsight_version, input, kind, fingerprint,
    parameters (decimate, tag_size, camera {K, dist, source} or None, ...), result {status, frames, ...}}.
    Raises ValueError when the file is not a complete tagsight batch file."""
    pa, pq = _pa()
    p = os.fspath(path)
    try:
        md = pq.read_metadata(p).metadata or {}
    except (OSError, pa.ArrowException) as e:
        raise ValueError(f"{p}: not a readable Parquet file ({e})") from None
    try:
        info = json.loads(md[b"tagsight"])
        info["result"] = json.loads(md[b"tagsight.result"])
    except (KeyError, ValueError):
        raise ValueError(f"{p}: not a complete tagsight batch file (no tagsight footer)") from None
    return info


def _finished(out: str, inp: _Input, fingerprint: str, params: dict) -> Optional[dict]:
    """The result recorded in the input's Parquet footer when the file is complete and current."""
    path = os.path.join(out, inp.output)
    if not os.path.isfile(path):
        return None
    try:
        info = file_metadata(path)
    except (ValueError, ImportError):
        return None
    if (info.get("format") != FORMAT or info.get("input") != inp.key or info.get("fingerprint") != fingerprint
            or info.get("parameters") != params or info["result"].get("status") != "done"):
        return None
    return info


def read_manifest(out) -> dict:
    """The manifest of an output folder (see `run`). Raises ValueError when there is none."""
    p = os.path.join(os.fspath(out), MANIFEST)
    try:
        with open(p, encoding="utf-8") as f:
            m = json.load(f)
    except FileNotFoundError:
        raise ValueError(f"{os.fspath(out)}: no {MANIFEST} (not a tagsight batch output folder)") from None
    except (OSError, ValueError) as e:
        raise ValueError(f"{p}: cannot read the manifest ({e})") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT or not isinstance(m.get("inputs"), list):
        raise ValueError(f"{p}: not a tagsight batch manifest")
    return m


class _Lock:
    """An exclusive lock on the output folder (two runs writing one folder would undo each other)."""

    def __init__(self, out: str):
        self.path = os.path.join(out, _LOCK)
        self.fd = None

    def __enter__(self):
        self.fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            import fcntl
        except ImportError:  # not POSIX: no lock
            return self
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(self.fd)
            self.fd = None
            raise BatchUsageError(f"{os.path.dirname(self.path)}: another tagsight batch run is writing there") from None
        return self

    def __exit__(self, *exc):
        if self.fd is not None:
            os.close(self.fd)
            self.fd = None


def _summary_of(entries: Iterable[dict]) -> dict:
    s = {"inputs": 0, "done": 0, "partial": 0, "failed": 0, "frames": 0, "detections": 0}
    for e in entries:
        s["inputs"] += 1
        s[e["status"]] = s.get(e["status"], 0) + 1
        s["frames"] += e.get("frames") or 0
        s["detections"] += e.get("detections") or 0
    return s


def run(inputs, out, *, engine: str = "local", workers: Optional[int] = None, address: Optional[str] = None,
        camera=None, dist=None, tag_size: float = 1.0, decimate: int = 2, independent_frames: bool = False,
        progress: Optional[bool] = None, row_group_rows: int = ROW_GROUP_ROWS) -> dict:
    """Detects the tags in every frame of `inputs`, one Parquet file per input in the folder `out`, and
    returns the manifest (also written to ``out/_manifest.json``).

    Args:
        inputs: a path or a list of paths: video files, image files, folders (recursively: each video an
            input, the images of each folder one input), globs.
        out: the output folder (created). Reruns into it skip the inputs already done.
        engine: "local" (worker processes on this machine) or "ray".
        workers: local: number of processes (default: the cores); ray: most tasks at once (default: the
            cluster's CPUs), and the CPUs of a local Ray instance it starts.
        address: ray only: the cluster to join (``ray.init(address=...)``); default: the running Ray
            session if any, else a local instance started for the run.
        camera: intrinsics for every input without a sidecar camera file (``video.camera.json``): a
            camera file path, "fx,fy,cx,cy", (fx, fy, cx, cy) or a 3x3 K; `dist` its distortion. Without
            one, no poses.
        tag_size: side of the tag's black square, the unit of t.
        decimate, independent_frames: as for `tagsight detect` (videos are searched with the previous
            frames' tags as a prior unless `independent_frames`; images always on their own).
        progress: a progress bar on stderr (None: when stderr is a terminal).
        row_group_rows: rows a worker buffers before writing them out.

    The manifest: {format, tagsight_version, updated, parameters, summary {inputs, done, partial, failed,
    frames, detections}, last_run {...}, inputs: [{input, kind, output, status, frames, detections,
    seconds, error, camera, tagsight_version, parameters, finished}]}. ``last_run["results"]`` holds this
    run's inputs only (``skipped``: already done before).

    Raises BatchUsageError (a ValueError) for bad arguments, before anything is processed.
    """
    _pa()
    from . import __version__
    from .detect import Detector
    from .geometry import parse_camera

    if engine not in ("local", "ray"):
        raise BatchUsageError(f"engine must be 'local' or 'ray', not {engine!r}")
    if address and engine != "ray":
        raise BatchUsageError("address is for engine='ray'")
    if workers is not None and (isinstance(workers, bool) or not isinstance(workers, (int, np.integer)) or workers < 1):
        raise BatchUsageError(f"workers must be a positive integer, not {workers!r}")
    if not (isinstance(tag_size, (int, float, np.floating)) and np.isfinite(tag_size) and tag_size > 0):
        raise BatchUsageError(f"tag_size must be a positive number, not {tag_size!r}")
    if isinstance(row_group_rows, bool) or not isinstance(row_group_rows, (int, np.integer)) or row_group_rows < 1:
        raise BatchUsageError(f"row_group_rows must be a positive integer, not {row_group_rows!r}")
    try:
        detector_params = Detector(decimate=decimate, threads=1).params
    except ValueError as e:
        raise BatchUsageError(str(e)) from None
    detector_params.pop("threads", None)
    default_cam = None
    if camera is not None:
        try:
            K, file_dist = parse_camera(camera)
        except ValueError as e:
            raise BatchUsageError(f"camera: {e}") from None
        if dist is not None:
            from .geometry import _dist

            try:
                file_dist = _dist(dist)
            except ValueError as e:
                raise BatchUsageError(f"dist: {e}") from None
        default_cam = _camera_record(K, file_dist, "--camera")
    elif dist is not None:
        raise BatchUsageError("dist needs a camera")

    out = os.path.abspath(os.fspath(out))
    if os.path.exists(out) and not os.path.isdir(out):
        raise BatchUsageError(f"{out}: exists and is not a folder")
    items = discover(inputs, out)
    try:
        os.makedirs(out, exist_ok=True)
    except OSError as e:
        raise BatchUsageError(f"{out}: cannot create the output folder ({e.strerror or e})") from None
    if workers is None:
        try:
            workers = len(os.sched_getaffinity(0))
        except AttributeError:
            workers = os.cpu_count() or 1
        if engine == "ray":
            workers = None  # a local instance gets the cores; at most its (or the cluster's) CPUs at once

    common = {"decimate": int(decimate), "tag_size": float(tag_size), "independent_frames": bool(independent_frames),
              "detector": detector_params}
    t_start = time.perf_counter()
    started_at = _now()
    with _Lock(out):
        # Left over by a killed run (this run holds the lock: no other run is writing them).
        for name in os.listdir(out):
            if _TMP_NAME.match(name):
                try:
                    os.remove(os.path.join(out, name))
                except OSError:
                    pass
        try:
            old = {e["input"]: e for e in read_manifest(out)["inputs"] if isinstance(e, dict) and "input" in e}
        except ValueError:
            old = {}
        entries = dict(old)
        tasks, this_run = [], {}
        for inp in items:
            entry = {"input": inp.key, "kind": inp.kind, "output": inp.output, "status": "failed", "frames": 0,
                     "detections": 0, "seconds": 0.0, "error": None, "camera": None,
                     "tagsight_version": __version__, "parameters": None, "finished": None}
            try:
                fingerprint = inp.fingerprint()
                cam = default_cam
                side = sidecar_camera(inp.key)
                if side is not None:
                    try:
                        cam = _camera_record(*parse_camera(side), os.path.abspath(side))
                    except ValueError as e:
                        raise ValueError(f"sidecar camera: {e}") from None
            except (OSError, ValueError) as e:
                msg = str(e) if inp.key in str(e) else f"{inp.key}: {e}"
                entry.update(error=msg, output=None, finished=_now())
                stale = os.path.join(out, inp.output)
                if os.path.isfile(stale):
                    os.remove(stale)
                entries[inp.key] = this_run[inp.key] = entry
                continue
            params = _canonical(dict(common, camera=cam))
            entry.update(camera=None if cam is None else cam["source"], parameters=params)
            info = _finished(out, inp, fingerprint, params)
            if info is not None:
                r = info["result"]
                entry.update(status="done", frames=r.get("frames", 0), detections=r.get("detections", 0),
                             seconds=r.get("seconds", 0.0), finished=r.get("finished"),
                             tagsight_version=info.get("tagsight_version"))
                entries[inp.key] = this_run[inp.key] = entry
                continue
            entries[inp.key] = this_run[inp.key] = entry
            entry["status"] = "pending"
            tasks.append({"key": inp.key, "kind": inp.kind, "files": inp.files, "out": out, "output": inp.output,
                          "fingerprint": fingerprint, "parameters": params, "version": __version__,
                          "row_group_rows": int(row_group_rows)})

        manifest_path = os.path.join(out, MANIFEST)
        run_info = {"started": started_at, "engine": engine, "workers": workers, "address": address,
                    "inputs": len(items), "to_process": len(tasks), "skipped": len(items) - len(tasks)}

        def manifest(final: bool) -> dict:
            listed = [dict(entries[k]) for k in sorted(entries)]
            for e in listed:
                if e["status"] == "pending":  # not finished when the run stopped: a rerun redoes it
                    e["status"] = "failed" if final else "pending"
                    e["error"] = e["error"] or (f"{e['input']}: not processed (the run was interrupted)"
                                                if final else None)
            return {"format": FORMAT, "tagsight_version": __version__, "updated": _now(),
                    "parameters": _canonical(dict(common, camera=default_cam)), "summary": _summary_of(listed),
                    "last_run": run_info, "inputs": listed}

        frames_done = 0
        known_total: dict = {t["key"]: (len(t["files"]) if t["kind"] == "images" else None) for t in tasks}
        from .progress import Progress

        bar = Progress(total=None, desc=f"0/{len(tasks)} inputs", unit="frames", enabled=progress)
        n_finished = 0
        last_write = [0.0]

        def estimate_total() -> Optional[int]:
            known = [v for v in known_total.values() if v]
            if not known:
                return None
            unknown = sum(1 for v in known_total.values() if not v)
            return int(sum(known) + unknown * (sum(known) / len(known)))

        def on_event(ev: tuple) -> None:
            nonlocal frames_done, n_finished
            kind, key = ev[0], ev[1]
            if kind == "start":
                if ev[2]:
                    known_total[key] = int(ev[2])
                bar.total = estimate_total()
            elif kind == "frames":
                frames_done += ev[2]
                bar.update(ev[2])
            elif kind == "result":
                r = ev[2]
                e = entries[key]
                e.update(status=r["status"], frames=r["frames"], detections=r["detections"], seconds=r["seconds"],
                         error=r["error"], finished=_now())
                if r["status"] == "failed":
                    e["output"] = None
                n_finished += 1
                known_total[key] = r["frames"] if r["status"] != "failed" else 0
                bar.total = estimate_total()
                bar.desc = f"{n_finished}/{len(tasks)} inputs"
                bar.update(0)
                if time.perf_counter() - last_write[0] > 2.0:
                    _write_json_atomic(manifest_path, manifest(False))
                    last_write[0] = time.perf_counter()

        _write_json_atomic(manifest_path, manifest(False))
        try:
            if tasks:
                if engine == "local":
                    for t in tasks:
                        t["parent_pid"] = os.getpid()
                    _run_local(tasks, workers, on_event)
                else:
                    run_info.update(_run_ray(tasks, workers, address, on_event))
        finally:
            bar.close()
            seconds = time.perf_counter() - t_start
            processed = [this_run[t["key"]] for t in tasks]
            run_info.update(seconds=round(seconds, 3), frames=sum(e["frames"] for e in processed),
                            detections=sum(e["detections"] for e in processed))
            run_info["frames_per_second"] = round(run_info["frames"] / seconds, 2) if seconds > 0 else None
            run_info["results"] = _summary_of(this_run.values())
            run_info["problems"] = [{"input": e["input"], "status": e["status"], "error": e["error"]}
                                    for e in this_run.values() if e["status"] in ("failed", "partial")]
            m = manifest(True)
            _write_json_atomic(manifest_path, m)
    return m


# ----------------------------------------------------------------------------------------- reading


def load(out, columns: Optional[list] = None, include_partial: bool = True):
    """All rows of an output folder as one pyarrow Table (the inputs done, and with `include_partial` the
    frames that could be read of partial ones), in input then frame order. `columns`: a subset.
    Per-file metadata (camera, tag size, ...): `file_metadata` or the manifest."""
    pa, pq = _pa()
    out = os.fspath(out)
    m = read_manifest(out)
    ok = ("done", "partial") if include_partial else ("done",)
    files = []
    for e in m["inputs"]:
        f = os.path.join(out, e.get("output") or "")
        if e.get("output") and os.path.isfile(f):
            # The footer is the truth (a killed run's manifest may still say "pending" for a finished file).
            try:
                info = file_metadata(f)
            except ValueError:
                continue
            if info["result"].get("status") in ok and info.get("input") == e.get("input"):
                files.append(f)
    if columns is not None:
        bad = [c for c in columns if c not in _NAMES]
        if bad:
            raise ValueError(f"unknown column(s) {', '.join(map(repr, bad))}; the columns are {', '.join(_NAMES)}")
    schema = _schema()
    tables = [pq.read_table(f, columns=columns, schema=schema) for f in files]
    if not tables:
        t = schema.empty_table()
        return t if columns is None else t.select(columns)
    return pa.concat_tables([t.replace_schema_metadata(None) for t in tables])


# --------------------------------------------------------------------------------------------- CLI


def _cli_batch(args) -> int:
    from .cli import CliError, error

    if args.address and args.engine != "ray":
        raise CliError("--address needs --engine ray")
    try:
        m = run(args.inputs, args.output, engine=args.engine, workers=args.workers, address=args.address,
                camera=args.camera, tag_size=args.tag_size, decimate=args.decimate,
                independent_frames=args.independent_frames)
    except BatchUsageError as e:
        raise CliError(str(e)) from None
    except ImportError as e:
        raise CliError(str(e)) from None
    r = m["last_run"]
    bad = r["problems"]
    for e in bad[:20]:
        error(f"{e['status']}: {e['error']}")
    if len(bad) > 20:
        error(f"... and {len(bad) - 20} more; see {os.path.join(args.output, MANIFEST)}")
    s = r["results"]
    parts = [f"{s['done']} done" + (f" ({r['skipped']} already before)" if r["skipped"] else "")]
    if s["partial"]:
        parts.append(f"{s['partial']} partial")
    if s["failed"]:
        parts.append(f"{s['failed']} failed")
    fps = f" ({r['frames_per_second']:.1f} frames/s)" if r.get("frames") and r.get("frames_per_second") else ""
    print(f"tagsight batch: {s['inputs']} input{'s' if s['inputs'] != 1 else ''}: {', '.join(parts)}; "
          f"{r['frames']} frames, {r['detections']} detections processed in {r['seconds']:.1f} s{fps}; "
          f"results in {args.output}", flush=True)
    return 1 if bad else 0


def register_cli(sub) -> None:
    p = sub.add_parser(
        "batch",
        help="detect tags in many videos / image folders into Parquet files (resumable, parallel, Ray)",
        description="Detect course AR tags in every frame of many inputs (video files, image files, folders scanned "
        "recursively, globs): one Parquet file per input in RESULTS (one row per detection, plus a \"none\" row "
        "for each frame without one) and RESULTS/_manifest.json with each input's status. A rerun skips the inputs "
        "already done. Exit status 1 when some input failed.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="video files, image files, folders, globs")
    p.add_argument("-o", "--output", required=True, metavar="RESULTS", help="output folder")
    from .cli import add_camera_options

    add_camera_options(p, "a sidecar camera file beside an input (video.mp4 + video.camera.json) takes "
                          "precedence; without either, no poses")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="processes (local; default: the cores) or most Ray tasks at once (ray)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="local worker processes (default) or Ray tasks")
    p.add_argument("--address", metavar="ADDR", help="--engine ray: the Ray cluster to join (default: a local instance)")
    p.add_argument("--decimate", type=int, default=2, metavar="N",
                   help="search at 1/N resolution (default 2; 1 finds the tiniest tags, slower)")
    p.add_argument("--independent-frames", action="store_true",
                   help="search each video frame on its own (default: the previous frames' tags as a prior)")
    p.set_defaults(func=_cli_batch)
