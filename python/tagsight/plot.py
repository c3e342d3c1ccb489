"""Plots of a poses file: the camera's trajectory relative to the tag, and per-frame detection status and
reprojection error. ``tagsight plot POSES.jsonl -o FILE.png`` (and ``tagsight ar ... --plot FILE.png``).

The camera centre in the tag's frame is C = −Rᵀ t (handout frame: origin at the tag's top-left corner,
x toward its top-right, y toward its bottom-left, z into the tag). The 3-D view shows the height above
the tag as −z, so the camera appears above the tag square.
"""

from __future__ import annotations

import csv
import json
import math
import os
import pathlib

import numpy as np

__all__ = ["read_poses", "plot_poses", "camera_centers"]


def read_poses(path) -> list[dict]:
    """Reads a poses file (JSON lines as written by ``tagsight ar --poses``, or its CSV form) into a list of
    frame dicts ``{"frame", "time", "detections": [...]}``. Raises ValueError naming the file and line."""
    p = os.fspath(path)
    try:
        f = open(p, encoding="utf-8", newline="")
    except OSError as e:
        raise OSError(f"{p}: cannot read poses file ({e.strerror})") from None
    frames: list[dict] = []
    with f:
        if p.lower().endswith(".csv"):
            rows = csv.DictReader(f)
            by_frame: dict[int, dict] = {}
            for i, row in enumerate(rows, start=2):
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
                    fr["detections"].append({"id": int(row["id"]), "corners": corners, "pose": pose,
                                             "tracked": row.get("tracked") in ("1", "True", "true"),
                                             "state": row.get("state") or "detected"})
                except (KeyError, ValueError, TypeError) as e:
                    raise ValueError(f"{p}: line {i}: not a tagsight poses row ({e})") from None
            frames = [by_frame[k] for k in sorted(by_frame)]
        else:
            for i, line in enumerate(f, start=1):
                line = line.strip()
                if not line:
                    continue
                try:
                    d = json.loads(line)
                    if not isinstance(d, dict) or "frame" not in d or not isinstance(d.get("detections"), list):
                        raise ValueError('expected {"frame": N, "time": S, "detections": [...]}')
                except (json.JSONDecodeError, ValueError) as e:
                    raise ValueError(f"{p}: line {i}: not a tagsight poses line ({e})") from None
                frames.append(d)
    if not frames:
        raise ValueError(f"{p}: no frames in the poses file")
    return frames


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


def plot_poses(frames_or_path, out_path, tag_size: float = 1.0, title: str | None = None, dpi: int = 110) -> str:
    """Draws the trajectory / status / error figure of a poses file (or of the frame dicts
    :func:`read_poses` returns) and saves it to ``out_path`` (png, svg, pdf). Returns the path."""
    import matplotlib

    matplotlib.use("Agg", force=True)
    import matplotlib.pyplot as plt

    frames = read_poses(frames_or_path) if isinstance(frames_or_path, (str, os.PathLike)) else list(frames_or_path)
    if not frames:
        raise ValueError("nothing to plot: no frames")
    ids = sorted({d["id"] for fr in frames for d in fr["detections"]})
    fig = plt.figure(figsize=(11, 7.5))
    gs = fig.add_gridspec(3, 2, height_ratios=[3.2, 0.55, 1.3], hspace=0.45, wspace=0.12)
    ax3 = fig.add_subplot(gs[0, 0], projection="3d")
    axtop = fig.add_subplot(gs[0, 1])
    axs = fig.add_subplot(gs[1, :])
    axe = fig.add_subplot(gs[2, :], sharex=axs)
    s = float(tag_size)
    sq = np.array([[0, 0], [s, 0], [s, s], [0, s], [0, 0]], dtype=float)
    ax3.plot(sq[:, 0], sq[:, 1], np.zeros(5), color="k", lw=2)
    ax3.plot([0, s], [0, 0], [0, 0], color="r", lw=2)
    ax3.plot([0, 0], [0, s], [0, 0], color="g", lw=2)
    axtop.fill(sq[:, 0], sq[:, 1], color="0.85", ec="k")
    cmaps = ["viridis", "plasma", "cividis", "cool"]
    all_c = [sq[:, [0, 1]].tolist()]
    for k, tid in enumerate(ids):
        fidx, C = camera_centers(frames, tid)
        if len(C) == 0:
            continue
        cm = plt.get_cmap(cmaps[k % len(cmaps)])
        col = cm(np.linspace(0, 1, len(C)))
        ax3.plot(C[:, 0], C[:, 1], -C[:, 2], color=cm(0.5), lw=1, alpha=0.6)
        ax3.scatter(C[:, 0], C[:, 1], -C[:, 2], c=col, s=6, depthshade=False, label=f"tag {tid}")
        axtop.plot(C[:, 0], C[:, 1], color=cm(0.5), lw=1, alpha=0.6)
        axtop.scatter(C[:, 0], C[:, 1], c=col, s=6, label=f"tag {tid}")
        all_c.append(C[:, :2].tolist())
    # Equal scale on the 3-D axes (trajectory and tag visible together).
    pts = [np.asarray(c) for c in all_c]
    xy = np.vstack(pts)
    zs = [0.0]
    for tid in ids:
        _, C = camera_centers(frames, tid)
        if len(C):
            zs.extend((-C[:, 2]).tolist())
    lo = np.array([xy[:, 0].min(), xy[:, 1].min(), min(zs)])
    hi = np.array([xy[:, 0].max(), xy[:, 1].max(), max(zs)])
    mid, half = (lo + hi) / 2, max((hi - lo).max() / 2, s)
    ax3.set_xlim(mid[0] - half, mid[0] + half)
    ax3.set_ylim(mid[1] + half, mid[1] - half)  # y toward the tag's bottom: drawn away from the viewer
    ax3.set_zlim(max(0.0, mid[2] - half) if min(zs) >= 0 else mid[2] - half, mid[2] + half)
    ax3.set_xlabel("x (tag TL→TR)")
    ax3.set_ylabel("y (tag TL→BL)")
    ax3.set_zlabel("height above tag (−z)")
    ax3.set_title("camera centre C = −Rᵀt in the tag frame")
    if ax3.get_legend_handles_labels()[0]:
        ax3.legend(loc="upper left", fontsize=8)
    axtop.set_aspect("equal", adjustable="datalim")
    axtop.invert_yaxis()
    axtop.set_xlabel("x")
    axtop.set_ylabel("y")
    axtop.set_title("seen from above (tag in grey)")
    axtop.grid(alpha=0.3)

    # Status strip and reprojection error per frame.
    n = np.array([fr["frame"] for fr in frames])
    status = np.zeros(len(frames), dtype=int)  # 0 none, 1 detected, 2 bridged
    for i, fr in enumerate(frames):
        st = [d.get("state", "detected") for d in fr["detections"]]
        status[i] = 1 if "detected" in st else (2 if st else 0)
    colors = {0: "0.8", 1: "tab:green", 2: "tab:orange"}
    labels = {0: "no tag", 1: "detected", 2: "bridged (aligned)"}
    for v in (0, 1, 2):
        m = status == v
        if m.any():
            axs.bar(n[m], np.ones(m.sum()), width=1.0, color=colors[v], label=f"{labels[v]} ({m.sum()})", linewidth=0)
    axs.set_yticks([])
    axs.set_ylim(0, 1)
    axs.set_title("detection status per frame", fontsize=10)
    axs.legend(loc="upper right", fontsize=8, ncol=3, bbox_to_anchor=(1.0, 1.9))
    for k, tid in enumerate(ids):
        xs, es = [], []
        for fr in frames:
            for d in fr["detections"]:
                if d["id"] == tid and d.get("pose") and d["pose"].get("reprojection_error") is not None:
                    xs.append(fr["frame"])
                    es.append(d["pose"]["reprojection_error"])
                    break
        if xs:
            axe.plot(xs, es, ".-", ms=2, lw=0.8, label=f"tag {tid}")
    axe.set_xlabel("frame")
    axe.set_ylabel("reprojection error (px)")
    axe.grid(alpha=0.3)
    if axe.get_legend_handles_labels()[0]:
        axe.legend(loc="upper right", fontsize=8)
    with_pose = sum(1 for fr in frames if any(d.get("pose") for d in fr["detections"]))
    fig.suptitle((title or "tagsight poses") + f" — {len(frames)} frames, a pose in {with_pose} "
                 f"({100.0 * with_pose / len(frames):.1f}%)", fontsize=11)
    out_path = os.fspath(out_path)
    pathlib.Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    try:
        fig.savefig(out_path, dpi=dpi, bbox_inches="tight")
    except (ValueError, OSError) as e:
        raise ValueError(f"{out_path}: cannot save plot ({e})") from None
    finally:
        plt.close(fig)
    return out_path


def _cmd_plot(args) -> int:
    from .cli import CliError

    if not (math.isfinite(args.tag_size) and args.tag_size > 0):
        raise CliError(f"--tag-size must be a positive number, got {args.tag_size}")
    try:
        frames = read_poses(args.poses)
        out = plot_poses(frames, args.output, tag_size=args.tag_size,
                         title=f"tagsight plot {os.path.basename(args.poses)}")
    except (ValueError, OSError) as e:
        raise CliError(str(e).splitlines()[0]) from None
    print(f"tagsight plot: wrote {out}")
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("plot", help="plot the camera trajectory and detection status of a poses file",
                              description="Camera trajectory relative to the tag (C = -R^T t) and, per frame, "
                                          "detection status and reprojection error, from a poses file written "
                                          "by `tagsight ar --poses`.")
    p.add_argument("poses", metavar="POSES", help="poses file (.jsonl or .csv) from tagsight ar --poses")
    p.add_argument("-o", "--output", required=True, metavar="FILE.png", help="output image (png, svg, pdf)")
    p.add_argument("--tag-size", type=float, default=1.0, help="tag side in the poses' units (for the drawing)")
    p.set_defaults(func=_cmd_plot)
