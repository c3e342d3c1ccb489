"""Plots of a poses file: the camera's trajectory relative to the tag, and per-frame detection status and
reprojection error. ``tagsight plot POSES.jsonl -o FILE.png`` (and ``tagsight ar ... --plot FILE.png``).

The camera centre in the tag's frame is C = −Rᵀ t (handout frame: origin at the tag's top-left corner,
x toward its top-right, y toward its bottom-left, z into the tag). The 3-D view shows the height above
the tag as −z, so the camera appears above the tag square. Lengths are in the unit of the tag size the
poses were computed with (the poses file's header records it; the tag is drawn at that size). Points are
coloured by time (a colour bar gives the seconds; start and end are marked); frames without a pose
leave gaps in the lines rather than being bridged by them.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import pathlib

import numpy as np

__all__ = ["read_poses", "plot_poses", "poses_figure", "camera_centers", "check_plot_path", "PLOT_EXTENSIONS"]

PLOT_EXTENSIONS = (".png", ".svg", ".pdf", ".jpg", ".jpeg")


# ---------------------------------------------------------------------------------------------------
# Reading
# ---------------------------------------------------------------------------------------------------

def _finite(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _check_detection(d) -> str | None:
    """What is wrong with one detection record, or None."""
    if not isinstance(d, dict):
        return "not an object"
    if not isinstance(d.get("id"), int) or isinstance(d.get("id"), bool):
        return 'no integer "id"'
    c = d.get("corners")
    if not (isinstance(c, list) and len(c) == 4 and all(isinstance(p, list) and len(p) == 2 and all(map(_finite, p))
                                                        for p in c)):
        return '"corners" must be 4 [x, y] pairs of numbers'
    pose = d.get("pose")
    if pose is not None:
        if not isinstance(pose, dict):
            return '"pose" must be an object or null'
        R, t = pose.get("R"), pose.get("t")
        if not (isinstance(R, list) and len(R) == 3 and all(isinstance(r, list) and len(r) == 3 and all(map(_finite, r))
                                                            for r in R)):
            return '"pose.R" must be 3x3 numbers'
        if not (isinstance(t, list) and len(t) == 3 and all(map(_finite, t))):
            return '"pose.t" must be 3 numbers'
        err = pose.get("reprojection_error")
        if err is not None and not _finite(err):
            return '"pose.reprojection_error" must be a number or null'
    st = d.get("state", "detected")
    if not isinstance(st, str):
        return '"state" must be a string'
    return None


def _check_frame(d) -> str | None:
    if not isinstance(d, dict) or "frame" not in d or not isinstance(d.get("detections"), list):
        return 'expected {"frame": N, "time": S, "detections": [...]}'
    if not isinstance(d["frame"], int) or isinstance(d["frame"], bool):
        return '"frame" must be an integer'
    if "time" in d and d["time"] is not None and not _finite(d["time"]):
        return '"time" must be a number'
    for j, det in enumerate(d["detections"]):
        why = _check_detection(det)
        if why:
            return f"detection {j}: {why}"
    return None


def _parse_header(text: str, p: str, line: int) -> dict:
    try:
        h = json.loads(text)
    except (json.JSONDecodeError, RecursionError) as e:
        raise ValueError(f"{p}: line {line}: not a tagsight poses header ({e.__class__.__name__})") from None
    if not isinstance(h, dict) or not isinstance(h.get("header"), dict):
        raise ValueError(f'{p}: line {line}: expected {{"header": {{...}}}}')
    h = h["header"]
    ts = h.get("tag_size")
    if ts is not None and not (_finite(ts) and ts > 0):
        raise ValueError(f"{p}: line {line}: header tag_size must be a positive number, not {ts!r}")
    return h


def read_poses(path, with_header: bool = False):
    """Reads a poses file (JSON lines as written by ``tagsight ar --poses``, or its CSV form) into a list of
    frame dicts ``{"frame", "time", "detections": [...]}``; ``with_header=True``: ``(header, frames)``,
    header the file's header record (camera, tag size, ...; None in files written before it existed).
    Raises ValueError naming the file and line. Only a regular file is read."""
    from .files import open_regular

    p = os.fspath(path)
    try:
        raw = open_regular(p, "poses file")
    except FileNotFoundError:
        raise FileNotFoundError(2, f"{p}: cannot read poses file (no such file)") from None
    frames: list[dict] = []
    header = None
    with io.TextIOWrapper(raw, encoding="utf-8", newline="") as f:
        try:
            if p.lower().endswith(".csv"):
                first = f.readline()
                if first.startswith("#"):
                    header = _parse_header(first[1:].strip(), p, 1)
                    body, columns_line = f, 2
                else:
                    body, columns_line = _chain(first, f), 1
                rows = csv.DictReader(body)
                by_frame: dict[int, dict] = {}
                for i, row in enumerate(rows, start=columns_line + 1):
                    try:
                        n = int(row["frame"])
                        fr = by_frame.setdefault(n, {"frame": n, "time": float(row["time"]), "detections": []})
                        if row.get("id") in (None, ""):
                            continue
                        corners = [[float(row[f"x{k}"]), float(row[f"y{k}"])] for k in range(4)]
                        pose = None
                        if row.get("tx") not in (None, ""):
                            R = [[float(row[f"R{a}{b}"]) for b in range(3)] for a in range(3)]
                            err = row.get("reprojection_error")
                            pose = {"R": R, "t": [float(row[k]) for k in ("tx", "ty", "tz")],
                                    "rvec": [float(row[k]) for k in ("rx", "ry", "rz")],
                                    "reprojection_error": float(err) if err not in (None, "") else None}
                        det = {"id": int(row["id"]), "corners": corners, "pose": pose,
                               "tracked": row.get("tracked") in ("1", "True", "true"),
                               "state": row.get("state") or "detected"}
                        why = _check_detection(det)
                        if why:
                            raise ValueError(why)
                        fr["detections"].append(det)
                    except (KeyError, ValueError, TypeError) as e:
                        raise ValueError(f"{p}: line {i}: not a tagsight poses row ({e})") from None
                frames = [by_frame[k] for k in sorted(by_frame)]
            else:
                for i, line in enumerate(f, start=1):
                    line = line.strip()
                    if not line:
                        continue
                    if not frames and header is None and line.startswith('{"header"'):
                        header = _parse_header(line, p, i)
                        continue
                    try:
                        d = json.loads(line)
                    except (json.JSONDecodeError, RecursionError) as e:
                        raise ValueError(f"{p}: line {i}: not a tagsight poses line ({e.__class__.__name__}: "
                                         f"{str(e)[:80]})") from None
                    why = _check_frame(d)
                    if why:
                        raise ValueError(f"{p}: line {i}: not a tagsight poses line ({why})")
                    frames.append(d)
        except UnicodeDecodeError:
            raise ValueError(f"{p}: not a text file (a tagsight poses file is JSON lines or CSV)") from None
    if not frames:
        raise ValueError(f"{p}: no frames in the poses file")
    return (header, frames) if with_header else frames


def _chain(first: str, f):
    yield first
    yield from f


def camera_centers(frames: list[dict], tag_id: int | None = None):
    """Per frame with a pose (of ``tag_id``, or the first tag): (frame numbers, C = −Rᵀt as (N, 3))."""
    idx, cs = [], []
    for fr in frames:
        for d in fr["detections"]:
            if (tag_id is None or d["id"] == tag_id) and d.get("pose"):
                R = np.asarray(d["pose"]["R"], dtype=float)
                t = np.asarray(d["pose"]["t"], dtype=float)
                idx.append(fr["frame"])
                cs.append(-R.T @ t)
                break
    return np.asarray(idx, dtype=int), np.asarray(cs, dtype=float).reshape(-1, 3)


# ---------------------------------------------------------------------------------------------------
# Drawing
# ---------------------------------------------------------------------------------------------------

def check_plot_path(path) -> str:
    """Checks an output plot path before a run: a known extension and a writable location."""
    from .files import check_output

    p = os.fspath(path)
    if pathlib.Path(p).suffix.lower() not in PLOT_EXTENSIONS:
        raise ValueError(f"{p}: a plot must be a .png, .svg, .pdf or .jpg file")
    return check_output(p, "plot")


def _with_gaps(frames_idx: np.ndarray, values: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Inserts a NaN row wherever consecutive samples are more than one frame apart (lines break there)."""
    if len(frames_idx) < 2:
        return frames_idx.astype(float), values
    gap = np.flatnonzero(np.diff(frames_idx) > 1)
    if not len(gap):
        return frames_idx.astype(float), values
    x = np.insert(frames_idx.astype(float), gap + 1, np.nan)
    nan = np.full((len(gap),) + values.shape[1:], np.nan)
    v = np.insert(values, gap + 1, nan, axis=0)
    return x, v


def _unit(tag_size: float) -> str:
    """The unit of the plotted lengths, for axis labels."""
    return "tag sides" if tag_size == 1.0 else "tag-size units"


def _unit_note(tag_size: float) -> str:
    if tag_size == 1.0:
        return "lengths in tag sides (the tag's side = 1)"
    return f"lengths in the unit of the tag size (the tag's side = {tag_size:g})"


def plot_poses(frames_or_path, out_path, tag_size: float | None = None, title: str | None = None,
               dpi: int = 110, header=None) -> str:
    """Draws the trajectory / status / error figure of a poses file (or of the frame dicts
    :func:`read_poses` returns; see :func:`poses_figure`) and saves it to ``out_path`` (png, svg, pdf,
    jpg). ``tag_size``: the tag's side in the poses' unit (default: the file's header, else 1). The file is
    written under a temporary name and renamed when complete. Returns the path."""
    from .files import atomic_path

    out_path = os.fspath(out_path)
    ext = pathlib.Path(out_path).suffix.lower()
    if ext not in PLOT_EXTENSIONS:
        raise ValueError(f"{out_path}: a plot must be a .png, .svg, .pdf or .jpg file")
    fig = poses_figure(frames_or_path, tag_size=tag_size, title=title, header=header)
    with atomic_path(out_path, "plot") as tmp:
        try:
            fig.savefig(tmp, dpi=dpi, format=ext.lstrip(".").replace("jpg", "jpeg"))
        except ValueError as e:
            raise ValueError(f"{out_path}: cannot save plot ({e})") from None
    return out_path


def poses_figure(frames_or_path, tag_size: float | None = None, title: str | None = None, header=None):
    """The matplotlib Figure :func:`plot_poses` saves. Its axes are labelled (``fig.tagsight_axes``:
    "3d", "top", "colorbar", "status", "error"): the camera centre in 3-D and from above (lengths in the
    tag size's unit, the tag drawn at ``tag_size``), a colour bar of the time in seconds, the detection
    status per frame and the reprojection error in px (lines broken where frames have no pose).
    ``header``: the poses file's header record, when ``frames_or_path`` is a list of frames."""
    import matplotlib
    from matplotlib import cm as _cm
    from matplotlib.colors import Normalize
    from matplotlib.figure import Figure
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch
    from matplotlib.ticker import FormatStrFormatter

    if isinstance(frames_or_path, (str, os.PathLike)):
        header, frames = read_poses(frames_or_path, with_header=True)
    else:
        frames = list(frames_or_path)
        for i, fr in enumerate(frames):  # the poses file's own checks
            why = _check_frame(fr)
            if why:
                raise ValueError(f"frame record {i}: {why}")
    if not frames:
        raise ValueError("nothing to plot: no frames")
    if tag_size is None:
        tag_size = float(header["tag_size"]) if header and header.get("tag_size") else 1.0
    from .geometry import positive_size

    tag_size = positive_size(tag_size, "tag_size")

    s = float(tag_size)
    times = np.array([float(fr.get("time") or 0.0) for fr in frames])
    frame_no = np.array([int(fr["frame"]) for fr in frames])
    time_of = dict(zip(frame_no.tolist(), times.tolist()))
    t_lo, t_hi = float(times.min()), float(times.max())
    norm = Normalize(vmin=t_lo, vmax=t_hi if t_hi > t_lo else t_lo + 1e-9)
    cmap = matplotlib.colormaps["viridis"]
    ids = sorted({d["id"] for fr in frames for d in fr["detections"]})
    markers = ["o", "^", "s", "D", "v", "P"]

    fig = Figure(figsize=(11.5, 8.2))
    gs = fig.add_gridspec(3, 3, height_ratios=[3.3, 0.45, 1.35], width_ratios=[1, 1, 0.035], hspace=0.55,
                          wspace=0.18, left=0.06, right=0.94, top=0.9, bottom=0.07)
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    axtop = fig.add_subplot(gs[0, 1])
    cax = fig.add_subplot(gs[0, 2])
    axs = fig.add_subplot(gs[1, :2])
    axe = fig.add_subplot(gs[2, :2], sharex=axs)

    sq = np.array([[0, 0], [s, 0], [s, s], [0, s], [0, 0]], dtype=float)
    ax3.plot(sq[:, 0], sq[:, 1], np.zeros(5), color="k", lw=2)
    ax3.plot([0, s], [0, 0], [0, 0], color="r", lw=2)
    ax3.plot([0, 0], [0, s], [0, 0], color="g", lw=2)
    axtop.fill(sq[:, 0], sq[:, 1], color="0.85", ec="k")
    axtop.plot([0, s], [0, 0], color="r", lw=2)
    axtop.plot([0, 0], [0, s], color="g", lw=2)

    pts = [sq[:, :2]]
    zs = [0.0]
    for k, tid in enumerate(ids):
        fidx, C = camera_centers(frames, tid)
        if len(C) == 0:
            continue
        mk = markers[k % len(markers)]
        col = cmap(norm(np.array([time_of[f] for f in fidx])))
        gx, gC = _with_gaps(fidx, C)
        ax3.plot(gC[:, 0], gC[:, 1], -gC[:, 2], color="0.45", lw=0.8, alpha=0.7)
        ax3.scatter(C[:, 0], C[:, 1], -C[:, 2], c=col, s=7, marker=mk, depthshade=False)
        axtop.plot(gC[:, 0], gC[:, 1], color="0.45", lw=0.8, alpha=0.7)
        axtop.scatter(C[:, 0], C[:, 1], c=col, s=7, marker=mk)
        for (i, label) in ((0, "start"), (len(C) - 1, "end")):
            axtop.annotate(label, C[i, :2], xytext=(4, 4), textcoords="offset points", fontsize=8)
            ax3.text(C[i, 0], C[i, 1], -C[i, 2], f" {label}", fontsize=7)
        pts.append(C[:, :2])
        zs.extend((-C[:, 2]).tolist())
    have_pose = len(pts) > 1
    # Equal scale on the 3-D axes (trajectory and tag visible together).
    xy = np.vstack(pts)
    lo = np.array([xy[:, 0].min(), xy[:, 1].min(), min(zs)])
    hi = np.array([xy[:, 0].max(), xy[:, 1].max(), max(zs)])
    mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, s)
    ax3.set_xlim(mid[0] - half, mid[0] + half)
    ax3.set_ylim(mid[1] + half, mid[1] - half)  # y toward the tag's bottom: drawn away from the viewer
    ax3.set_zlim(max(0.0, mid[2] - half) if min(zs) >= 0 else mid[2] - half, mid[2] + half)
    unit = _unit(s)
    ax3.set_xlabel(f"x, TL→TR ({unit})", fontsize=8)
    ax3.set_ylabel(f"y, TL→BL ({unit})", fontsize=8)
    ax3.set_zlabel(f"height above tag, −z ({unit})", fontsize=8)
    ax3.tick_params(labelsize=7)
    ax3.set_title("camera centre C = −Rᵀt in the tag frame", fontsize=10)
    if not have_pose:
        axtop.text(0.5, 0.5, "no pose in any frame", transform=axtop.transAxes, ha="center", va="center")
    axtop.set_aspect("equal", adjustable="datalim")
    axtop.invert_yaxis()
    axtop.set_xlabel(f"x, tag TL→TR ({unit})", fontsize=9)
    axtop.set_ylabel(f"y, tag TL→BL ({unit})", fontsize=9)
    axtop.set_title("seen from above (the tag in grey, x red, y green)", fontsize=10)
    axtop.grid(alpha=0.3)
    sm = _cm.ScalarMappable(norm=norm, cmap=cmap)
    cb = fig.colorbar(sm, cax=cax)
    cb.set_label("time (s)")
    # Five evenly spaced ticks from the first frame's time to the last's (start and end readable).
    cb.set_ticks(np.linspace(t_lo, t_hi, 5) if t_hi > t_lo else [t_lo])
    cb.ax.yaxis.set_major_formatter(FormatStrFormatter("%.2f"))

    # Status strip and reprojection error per frame.
    status = np.zeros(len(frames), dtype=int)  # 0 none, 1 detected, 2 bridged / tracked
    for i, fr in enumerate(frames):
        st = [d.get("state", "detected") for d in fr["detections"]]
        status[i] = 1 if "detected" in st else (2 if st else 0)
    colors = {0: "0.8", 1: "tab:green", 2: "tab:orange"}
    labels = {0: "no tag", 1: "detected", 2: "bridged / tracked"}
    handles = []
    for v in (1, 2, 0):
        m = status == v
        if m.any():
            axs.bar(frame_no[m], np.ones(m.sum()), width=1.0, color=colors[v], linewidth=0)
        handles.append(Patch(color=colors[v], label=f"{labels[v]}: {int(m.sum())}"))
    axs.set_yticks([])
    axs.set_ylim(0, 1)
    axs.set_title("detection status per frame", fontsize=10, loc="left")
    axs.legend(handles=handles, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=3, fontsize=8, frameon=False,
               borderaxespad=0.1)
    # One legend for the tags (marker shape in the trajectory views, colour here), above the error panel,
    # outside every panel.
    tag_handles = []
    for k, tid in enumerate(ids):
        xs, es = [], []
        for fr in frames:
            for d in fr["detections"]:
                if d["id"] == tid and d.get("pose") and d["pose"].get("reprojection_error") is not None:
                    xs.append(fr["frame"])
                    es.append(d["pose"]["reprojection_error"])
                    break
        if xs:
            mk = markers[k % len(markers)]
            gx, ge = _with_gaps(np.asarray(xs), np.asarray(es, dtype=float))
            (ln,) = axe.plot(gx, ge, "-", marker=mk, ms=2.5, lw=0.8, label=f"tag {tid}")
            tag_handles.append(Line2D([], [], color=ln.get_color(), marker=mk, ms=5, lw=1, label=f"tag {tid}"))
    axe.set_xlabel("frame")
    axe.set_ylabel("reprojection error (px)")
    axe.set_title("reprojection error (gaps: frames without a pose)", fontsize=10, loc="left")
    axe.grid(alpha=0.3)
    axe.set_xlim(frame_no.min() - 0.5, frame_no.max() + 0.5)
    if len(tag_handles) > 1:
        axe.legend(handles=tag_handles, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=min(6, len(tag_handles)),
                   fontsize=8, frameon=False, borderaxespad=0.1)
    with_pose = sum(1 for fr in frames if any(d.get("pose") for d in fr["detections"]))
    fig.suptitle((title or "tagsight poses") + f" — {len(frames)} frames, a pose in {with_pose} "
                 f"({100.0 * with_pose / len(frames):.1f}%)", fontsize=11)
    fig.text(0.06, 0.935, _unit_note(s) + (f"; camera guessed" if header and header.get("camera_guessed") else ""),
             fontsize=8, color="0.3")
    fig.tagsight_axes = {"3d": ax3, "top": axtop, "colorbar": cax, "status": axs, "error": axe}
    return fig


# ---------------------------------------------------------------------------------------------------
# The command
# ---------------------------------------------------------------------------------------------------

def _cmd_plot(args) -> int:
    from . import cli
    from .cli import CliError
    from .files import WriteError, check_distinct, describe_error

    try:
        check_plot_path(args.output)
        check_distinct([("POSES", args.poses)], [("-o", args.output)])
        header, frames = read_poses(args.poses, with_header=True)
        tag_size = args.tag_size
        if tag_size is not None and header and header.get("tag_size") and abs(header["tag_size"] - tag_size) > 1e-12:
            cli.warn(f"--tag-size {tag_size:g} overrides the poses file's tag size {header['tag_size']:g}")
        if tag_size is None:
            tag_size = float(header["tag_size"]) if header and header.get("tag_size") else 1.0
        out = plot_poses(frames, args.output, tag_size=tag_size, header=header,
                         title=f"tagsight plot {os.path.basename(args.poses)}")
    except WriteError as e:
        raise CliError(describe_error(e), code=cli.EXIT_FAILURE) from None
    except (ValueError, OSError) as e:
        raise CliError(describe_error(e)) from None
    print(f"tagsight plot: wrote {out} ({len(frames)} frames)")
    return 0


def register_cli(subparsers) -> None:
    from .cli import EXIT_CODES_HELP, number

    p = subparsers.add_parser("plot", help="plot the camera trajectory and detection status of a poses file",
                              description="Camera trajectory relative to the tag (C = -R^T t) and, per frame, "
                                          "detection status and reprojection error, from a poses file written "
                                          "by `tagsight ar --poses`.", epilog=EXIT_CODES_HELP)
    p.add_argument("poses", metavar="POSES", help="poses file (.jsonl or .csv) from tagsight ar --poses")
    p.add_argument("-o", "--output", required=True, metavar="FILE.png", help="output image (png, svg, pdf, jpg)")
    p.add_argument("--tag-size", type=number(0, 1e9, lo_open=True), default=None, metavar="S",
                   help="tag side in the poses' unit, for the drawing (default: the poses file's header; 1 for "
                        "files without one)")
    p.set_defaults(func=_cmd_plot)
