"""``tagsight demo`` (``make demo``): the whole AR pipeline on a sample the project makes itself.

1. Renders a few seconds of 1280x720 hand-held video with :mod:`tagsight.synth` (a camera moving over
   tag 15 printed on paper on a textured floor, with motion blur, blur and noise; exact ground truth
   kept) and a template image (:func:`tagsight.synth.make_template_image`).
2. Runs ``tagsight ar`` on it (template + a 60%-opaque cube, the synthetic camera's K, tracking on).
3. Writes ``out/demo.mp4``, ``out/demo_poses.jsonl``, ``out/demo_trajectory.png`` (plus the input
   ``out/demo_input.mp4``, ``out/demo_template.png``, ``out/demo_truth.jsonl``, ``out/demo_frame.png``),
   compares the poses with the ground truth and prints where everything is.
   When run from the project root (a ``docs/`` folder is there) it also saves the README's frame,
   ``docs/demo_frame.png`` (640x360).
"""

from __future__ import annotations

import json
import math
import os
import pathlib
import sys
import time

import numpy as np

__all__ = ["run_demo"]


def run_demo(out_dir="out", seconds: float = 4.0, seed: int = 7, docs_frame: bool | None = None,
             verbose: bool = True) -> dict:
    """Generates the demo input, runs the AR pipeline, writes the outputs; returns a summary dict."""
    from . import synth
    from .ar import run_ar
    from .geometry import default_camera, rotation_angle
    from .plot import read_poses
    from .progress import Progress
    from .video import open_sink, read_image, write_image

    def say(msg):
        if verbose:
            print(msg, file=sys.stderr, flush=True)

    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    fps = 30.0
    n = max(2, int(round(seconds * fps)))
    w, h = 1280, 720
    K = default_camera(w, h)
    inp = out / "demo_input.mp4"
    tpl_path = out / "demo_template.png"
    truth_path = out / "demo_truth.jsonl"
    write_image(tpl_path, synth.make_template_image(512))

    say(f"tagsight demo: rendering {n} frames of {w}x{h} hand-held video (tagsight.synth, seed {seed}) ...")
    truths = []
    t0 = time.perf_counter()
    bar = Progress(n, desc="render", enabled=None if verbose else False)
    try:
        with open_sink(inp, fps=fps, crf=16) as sink, open(truth_path, "w") as tf:
            for frame, truth in synth.handheld_sequence(n, w, h, fps=fps, seed=seed, K=K):
                sink.write(frame)
                tags = [{"id": int(t["id"]), "corners": np.asarray(t["corners"]).tolist(),
                         "R": np.asarray(t["R"]).tolist(), "t": np.asarray(t["t"]).tolist()}
                        for t in truth["tags"]]
                rec = {"frame": truth["frame"], "time": truth["time"], "tags": tags}
                truths.append(rec)
                tf.write(json.dumps(rec) + "\n")
                bar.update()
    finally:
        bar.close()
    t_render = time.perf_counter() - t0

    say("tagsight demo: running tagsight ar (template + cube, tracking on) ...")
    video_out = out / "demo.mp4"
    poses_out = out / "demo_poses.jsonl"
    plot_out = out / "demo_trajectory.png"
    summary = run_ar(inp, video_out, template=read_image(tpl_path), cube=True, camera=K, tag_size=1.0,
                     poses_path=poses_out, plot_path=plot_out, track=True,
                     progress=None if verbose else False, cube_alpha=0.6)

    # Compare with the ground truth.
    frames = read_poses(poses_out)
    corner_err, rot_err, trans_err, with_pose = [], [], [], 0
    for fr, tr in zip(frames, truths):
        truth = {t["id"]: t for t in tr["tags"]}
        for d in fr["detections"]:
            gt = truth.get(d["id"])
            if gt is None:
                continue
            corner_err.append(float(np.abs(np.asarray(d["corners"]) - np.asarray(gt["corners"])).max()))
            if d.get("pose"):
                rot_err.append(math.degrees(rotation_angle(d["pose"]["R"], gt["R"])))
                trans_err.append(float(np.linalg.norm(np.asarray(d["pose"]["t"]) - np.asarray(gt["t"]))))
        with_pose += any(d.get("pose") for d in fr["detections"])

    # One frame for the README (three quarters in: an oblique view), drawn, downscaled.
    from .video import open_source

    mid = (3 * n) // 4
    still = None
    for fr in open_source(video_out):
        if fr.index == mid:
            still = fr.image
            break
    frame_png = out / "demo_frame.png"
    wrote = []
    if still is not None:
        from PIL import Image

        # 640x360, 256 colours: small enough to commit.
        small = Image.fromarray(still[:, :, ::-1]).resize((640, 360), Image.LANCZOS).quantize(256)
        small.save(frame_png, optimize=True)
        wrote.append(frame_png)
        if docs_frame is None:
            docs_frame = pathlib.Path("docs").is_dir()
        if docs_frame:
            small.save(pathlib.Path("docs") / "demo_frame.png", optimize=True)
            wrote.append(pathlib.Path("docs") / "demo_frame.png")

    res = {
        "frames": summary["frames"],
        "frames_with_pose": with_pose,
        "bridged": summary["bridged"],
        "render_seconds": t_render,
        "ar_fps": summary["fps"],
        "corner_error_px_median": float(np.median(corner_err)) if corner_err else None,
        "corner_error_px_p95": float(np.percentile(corner_err, 95)) if corner_err else None,
        "rotation_error_deg_median": float(np.median(rot_err)) if rot_err else None,
        "translation_error_median": float(np.median(trans_err)) if trans_err else None,
        "outputs": [str(video_out), str(poses_out), str(plot_out)],
        "extra": [str(inp), str(tpl_path), str(truth_path), *map(str, wrote)],
    }
    return res


def _cmd_demo(args) -> int:
    from .cli import CliError

    if not (0 < args.seconds <= 60):
        raise CliError(f"--seconds must be in (0, 60], got {args.seconds}")
    try:
        r = run_demo(args.output, seconds=args.seconds, seed=args.seed,
                     docs_frame=False if args.no_docs_frame else None)
    except (ValueError, OSError) as e:
        raise CliError(str(e).splitlines()[0]) from None
    ce = r["corner_error_px_median"]
    re_ = r["rotation_error_deg_median"]
    print(f"tagsight demo: {r['frames']} frames, a pose in {r['frames_with_pose']} "
          f"({100.0 * r['frames_with_pose'] / r['frames']:.0f}%), {r['bridged']} bridged by tracking; "
          f"ar ran at {r['ar_fps']:.1f} fps")
    if ce is not None:
        line = f"  vs ground truth: corner error median {ce:.2f} px (95th pct {r['corner_error_px_p95']:.2f} px)"
        if re_ is not None:
            line += (f", rotation error median {re_:.2f} deg, translation error median "
                     f"{r['translation_error_median']:.3f} tag sides")
        print(line)
    print("  result video:     " + r["outputs"][0])
    print("  poses (JSONL):    " + r["outputs"][1])
    print("  trajectory plot:  " + r["outputs"][2])
    print("  also:             " + ", ".join(r["extra"]))
    return 0


def register_cli(subparsers) -> None:
    p = subparsers.add_parser("demo", help="render a synthetic hand-held video and run tagsight ar on it",
                              description="Renders a few seconds of 1280x720 hand-held video over a course tag "
                                          "(tagsight.synth), runs the AR pipeline (template + cube) and writes "
                                          "OUT/demo.mp4, OUT/demo_poses.jsonl and OUT/demo_trajectory.png.")
    p.add_argument("-o", "--output", default="out", metavar="OUT", help="output folder (default out/)")
    p.add_argument("--seconds", type=float, default=4.0, help="length of the generated video (default 4 s)")
    p.add_argument("--seed", type=int, default=7, help="random seed of the camera path and noise")
    p.add_argument("--no-docs-frame", action="store_true", help="do not write docs/demo_frame.png")
    p.set_defaults(func=_cmd_demo)
