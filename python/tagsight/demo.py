"""``tagsight demo`` (``make demo``): the whole AR pipeline on a sample the project makes itself.

1. Renders a few seconds of 1280x720 hand-held video with :mod:`tagsight.synth` (a camera moving over
   tag 15 printed on paper on a textured floor, with motion blur, blur and noise; exact ground truth
   kept) and a template image (:func:`tagsight.synth.make_template_image`).
2. Runs ``tagsight ar`` on it (template + a 60%-opaque cube, the synthetic camera's K, tracking on).
3. Writes ``out/demo.mp4``, ``out/demo_poses.jsonl``, ``out/demo_trajectory.png`` (plus the input
   ``out/demo_input.mp4``, ``out/demo_template.png``, ``out/demo_truth.jsonl``, ``out/demo_frame.png``),
   compares the poses with the ground truth and prints where everything is.

Everything is written under the output folder and nowhere else. The README's picture is refreshed only
when asked for: ``tagsight demo --docs-frame docs/demo_frame.png`` (``make docs-picture``) saves the same
640x360 frame there too.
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


def run_demo(out_dir="out", seconds: float = 4.0, seed: int = 7, docs_frame=None, verbose: bool = True,
             stop=None) -> dict:
    """Generates the demo input, runs the AR pipeline, writes the outputs under ``out_dir``; returns a
    summary dict. ``docs_frame``: a path where the 640x360 still is also saved (for the README), or None.
    ``stop``: polled between frames, as in :func:`tagsight.ar.run_ar`."""
    from .files import check_distinct, check_output
    from . import synth
    from .ar import run_ar
    from .geometry import default_camera, rotation_angle
    from .plot import read_poses
    from .progress import Progress
    from .video import open_sink, read_image, write_image

    def say(msg):
        if verbose:
            print(msg, file=sys.stderr, flush=True)

    out = pathlib.Path(check_output(out_dir, "output folder", folder=True))
    if docs_frame is not None:
        docs_frame = pathlib.Path(check_output(docs_frame, "--docs-frame"))
        if docs_frame.suffix.lower() != ".png":
            raise ValueError(f"--docs-frame {docs_frame}: must be a .png file")
        names = ("demo_input.mp4", "demo_template.png", "demo_truth.jsonl", "demo.mp4", "demo_poses.jsonl",
                 "demo_trajectory.png", "demo_frame.png")
        check_distinct([], [("--docs-frame", docs_frame)] + [(n, out / n) for n in names])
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
                if stop is not None and stop():
                    break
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
                     progress=None if verbose else False, stop=stop)  # the cube translucent over the template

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

        from .files import atomic_path

        # 640x360, 256 colours: small enough to commit.
        small = Image.fromarray(still[:, :, ::-1]).resize((640, 360), Image.LANCZOS).quantize(256)
        for dest in [frame_png] + ([docs_frame] if docs_frame is not None else []):
            with atomic_path(dest, "image") as tmp:
                small.save(tmp, format="PNG", optimize=True)
            wrote.append(dest)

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
        "interrupted": summary.get("interrupted"),
    }
    return res


def _cmd_demo(args) -> int:
    import signal

    from . import cli
    from .cli import CliError
    from .files import WriteError, describe_error

    try:
        with cli.graceful() as stop:
            r = run_demo(args.output, seconds=args.seconds, seed=args.seed, docs_frame=args.docs_frame, stop=stop)
    except WriteError as e:
        raise CliError(describe_error(e), code=cli.EXIT_FAILURE) from None
    except (ValueError, OSError) as e:
        raise CliError(describe_error(e)) from None
    if r.get("interrupted"):
        print(f"tagsight demo: interrupted by {signal.Signals(r['interrupted']).name} after {r['frames']} frames; "
              f"wrote {', '.join(r['outputs'])}", file=sys.stderr)
        return cli.exit_code_for(r["interrupted"])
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
    from .cli import EXIT_CODES_HELP, number

    p = subparsers.add_parser("demo", help="render a synthetic hand-held video and run tagsight ar on it",
                              description="Renders a few seconds of 1280x720 hand-held video over a course tag "
                                          "(tagsight.synth), runs the AR pipeline (template + cube) and writes "
                                          "OUT/demo.mp4, OUT/demo_poses.jsonl and OUT/demo_trajectory.png. "
                                          "Nothing is written outside OUT unless --docs-frame is given.",
                              epilog=EXIT_CODES_HELP)
    p.add_argument("-o", "--output", default="out", metavar="OUT", help="output folder (default out/)")
    p.add_argument("--seconds", type=number(0, 60, lo_open=True), default=4.0,
                   help="length of the generated video, (0, 60] s (default 4 s)")
    p.add_argument("--seed", type=number(0, 2**32 - 1, integer=True), default=7,
                   help="random seed of the camera path and noise")
    p.add_argument("--docs-frame", metavar="FILE.png", default=None,
                   help="also save the 640x360 still there (the README picture: make docs-picture)")
    p.set_defaults(func=_cmd_demo)
