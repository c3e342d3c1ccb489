"""Augmented reality on video: the frame-by-frame :class:`ARPipeline` and the ``tagsight ar`` command.

Per frame, the pipeline finds the tags (first near where tracking predicts them, on a zero-copy crop of
the frame; on the full frame when that fails and every ``full_every`` frames to discover new tags),
bridges short detection drop-outs by aligning the tag's last appearance to the new frame, smooths the
corners with a One-Euro filter, estimates the camera pose from the corners and keeps, of the two poses of
the planar ambiguity, the one consistent with the previous frame (so the cube never flips); then it draws
the template on the tag, the cube standing on it and/or the axes.

``tagsight ar INPUT -o OUTPUT ...`` runs it over a video, an image or a folder of frames and writes the
result (mp4 or images), optionally the poses (JSON lines or CSV) and a plot.
"""

from __future__ import annotations

import contextlib
import csv
import json
import math
import os
import pathlib
import sys
import time as _time
import warnings
from typing import Any

import numpy as np

from . import _core
from ._core import DegenerateError
from .geometry import _dist, default_camera, positive_size
from .video import YuvImage

__all__ = ["ARPipeline", "PosesWriter", "default_camera", "run_ar", "pose_record", "poses_header",
           "TEMPLATE_CUBE_ALPHA"]

TEMPLATE_CUBE_ALPHA = 0.6
"""The cube's opacity when a template is drawn too and no opacity is asked for: the template shows
through the cube (an opaque cube standing on the tag hides it in every frame)."""


def pose_record(pose) -> dict | None:
    """The poses-file form of a pose: R (3x3), t, rvec, reprojection_error (px), and when the corners'
    noise is known ``ambiguous`` (see :attr:`tagsight.Pose.ambiguous`)."""
    if pose is None:
        return None
    err = getattr(pose, "reprojection_error", None)
    out = {
        "R": np.asarray(pose.R, dtype=float).round(9).tolist(),
        "t": np.asarray(pose.t, dtype=float).round(9).tolist(),
        "rvec": np.asarray(pose.rvec, dtype=float).round(9).tolist(),
        "reprojection_error": None if err is None or not math.isfinite(err) else round(float(err), 5),
    }
    if getattr(pose, "log_likelihood_ratio", None) is not None:
        out["ambiguous"] = bool(pose.ambiguous)
    return out


def _template_image(t, what: str) -> np.ndarray:
    if isinstance(t, (str, os.PathLike)):
        from .video import read_image

        return read_image(t, keep_alpha=True, what=what)  # its transparency kept, as render.overlay does
    a = np.asarray(t)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or (a.ndim == 3 and a.shape[2] not in (1, 3, 4)):
        raise ValueError(f"{what} must be a uint8 image (HxW, HxWx3 BGR or HxWx4), got {a.dtype} {a.shape}")
    if a.shape[0] < 2 or a.shape[1] < 2:
        raise ValueError(f"{what} is too small: {a.shape}")
    return a


class ARPipeline:
    """Frame-by-frame AR: ``out, records = pipe.process(frame, time)``.

    Parameters:
        camera: 3x3 K, (fx, fy, cx, cy) or None. None: poses use :func:`default_camera` of the first
            frame's size (``camera_guessed`` is then True; the cube's shape is only as right as the guess).
        dist: OpenCV distortion (k1, k2, p1, p2[, k3]) or None.
        tag_size: the side of the tag's black square; t is in these units.
        template: None, an image (uint8 BGR array or a path) drawn on every tag, or ``{id: image}``.
        cube, axes, outline: what else to draw. ``outline=None`` draws the outline only when nothing else
            is drawn. The cube is opaque, or :data:`TEMPLATE_CUBE_ALPHA` translucent over a template,
            unless ``cube_style`` gives its ``alpha``.
        track: tracking on (default): one Rust video session (``tagsight::track::Session``) does the
            crop search, bridging, smoothing and temporally consistent poses. Off: every frame is detected
            on its own and each pose is the lower-error solution.
        smooth: with tracking, smooth the corners with the One-Euro filter (default: the session's, on).
        detector: a :class:`tagsight.Detector` (default settings otherwise).
        max_bridge: frames a lost detection may be bridged by alignment in a row.
        min_score: the least normalised correlation an alignment needs to be accepted.
        full_every: with tracking, the full frame is searched at least every this many frames.
        smoothing: dict of One-Euro parameters (min_cutoff, beta, d_cutoff) for the corners.
        session: dict of any other session parameters by name (:meth:`session_param_docs`).
        None for any of these keeps the Rust default.

    Each record is a dict: ``family``, ``id``, ``corners`` (4x2 list), ``pose`` (:func:`pose_record` or
    None), ``tracked`` (True when the corners are filtered or bridged rather than the raw detection),
    ``state`` ("detected" or "bridged"), ``margin`` (decoding confidence; None when bridged),
    ``id_from_track`` (an unsure reading settled by the track), and the live objects
    ``_pose`` (a Pose) and ``_homography`` for callers who want them (not written to files).
    """

    def __init__(self, camera=None, dist=None, tag_size: float = 1.0, template=None, cube: bool = True,
                 axes: bool = False, outline: bool | None = None, track: bool = True, smooth: bool | None = None,
                 detector=None, max_bridge: int | None = None, min_score: float | None = None,
                 full_every: int | None = None, smoothing: dict | None = None, cube_style: dict | None = None,
                 session: dict | None = None):
        from .detect import Detector

        self.tag_size = positive_size(tag_size, "tag_size")
        self.K = None if camera is None else self._camera_matrix(camera)
        self.camera_guessed = camera is None
        self.dist = _dist(dist)  # the one check (geometry): OpenCV's k1, k2, p1, p2[, k3], finite
        self.templates: dict[int, np.ndarray] = {}
        self.template: np.ndarray | None = None
        if isinstance(template, dict):
            for k, v in template.items():
                self.templates[int(k)] = _template_image(v, f"template for tag {k}")
        elif template is not None:
            self.template = _template_image(template, "template")
        self.cube = bool(cube)
        self.axes = bool(axes)
        self.outline = outline
        self.track = bool(track)
        self.detector = detector if detector is not None else Detector()
        if not isinstance(self.detector, Detector):
            raise TypeError(f"detector must be a tagsight.Detector, not {type(self.detector).__name__}")
        self.cube_style = dict(cube_style or {})
        if self.cube and "alpha" not in self.cube_style and (self.template is not None or self.templates):
            self.cube_style["alpha"] = TEMPLATE_CUBE_ALPHA
        sp = dict(session or {})
        for name, v in (("full_every", full_every), ("min_score", min_score), ("track_max_bridge", max_bridge),
                        ("track_smooth", None if smooth is None else bool(smooth))):
            if v is not None:
                sp[name] = v
        for k, v in (smoothing or {}).items():
            sp[k if k.startswith("track_filter_") else f"track_filter_{k}"] = v
        self._session = _core.Session(self.detector._core, sp, self.K, self.dist, self.tag_size)
        self.session_params = dict(self._session.params())
        self._frame_no = 0
        self._last_time: float | None = None
        self._stats = {"frames": 0, "detected": 0, "bridged": 0}
        # Seconds spent per stage, accumulated over the run (for benchmarks); detect, align and pose are
        # the session's.
        self._timings = {"detect": 0.0, "pose": 0.0, "overlay": 0.0, "cube": 0.0, "copy": 0.0}

    @staticmethod
    def session_param_docs() -> dict:
        """{name: (default, doc)} of the video session's parameters (from the Rust core)."""
        return {n: (v, doc) for n, v, doc in _core.Session.param_docs()}

    @property
    def stats(self) -> dict:
        """Counters: frames, detected, bridged, and the session's (crop_hits, full_searches, recovered,
        id_from_track, pose_from_previous, no_pose)."""
        if not self.track:
            return dict(self._stats)
        s = dict(self._session.stats())
        return {k: v for k, v in s.items() if not k.startswith("t_")}

    @property
    def timings(self) -> dict:
        """Seconds per stage over the run: detect, align, pose (in the session when tracking), overlay,
        cube, copy."""
        t = dict(self._timings)
        if self.track:
            s = self._session.stats()
            t.update(detect=s["t_detect"], align=s["t_align"], pose=s["t_pose"])
        return t

    @staticmethod
    def _camera_matrix(camera) -> np.ndarray:
        from .geometry import camera_matrix

        return np.asarray(camera_matrix(camera), dtype=np.float64)

    def reset(self) -> None:
        """Forgets all tracks (e.g. after a cut in the video)."""
        self._session.reset()
        self._last_time = None

    # -- untracked detection and pose -------------------------------------------------------------------

    def _detect_full(self, frame):
        t0 = _time.perf_counter()
        # Certain IDs only: an unsure one (id_certain=False) could put another ID's template on the tag.
        out = [d for d in self.detector.detect(frame) if d.id_certain]
        self._timings["detect"] += _time.perf_counter() - t0
        return out

    def _pose(self, d):
        from .geometry import estimate_pose

        t0 = _time.perf_counter()
        try:
            return estimate_pose(d.corners, self.K, side=self.tag_size, dist=self.dist, refine=True,
                                 corner_sigma=d.corner_sigma)
        except DegenerateError:
            return None  # the corners give no pose (degenerate quad); the parameters were checked
        finally:
            self._timings["pose"] += _time.perf_counter() - t0

    # -- drawing --------------------------------------------------------------------------------------

    def _draw(self, out: np.ndarray, records: list[dict], offset=(0, 0)) -> None:
        """Draws on ``out``, the region of the frame whose top-left pixel is ``offset`` (x, y)."""
        from . import render

        T = np.array([[1.0, 0, -offset[0]], [0, 1, -offset[1]], [0, 0, 1]])
        K = T @ self.K if self.K is not None else None
        for r in records:
            tid = r["id"]
            tpl = self.templates.get(tid, self.template)
            t0 = _time.perf_counter()
            if tpl is not None:
                render.overlay(out, T @ np.asarray(r["_homography"]), tpl, inplace=True)
            t1 = _time.perf_counter()
            self._timings["overlay"] += t1 - t0
            pose = r["_pose"]
            if pose is not None and self.cube:
                render.draw_cube(out, pose, K, self.tag_size, inplace=True, **self.cube_style)
            self._timings["cube"] += _time.perf_counter() - t1
            if pose is not None and self.axes:
                render.draw_axes(out, pose, K, self.tag_size, inplace=True)
            outline = self.outline if self.outline is not None else (tpl is None and not self.cube and not self.axes)
            if outline:
                render.draw_outline(out, np.asarray(r["corners"]) - np.asarray(offset, dtype=np.float64), inplace=True)

    def _draw_box(self, records: list[dict], w: int, h: int):
        """The region (x0, y0, x1, y1), even coordinates, that drawing ``records`` can touch: the tag quads
        and the projected cube / axes, padded for line widths and antialiasing; the whole frame when a
        drawn point is behind the camera (its projection is unbounded)."""
        pts = []
        s = self.tag_size
        corners3 = np.array([[x, y, z] for x in (0, s) for y in (0, s) for z in (-s, 0, s)], dtype=np.float64)
        for r in records:
            pts.append(np.asarray(r["corners"], dtype=np.float64).reshape(-1, 2))
            H = r.get("_homography")
            if H is not None and self.templates.get(r["id"], self.template) is not None:
                q = np.asarray(H, dtype=np.float64) @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1.0]])
                if not np.all(q[2] > 1e-12):
                    return (0, 0, w, h)
                pts.append((q[:2] / q[2]).T)
            pose = r.get("_pose")
            if pose is not None and (self.cube or self.axes) and self.K is not None:
                cam = corners3 @ np.asarray(pose.R, dtype=np.float64).T + np.asarray(pose.t, dtype=np.float64).reshape(3)
                if not np.all(cam[:, 2] > 1e-9):
                    return (0, 0, w, h)
                q = cam @ self.K.T
                pts.append(q[:, :2] / q[:, 2:3])
        p = np.concatenate(pts)
        if not np.all(np.isfinite(p)):
            return (0, 0, w, h)
        pad = 4 + 2 * float(self.cube_style.get("thickness", 3.0))
        x0 = int(np.clip(np.floor(p[:, 0].min() - pad), 0, w)) & ~1
        y0 = int(np.clip(np.floor(p[:, 1].min() - pad), 0, h)) & ~1
        x1 = min(w, int(np.clip(np.ceil(p[:, 0].max() + pad), 0, w)) + 1) & ~1
        y1 = min(h, int(np.clip(np.ceil(p[:, 1].max() + pad), 0, h)) + 1) & ~1
        if x1 <= x0 or y1 <= y0:
            return None
        return (x0, y0, x1, y1)

    # -- the frame step -------------------------------------------------------------------------------

    def process(self, frame: np.ndarray, time: float | None = None, draw: bool = True, inplace: bool = False):
        """Processes one BGR (or gray) uint8 frame taken at ``time`` seconds (default: the monotonic clock,
        for live sources). Returns ``(out, records)``: ``out`` is a drawn copy of the frame (``inplace``:
        the BGR frame itself, drawn on — saves a copy when the caller owns the frame), or the frame itself
        when no tag is seen (passed through unchanged). A :class:`tagsight.video.YuvImage` (a decoded video
        frame) works too: its luma is searched, and only the region drawn on is converted to BGR and back."""
        yuv = isinstance(frame, YuvImage)
        if not yuv and (not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.ndim not in (2, 3)):
            raise ValueError("frame must be a uint8 numpy array, HxW or HxWx3 (or a tagsight.video.YuvImage)")
        t = float(_time.monotonic() if time is None else time)
        if self._last_time is not None and t < self._last_time:
            self.reset()  # time went backwards (a new clip): start afresh
        self._last_time = t
        h, w = frame.shape[:2]
        if self.K is None:
            self.K = default_camera(w, h)
            self._session.set_camera(self.K, self.dist, self.tag_size)
        records: list[dict] = []

        pixels = frame.gray if yuv else frame
        if not self.track:
            self._stats["frames"] += 1
            for d in self._detect_full(pixels):
                records.append(make_record(d.family, d.id, d.corners, d.homography, self._pose(d), False,
                                            "detected", d.margin))
            self._stats["detected"] += len(records)
        else:
            records = self._process_tracked(pixels, t)
        self._frame_no += 1
        if not records or not draw:
            return frame, records
        return self.draw(frame, records, inplace=inplace), records

    def draw(self, frame: np.ndarray, records: list, inplace: bool = False) -> np.ndarray:
        """Draws ``records`` (of :meth:`process`, or smoothed by :func:`tagsight.track.smooth_poses`) on
        a copy of ``frame`` (``inplace``: on the BGR frame itself); the frame itself when there are none."""
        if not records:
            return frame
        if isinstance(frame, YuvImage):
            box = self._draw_box(records, frame.width, frame.height)
            if box is None:
                return frame
            t0 = _time.perf_counter()
            out = frame if inplace else frame.copy()
            roi = out.bgr(box)
            self._timings["copy"] += _time.perf_counter() - t0
            self._draw(roi, records, box[:2])
            t0 = _time.perf_counter()
            out.put_bgr(box, roi)
            self._timings["copy"] += _time.perf_counter() - t0
            return out
        t0 = _time.perf_counter()
        if inplace and frame.ndim == 3 and frame.shape[2] == 3 and frame.flags.writeable:
            out = frame
        else:
            out = frame.copy() if frame.ndim == 3 else np.repeat(frame[:, :, None], 3, axis=2)
        self._timings["copy"] += _time.perf_counter() - t0
        self._draw(out, records)
        return out

    def _process_tracked(self, frame, t):
        from .detect import Detector
        from .geometry import Pose

        records = []
        for (family, tid, corners, raw, H, state, tracked, on_track, score), det, pose in self._session.step(frame, t):
            d = None if det is None else Detector._wrap([det], None)[0]
            if d is not None and not d.id_certain:
                continue  # an unsure ID could put another ID's template on the tag
            p = None if pose is None else Pose._from_core_estimate(pose, self.K)
            records.append(make_record(family, tid, corners, H, p, tracked, state,
                                        None if d is None else d.margin, d is not None and d.id_from_track))
        return records


def make_record(family, tid, corners, H, pose, tracked, state, margin=None, id_from_track=False, **extra) -> dict:
    """One AR record (see :class:`ARPipeline`): ``H`` None is the homography of ``corners``; ``extra``
    keys (e.g. ``smoothed``) are added after the standard ones."""
    if H is None:
        from .geometry import square_homography

        H = square_homography(corners)
    return {
        "id_from_track": bool(id_from_track),
        "family": str(family),
        "id": int(tid),
        "corners": np.asarray(corners, dtype=float).round(4).tolist(),
        "pose": pose_record(pose),
        "tracked": bool(tracked),
        "state": state,
        "margin": None if margin is None else round(float(margin), 4),
        **extra,
        "_pose": pose,
        "_homography": np.asarray(H, dtype=np.float64),
    }


# ---------------------------------------------------------------------------------------------------
# Poses file
# ---------------------------------------------------------------------------------------------------

_CSV_FIELDS = ["frame", "time", "id", "state", "tracked",
               *[f"{c}{i}" for i in range(4) for c in ("x", "y")],
               *[f"R{i}{j}" for i in range(3) for j in range(3)],
               "tx", "ty", "tz", "rx", "ry", "rz", "reprojection_error"]


def poses_header(K, dist, tag_size: float, input_path=None, fps: float | None = None, width: int | None = None,
                 height: int | None = None, camera_guessed: bool = False) -> dict:
    """The header record of a poses file: what the poses mean (camera, distortion, tag size) and where they
    come from. ``tagsight plot`` draws the tag at ``tag_size``."""
    from . import __version__

    return {
        "tagsight": __version__,
        "input": None if input_path is None else os.fspath(input_path),
        "width": None if width is None else int(width),
        "height": None if height is None else int(height),
        "fps": None if fps is None else round(float(fps), 6),
        "K": None if K is None else np.asarray(K, dtype=float).round(9).tolist(),
        "dist": None if dist is None else [float(v) for v in np.ravel(dist)],
        "camera_guessed": bool(camera_guessed),
        "tag_size": float(tag_size),
    }


class PosesWriter:
    """Writes per-frame records as JSON lines (one object per frame) or CSV (``.csv``: one row per tag per
    frame; a frame without tags gets a row with only frame and time). Flushed after every frame.

    The file is created at the first ``write`` (an existing file is not touched before there is a frame
    to write), starting with the ``header`` record when one is set (:func:`poses_header`): in JSON lines
    ``{"header": {...}}``, in CSV the same JSON after ``# `` on the first line (``pandas.read_csv(...,
    comment="#")`` skips it). Write errors raise :class:`tagsight.files.WriteError` naming the file;
    :meth:`truncate` cuts the file back to its first n frames (to match a video that stopped early)."""

    def __init__(self, path, header: dict | None = None):
        from .files import check_output

        self.path = check_output(path, "poses file")
        self.csv = self.path.lower().endswith(".csv")
        self.header = header
        self._f = None
        self._w = None
        self._starts: list[int] = []  # file offset where each frame's records begin
        self.frames_written = 0

    def _fail(self, e: OSError, doing: str):
        from .files import WriteError

        raise WriteError(e.errno, f"{self.path}: cannot {doing} poses file ({e.strerror or e})") from None

    def _open(self) -> None:
        try:
            pathlib.Path(self.path).parent.mkdir(parents=True, exist_ok=True)
            self._f = open(self.path, "w", newline="" if self.csv else None, encoding="utf-8")
        except OSError as e:
            self._fail(e, "create")
        try:
            if self.header is not None:
                line = json.dumps({"header": self.header}, separators=(",", ":"))
                self._f.write(("# " + line if self.csv else line) + "\n")
            if self.csv:
                self._w = csv.writer(self._f)
                self._w.writerow(_CSV_FIELDS)
            self._f.flush()
        except OSError as e:
            self._fail(e, "write")

    def _tell(self) -> int | None:
        try:
            return self._f.tell()
        except (OSError, ValueError):
            return None

    def write(self, frame: int, time: float, records: list[dict]) -> None:
        if self._f is None:
            self._open()
        self._starts.append(self._tell())
        try:
            if self.csv:
                rows = []
                if not records:
                    rows.append([frame, round(time, 6)] + [""] * (len(_CSV_FIELDS) - 2))
                for r in records:
                    row: list = [frame, round(time, 6), r["id"], r.get("state", ""), int(bool(r.get("tracked")))]
                    row += [v for p in r["corners"] for v in p]
                    p = r.get("pose")
                    if p:
                        row += [v for rr in p["R"] for v in rr] + list(p["t"]) + list(p["rvec"])
                        row.append("" if p["reprojection_error"] is None else p["reprojection_error"])
                    else:
                        row += [""] * 16
                    rows.append(row)
                self._w.writerows(rows)
            else:
                dets = [{k: v for k, v in r.items() if not k.startswith("_")} for r in records]
                self._f.write(json.dumps({"frame": frame, "time": round(time, 6), "detections": dets},
                                         separators=(",", ":")) + "\n")
            self._f.flush()
        except OSError as e:
            # Whatever part of this frame reached the file is cut off again: the file ends at a frame.
            self.truncate(len(self._starts) - 1)
            self._fail(e, "write")
        self.frames_written += 1

    def truncate(self, n_frames: int) -> None:
        """Keeps the header and the first ``n_frames`` frames (no-op when the file holds no more)."""
        n = max(0, int(n_frames))
        if self._f is None or n >= len(self._starts):
            return
        pos = self._starts[n]
        if pos is None:
            return
        try:
            self._f.flush()
        except OSError:
            pass
        try:
            self._f.truncate(pos)
            self._f.seek(pos)
        except (OSError, ValueError):
            return
        del self._starts[n:]
        self.frames_written = n

    def close(self) -> None:
        if self._f is not None:
            f, self._f = self._f, None
            try:
                f.close()
            except OSError as e:
                self._fail(e, "write")

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


# ---------------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------------

def _parse_camera(spec: str):
    """--camera fx,fy,cx,cy or FILE (JSON / OpenCV YAML) → (K, dist). Raises CliError with one line on bad
    input (the same parser and message as every command: :func:`tagsight.cli.camera_option`)."""
    from .cli import camera_option

    return camera_option(spec)


CAMERA_GUESS_WARNING = ("no --camera given: guessing K with f = 0.9 * max(width, height) px and the principal point "
                        "at the centre; poses and the cube are approximate (pass --camera fx,fy,cx,cy or FILE.json)")


def _check_paths(input_path, output_path, kind: str, template, poses_path, plot_path, extra_inputs=()) -> None:
    """Every output checked before anything is read or written; no output may be an input or another
    output (by inode, so symlinks and hard links count)."""
    from . import files
    from .plot import check_plot_path

    files.check_output(output_path, "output", folder=(kind == "frames"))
    if poses_path is not None:
        files.check_output(poses_path, "--poses")
    if plot_path is not None:
        check_plot_path(plot_path)
    inputs = [("INPUT", input_path)]
    if isinstance(template, (str, os.PathLike)):
        inputs.append(("--template", template))
    inputs += list(extra_inputs)
    out = os.fspath(output_path)
    outputs = [("-o", out)]
    if kind == "pattern":
        folder, base = os.path.split(out)
        outputs = [("-o", os.path.join(folder, base % 0))]
        if os.path.isdir(os.fspath(input_path)):
            outputs.append(("-o (its folder)", folder or "."))
    outputs += [("--poses", poses_path), ("--plot", plot_path)]
    files.check_distinct(inputs, outputs)


class LagSmoother:
    """Fixed-lag offline smoothing for a video file: frames are held back until ``lag`` frames follow
    them, and emitted ``batch`` at a time with their records smoothed over the last ``past`` and the
    next ``lag`` (or more) frames by :func:`tagsight.track.smooth_poses` (the planar ambiguity decided over
    that window, poses smoothed forward and backward, gaps of at most ``max_gap`` frames filled from both
    sides); one smoothing per batch (with ``batch=5`` it costs a fifth of smoothing for every frame).
    Memory: ``lag + batch`` frames. Why ``max_gap`` 6: a gap's pose is interpolated by the motion model, good over a few frames; on Tag0's
    16-frame gap (frames 502-517) the interpolated cube visibly left the tag (one tag side off at frame
    510), so longer gaps stay without a pose until the plane itself is followed.

    **The plane followed backwards.** When a tag is first read in a frame (its track has no record in
    the frames held back), its plane is aligned from that frame back through the held frames not yet
    emitted (the aligner of the session, each step verified by its correlation ≥ ``min_score``): the frames
    before a tag is first read (grazing views, a blur streak) get ``state="bridged"`` records from the
    frame after them."""

    def __init__(self, K, tag_size: float = 1.0, dist=None, lag: int = 15, past: int = 30, max_gap: int = 6,
                 min_score: float = 0.75, min_coverage: float = 0.6, batch: int = 5):
        self.K, self.tag_size, self.dist = K, tag_size, dist
        self.lag, self.past, self.max_gap = int(lag), int(past), int(max_gap)
        self.batch = max(1, int(batch))
        self.min_score, self.min_coverage = float(min_score), float(min_coverage)
        self._frames: list = []  # (frame, time, records, samples, image) of the window
        self._emitted = 0  # how many of the window's frames were emitted

    def push(self, frame, time: float, records: list, image=None) -> list:
        """Adds a processed frame (``image``: its pixels, for following a new tag's plane backwards);
        returns the ``[(frame, records)]`` now ready (oldest first)."""
        from .track import _samples

        if image is not None and self.K is not None:
            self._follow_back(records, image)
        self._frames.append((frame, float(time), records, _samples(records), image))
        # Emitted in batches of `batch` frames, each with at least `lag` frames after it: one smoothing
        # of the window per batch instead of one per frame.
        if len(self._frames) - self._emitted >= self.lag + self.batch:
            return self._emit(self.batch)
        return []

    def flush(self) -> list:
        """The frames still held back, smoothed with what is known."""
        return self._emit(len(self._frames) - self._emitted)

    def _emit(self, count: int) -> list:
        from .track import smooth_poses

        i0 = self._emitted
        idx = range(i0, i0 + count)
        if count <= 0:
            return []
        window = [(t, recs) for _, t, recs, _, _ in self._frames]
        if self.K is not None and any(f[3] for f in self._frames):
            sm = smooth_poses(window, self.K, tag_size=self.tag_size, dist=self.dist, only=idx, max_gap=self.max_gap,
                              samples=[f[3] for f in self._frames])
            recs = [sm[i][1] for i in idx]
        else:
            recs = [self._frames[i][2] for i in idx]
        out = []
        for i, rs in zip(idx, recs):
            out.append((self._frames[i][0], rs))
            self._frames[i] = self._frames[i][:4] + (None,)  # its pixels are drawn on from here: not a template
        self._emitted += count
        if self._emitted > self.past:  # drop what is older than the past context
            drop = self._emitted - self.past
            del self._frames[:drop]
            self._emitted -= drop
        return out


    def _follow_back(self, records, image) -> None:
        from .geometry import estimate_pose
        from .track import _samples, align_tag

        held = range(len(self._frames) - 1, self._emitted - 1, -1)  # newest first, not yet emitted
        for r in records:
            key = (r.get("family", "course"), r["id"])
            if r.get("state") != "detected" or r.get("_pose") is None:
                continue
            if any(key == (q.get("family", "course"), q["id"]) for f in self._frames for q in f[2]):
                continue  # not a new track
            corners = np.asarray(r["corners"], dtype=np.float64)
            prev = corners
            for j in held:
                _, _, recs, _, img = self._frames[j]
                if img is None:
                    break
                try:
                    a = align_tag(image, corners, img, prev)
                except ValueError:
                    break
                if a.score < self.min_score or a.coverage < self.min_coverage:
                    break
                try:
                    pose = estimate_pose(a.corners, self.K, side=self.tag_size, dist=self.dist, refine=True)
                except ValueError:
                    break
                recs.append(make_record(key[0], key[1], a.corners, None, pose, True, "bridged"))
                self._frames[j] = self._frames[j][:3] + (_samples(recs), img)
                prev = a.corners


def run_ar(input_path, output_path, *, family=None, template=None, cube: bool = False, axes: bool = False,
           camera=None,
           dist=None, tag_size: float = 1.0, poses_path=None, plot_path=None, track: bool = True,
           smooth: bool = True,
           fps: float | None = None, preset: str = "ultrafast", crf: int | None = None, progress: bool | None = None,
           on_warning=None, max_frames: int | None = None, threads: bool = True,
           cube_alpha: float | None = None, frames_dir: bool = False, stop=None, max_pixels: int | None = None,
           extra_inputs=(), detector=None, causal: bool = False) -> dict:
    """Runs the AR pipeline over a video / image / folder and writes the result. Returns a summary dict
    (frames, frames_with_pose, detected, bridged, seconds, fps, truncated, interrupted, outputs, timings,
    stats).

    ``family``: the marker families to track (as for :class:`tagsight.Detector`; None = the course tag).
    ``camera``: K (3x3), (fx, fy, cx, cy) or None (guessed, see :func:`default_camera`; ``on_warning`` is
    then told, after the input has been opened). ``dist``: OpenCV's (k1, k2, p1, p2[, k3]), checked here.
    ``crf``: libx264 quality; None (default) encodes at CRF 23 capped at the input video's bit rate, so the
    output stays near the input's size. ``frames_dir``: ``output_path`` is a folder of numbered PNGs (a
    path without a video or image extension is otherwise an error). ``threads``: decode ahead and encode
    in background threads. ``cube_alpha``: opacity of the cube (below 1 the template shows through; None:
    opaque, or :data:`TEMPLATE_CUBE_ALPHA` with a template).
    ``stop``: a callable polled after every frame; when it returns true the run ends there as if the input
    had (``summary["interrupted"]`` holds its value), every output complete. ``max_pixels``: the input
    frame size cap (:func:`tagsight.files.max_pixels`). ``extra_inputs``: (label, path) pairs of other
    files the run reads (e.g. the camera file), which no output may overwrite. ``detector``: a
    :class:`tagsight.Detector` (e.g. ``Detector(ids=[7])``), default settings otherwise.
    ``causal``: poses from the past frames only (as live), the corners smoothed by the One-Euro filter
    (``smooth``); by default, on a video with tracking, the corners are left raw and each frame's poses
    are smoothed with the 15 frames after it too (:class:`LagSmoother`; the ambiguity decided over the
    track, gaps filled from both sides), so the output trails the input by 15 frames.

    Nothing is written before every input and output has been checked; the video and the poses file are
    created at the first frame. Raises ValueError / OSError (with the path) on bad input; a failed write
    raises :class:`tagsight.files.WriteError` after cutting the poses file back to the frames the video
    holds. On KeyboardInterrupt every output is closed (the plot drawn) and the exception re-raised.
    """
    from .files import WriteError, describe_error
    from .plot import plot_poses
    from .progress import Progress
    from .video import (ThreadedSink, TruncatedVideoWarning, check_fps, count_frames, open_sink, open_source,
                        output_kind, prefetch)

    tag_size = positive_size(tag_size, "tag_size")
    if cube_alpha is not None and not (isinstance(cube_alpha, (int, float)) and 0.0 <= cube_alpha <= 1.0):
        raise ValueError(f"cube_alpha must be in [0, 1] or None, got {cube_alpha!r}")
    if max_frames is not None and (isinstance(max_frames, bool) or not isinstance(max_frames, int) or max_frames < 1):
        raise ValueError(f"max_frames must be a positive integer or None, got {max_frames!r}")
    if fps is not None:
        fps = check_fps(fps)
    dist = _dist(dist)
    K = None
    if camera is not None:
        from .geometry import camera_matrix

        K = camera_matrix(camera)
    kind = output_kind(output_path, frames_dir)
    _check_paths(input_path, output_path, kind, template, poses_path, plot_path, extra_inputs)

    tpl = _template_image(template, "template") if template is not None else None
    # A video's frames stay YUV from decoder to encoder (YuvImage): only the drawn region is converted.
    src = open_source(input_path, fps=fps, threads=threads, max_pixels=max_pixels, yuv=True)
    try:
        if K is None and on_warning is not None and (cube or axes or poses_path or plot_path):
            on_warning(CAMERA_GUESS_WARNING)
        from .detect import Detector

        pipe = ARPipeline(camera=K, dist=dist, tag_size=tag_size, template=tpl, cube=cube, axes=axes,
                          # Offline the poses are smoothed, so the corners are not: smoothing both lags (on
                          # the hand-held clips of bench_session, pose smoothing on raw corners: rotation p95
                          # 0.38 / 0.43 deg, on One-Euro corners 0.36 / 0.47).
                          track=track, smooth=smooth and (causal or src.kind != "video"),
                          detector=detector if detector is not None else
                          (Detector(family=family) if family is not None else None),
                          cube_style=None if cube_alpha is None else {"alpha": float(cube_alpha)})
        sink = open_sink(output_path, fps=src.fps, preset=preset, crf=crf, max_bitrate=src.bit_rate,
                         frames=frames_dir)
        poses = PosesWriter(poses_path) if poses_path else None
    except BaseException:
        src.close()
        raise
    if threads:
        sink = ThreadedSink(sink)

    def _header() -> dict:  # the poses file's header record; the plot notes a guessed camera from it too
        return poses_header(pipe.K, pipe.dist, tag_size, input_path, src.fps, src.width, src.height,
                            pipe.camera_guessed)

    history: list[dict] = [] if plot_path else None
    bar = Progress(src.frame_count, desc="tagsight ar", enabled=progress)
    n = with_pose = 0
    t0 = _time.perf_counter()
    truncated = False
    interrupted = None
    timings = {"decode": 0.0, "encode": 0.0, "poses_file": 0.0}
    frames = None
    failure: BaseException | None = None
    sink_failed = False
    lagger = (LagSmoother(pipe.K, tag_size, pipe.dist, min_score=pipe.session_params["min_score"],
                          min_coverage=pipe.session_params["min_coverage"])
              if (track and not causal and src.kind == "video") else None)
    processed = 0

    def _emit(index, time, out, recs):
        nonlocal n, with_pose, sink_failed
        tc = _time.perf_counter()
        if poses is not None:
            if poses.header is None:
                poses.header = _header()
            poses.write(index, time, recs)  # before the video: a failed poses write leaves both equal
        td = _time.perf_counter()
        timings["poses_file"] += td - tc
        try:
            sink.write(out)
        except WriteError:
            sink_failed = True
            raise
        timings["encode"] += _time.perf_counter() - td
        if history is not None:
            history.append({"frame": index, "time": time,
                            "detections": [{k: v for k, v in r.items() if not k.startswith("_")} for r in recs]})
        n += 1
        with_pose += any(r["pose"] is not None for r in recs)

    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always", TruncatedVideoWarning)
            frames = prefetch(src) if threads else iter(src)
            while True:
                ta = _time.perf_counter()
                fr = next(frames, None)
                tb = _time.perf_counter()
                timings["decode"] += tb - ta
                if fr is None:
                    break
                # The decoder hands over a fresh array per frame: draw on it directly.
                if lagger is None:
                    out, recs = pipe.process(fr.image, fr.time, inplace=True)
                    _emit(fr.index, fr.time, out, recs)
                else:
                    _, recs = pipe.process(fr.image, fr.time, draw=False)
                    if pipe.K is not None and lagger.K is None:
                        lagger.K = pipe.K
                    pixels = fr.image.gray if isinstance(fr.image, YuvImage) else fr.image
                    for (fi, ft, img), rs in lagger.push((fr.index, fr.time, fr.image), fr.time, recs, pixels):
                        _emit(fi, ft, pipe.draw(img, rs, inplace=True), rs)
                bar.update()
                processed += 1
                if max_frames is not None and processed >= max_frames:
                    break
                if stop is not None:
                    interrupted = stop()
                    if interrupted:
                        break
            if lagger is not None:  # the frames held back, smoothed with what is known
                for (fi, ft, img), rs in lagger.flush():
                    _emit(fi, ft, pipe.draw(img, rs, inplace=True), rs)
        for w in caught:
            if issubclass(w.category, TruncatedVideoWarning):
                truncated = True
            if on_warning is not None:
                on_warning(str(w.message))
            else:
                warnings.warn(str(w.message), w.category, stacklevel=2)
    except BaseException as e:
        failure = e
        if isinstance(e, KeyboardInterrupt) and lagger is not None and not sink_failed:
            with contextlib.suppress(Exception, KeyboardInterrupt):  # keep the frames held back too
                for (fi, ft, img), rs in lagger.flush():
                    _emit(fi, ft, pipe.draw(img, rs, inplace=True), rs)
        raise
    finally:
        if threads and frames is not None:
            frames.close()  # stops the decoding thread before its container is closed
        bar.close()
        te = _time.perf_counter()
        close_error: BaseException | None = None
        try:
            sink.close()
        except WriteError as e:
            sink_failed, close_error = True, e
        except BaseException as e:  # noqa: BLE001 - e.g. a second interrupt during the flush
            close_error = e
        timings["encode"] += _time.perf_counter() - te
        src.close()
        held_note = ""
        if sink_failed:
            # The video stopped early: cut the poses file back to the frames it holds, and say so.
            held = count_frames(output_path) if kind == "video" else (
                sink.frames_accepted if threads else sink.frames_written)
            if poses is not None:
                poses.truncate(held)
            held_note = (f"; {os.fspath(output_path)} holds {held} frame{'s' if held != 1 else ''}"
                         + (f", the poses file as many" if poses is not None else ""))
        if poses is not None:
            try:
                poses.close()
            except WriteError as e:
                close_error = close_error or e
        if isinstance(failure, KeyboardInterrupt) and history:
            # Interrupted by an exception (not through `stop`): the plot of what was done is still drawn.
            with contextlib.suppress(ValueError, OSError, KeyboardInterrupt):
                plot_poses(history, plot_path, tag_size=tag_size, header=_header(),
                           title=f"tagsight ar {os.path.basename(os.fspath(input_path))} (interrupted)")
        err = failure if failure is not None else close_error
        if isinstance(err, WriteError) and held_note:
            raise WriteError(err.errno, describe_error(err) + held_note) from None
        if failure is None and close_error is not None:
            raise close_error
    seconds = _time.perf_counter() - t0
    if n == 0:
        raise ValueError(f"{input_path}: no frame could be decoded")
    written = sink.frames_written
    outputs = [(os.fspath(output_path), written)] + ([(os.fspath(poses_path), poses.frames_written)] if poses else [])
    if plot_path:
        plot_poses(history, plot_path, tag_size=tag_size, header=_header(),
                   title=f"tagsight ar {os.path.basename(os.fspath(input_path))}")
        outputs.append((os.fspath(plot_path), None))
    return {
        "frames": n,
        "frames_with_pose": with_pose,
        "detected": pipe.stats["detected"],
        "bridged": pipe.stats["bridged"],
        "seconds": seconds,
        "fps": n / seconds if seconds > 0 else float("inf"),
        "truncated": truncated,
        "interrupted": interrupted or None,
        "camera_guessed": pipe.camera_guessed,
        "outputs": [p for p, _ in outputs],
        "frames_written": {p: k for p, k in outputs if k is not None},
        "timings": {**timings, **pipe.timings},
        "stats": dict(pipe.stats),
    }


def describe_outputs(summary: dict) -> str:
    """"out.mp4 (554 frames), poses.jsonl (554 frames), traj.png" for a summary of :func:`run_ar`."""
    fw = summary.get("frames_written", {})
    return ", ".join(f"{p} ({fw[p]} frame{'s' if fw[p] != 1 else ''})" if p in fw else p for p in summary["outputs"])


def _cmd_ar(args) -> int:
    import signal

    from . import cli
    from .cli import CliError, warn
    from .files import WriteError, describe_error

    from .detect import Detector, detector_options

    K, dist = _parse_camera(args.camera)
    try:
        from .detect import family_option

        family = family_option(args.family)
        options = detector_options(args)
        detector = Detector(family=family, **options) if options else None
    except (ValueError, OSError) as e:
        raise CliError(describe_error(e)) from None
    extra = []
    if args.camera and os.path.exists(args.camera):
        extra.append(("--camera", args.camera))
    for item in (args.family or "").split(","):
        if item.strip().lower().endswith((".yml", ".yaml")) and os.path.exists(item.strip()):
            extra.append(("--family", item.strip()))
    try:
        with cli.graceful() as stop:
            summary = run_ar(args.input, args.output, family=family, template=args.template,
                             cube=args.cube,
                             axes=args.axes,
                             camera=K, dist=dist, tag_size=args.tag_size, poses_path=args.poses,
                             plot_path=args.plot, track=not args.no_track, smooth=not args.no_smooth, fps=args.fps,
                             preset=args.preset, crf=args.crf, progress=None if not args.quiet else False,
                             on_warning=warn, cube_alpha=args.cube_alpha, frames_dir=args.frames, stop=stop,
                             extra_inputs=extra, detector=detector, causal=args.causal)
    except WriteError as e:
        raise CliError(describe_error(e), code=cli.EXIT_FAILURE) from None
    except (ValueError, OSError) as e:
        raise CliError(describe_error(e)) from None
    s = summary
    if s["interrupted"]:
        name = signal.Signals(s["interrupted"]).name
        print(f"tagsight ar: interrupted by {name} after {s['frames']} frames; wrote {describe_outputs(s)}",
              file=sys.stderr)
        return cli.exit_code_for(s["interrupted"])
    if not args.quiet:
        print(f"tagsight ar: {s['frames']} frames in {s['seconds']:.1f} s ({s['fps']:.1f} fps), a pose in "
              f"{s['frames_with_pose']} ({100.0 * s['frames_with_pose'] / s['frames']:.1f}%), "
              f"{s['bridged']} bridged; wrote {describe_outputs(s)}", file=sys.stderr)
    return 0


def register_cli(subparsers) -> None:
    from .cli import EXIT_CODES_HELP, add_camera_options, number
    from .video import MAX_FPS, MIN_FPS, X264_PRESETS

    p = subparsers.add_parser(
        "ar",
        help="draw a template and/or a cube on the tags of a video, image or folder of frames",
        description="Augmented reality on a video, an image or a folder of frames: every input frame is "
                    "written to OUTPUT (same size and frame rate; frames without a tag unchanged), with the "
                    "template warped onto each tag and/or a cube standing on it.",
        epilog=EXIT_CODES_HELP,
    )
    p.add_argument("input", metavar="INPUT", help="video file, image, or folder of images (sorted by name)")
    p.add_argument("-o", "--output", required=True, metavar="OUTPUT",
                   help="output: a video (.mp4, .mkv, .mov, ...; H.264), an image (single-frame input), a "
                        "name_%%06d.png pattern, or with --frames a folder of PNG frames")
    p.add_argument("--frames", action="store_true",
                   help="OUTPUT is a folder: write one PNG per frame (frame_000000.png, ...)")
    p.add_argument("--template", metavar="IMG", help="image warped onto each tag (top edge along TL->TR)")
    p.add_argument("--cube", action="store_true", help="draw a cube (side = tag side) standing on each tag")
    p.add_argument("--cube-alpha", type=number(0, 1), default=None, metavar="A",
                   help=f"cube opacity 0..1 (below 1 the template shows through); default 1, or "
                        f"{TEMPLATE_CUBE_ALPHA:g} with --template")
    p.add_argument("--axes", action="store_true", help="draw the tag's x (red), y (green), z (blue) axes")
    add_camera_options(p, "without it K is guessed (f = 0.9*max(w,h)) and a warning is printed")
    from .detect import add_family_option

    add_family_option(p)
    p.add_argument("--poses", metavar="FILE",
                   help="write per-frame poses: JSON lines, or CSV if FILE ends in .csv (first line: a header "
                        "record with K, dist, tag size, input)")
    p.add_argument("--plot", metavar="FILE.png", help="plot the camera trajectory and detection status")
    p.add_argument("--no-track", action="store_true",
                   help="detect every frame independently (no bridging, smoothing or flip resolution)")
    p.add_argument("--causal", action="store_true",
                   help="poses from past frames only, as live (default on a video file: each frame's poses are "
                        "also smoothed with the 15 frames after it, the output trailing by 15 frames)")
    p.add_argument("--no-smooth", action="store_true",
                   help="with tracking, do not smooth the corners (--causal or images; offline on a video they "
                        "are left raw anyway and the poses are smoothed)")
    p.add_argument("--fps", type=number(MIN_FPS, MAX_FPS), default=None, metavar="F",
                   help=f"frame rate for image/folder inputs, {MIN_FPS:g}..{MAX_FPS:g} (default 30)")
    p.add_argument("--preset", default="ultrafast", choices=X264_PRESETS, metavar="P",
                   help="libx264 preset (ultrafast, superfast, veryfast, ..., default ultrafast)")
    p.add_argument("--crf", type=number(0, 51, integer=True), default=None, metavar="N",
                   help="libx264 quality 0..51, lower is better; default: 23, capped at the input video's bit rate "
                        "(so the output stays near the input's size)")
    from .detect import add_detector_options

    add_detector_options(p)
    p.add_argument("-q", "--quiet", action="store_true", help="no progress bar, no summary")
    p.set_defaults(func=_cmd_ar)
