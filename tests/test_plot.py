"""`tagsight plot` and tagsight.plot (issue 11): the tag drawn at the recorded tag size, units on every
axis, a colour bar of time, legends that overlap nothing, gaps shown as gaps, odd poses files refused on
one line."""

import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import tagsight
from tagsight import synth, video
from tagsight.plot import camera_centers, plot_poses, poses_figure, read_poses

W, H = 320, 240


def _run(*args):
    return subprocess.run([sys.executable, "-m", "tagsight", *map(str, args)], capture_output=True, text=True,
                          timeout=120)


def _frames(tag_size=1.0, n=40, gaps=((10, 14), (25, 26))):
    """Frames of a camera circling above tag 7 (poses in units of the tag side x tag_size), with frames
    without any pose in ``gaps`` (half-open ranges) and a reprojection error per frame."""
    K = tagsight.default_camera(W, H)
    out = []
    for i in range(n):
        fr = {"frame": i, "time": round(i / 29.97, 6), "detections": []}
        if not any(a <= i < b for a, b in gaps):
            a = 0.4 * math.sin(i / 7)
            R = tagsight.rodrigues([0.5 + 0.1 * a, a, 0.05])
            t = np.array([-0.5, -0.5, 6.0 + a]) * tag_size
            fr["detections"].append({"id": 7, "corners": [[0, 0], [1, 0], [1, 1], [0, 1]], "state": "detected",
                                     "tracked": False, "pose": {"R": np.asarray(R).tolist(), "t": t.tolist(),
                                                                "rvec": [0, 0, 0],
                                                                "reprojection_error": 0.2 + 0.01 * i}})
        out.append(fr)
    return K, out


def _write(path, frames, header=None):
    with open(path, "w") as f:
        if header is not None:
            f.write(json.dumps({"header": header}) + "\n")
        for fr in frames:
            f.write(json.dumps(fr) + "\n")
    return path


def _header(K, tag_size):
    from tagsight.ar import poses_header

    return poses_header(K, None, tag_size, "in.mp4", 30.0, W, H, False)


def test_tag_is_drawn_at_the_tag_size_of_the_header(tmp_path):
    K, frames = _frames(tag_size=0.2)
    p = _write(tmp_path / "p.jsonl", frames, _header(K, 0.2))
    header, back = read_poses(p, with_header=True)
    assert header["tag_size"] == 0.2 and len(back) == len(frames)
    fig = poses_figure(p)
    top = fig.tagsight_axes["top"]
    (tag,) = top.patches  # the grey square of the tag
    xy = tag.get_xy()
    assert np.allclose(xy.min(0), [0, 0]) and np.allclose(xy.max(0), [0.2, 0.2])
    # The camera centres are in the same unit: 0.2 x those of the same poses at tag size 1.
    _, C1 = camera_centers(_frames(1.0)[1])
    _, C02 = camera_centers(frames)
    assert np.allclose(C02, 0.2 * C1)
    notes = " ".join(t.get_text() for t in fig.texts)
    assert "0.2" in notes
    # An explicit tag size wins over the header; files without a header draw the tag at 1.
    fig = poses_figure(p, tag_size=0.5)
    assert np.allclose(fig.tagsight_axes["top"].patches[0].get_xy().max(0), [0.5, 0.5])
    q = _write(tmp_path / "q.jsonl", frames)
    assert np.allclose(poses_figure(q).tagsight_axes["top"].patches[0].get_xy().max(0), [1, 1])


def test_every_axis_has_its_unit_and_time_has_a_colour_bar():
    K, frames = _frames(tag_size=0.2)
    fig = poses_figure(frames, tag_size=0.2)
    ax = fig.tagsight_axes
    for a in (ax["3d"], ax["top"]):
        for label in (a.get_xlabel(), a.get_ylabel()):
            assert "unit" in label or "tag side" in label, label
    assert "unit" in ax["3d"].get_zlabel() or "tag side" in ax["3d"].get_zlabel()
    assert "(px)" in ax["error"].get_ylabel()
    assert ax["error"].get_xlabel() == "frame"
    cb = ax["colorbar"]
    assert cb.get_ylabel() == "time (s)"
    ticks = cb.get_yticks()
    assert ticks.min() == pytest.approx(0.0) and ticks.max() == pytest.approx(39 / 29.97, abs=1e-6)
    # Their labels are distinct and do not overlap (the end's time is not printed twice).
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    labels = [t for t in cb.get_yticklabels() if t.get_text()]
    assert len({t.get_text() for t in labels}) == len(labels) == len(ticks)
    boxes = sorted((t.get_window_extent(canvas.get_renderer()) for t in labels), key=lambda b: b.y0)
    assert all(a.y1 <= b.y0 for a, b in zip(boxes, boxes[1:]))
    # Start and end are marked on the trajectory.
    texts = [t.get_text() for t in ax["top"].texts]
    assert "start" in texts and "end" in texts
    # At tag size 1 the unit is the tag side.
    fig = poses_figure(frames)
    assert "tag side" in fig.tagsight_axes["top"].get_xlabel()


def test_legends_overlap_no_other_panel():
    from matplotlib.backends.backend_agg import FigureCanvasAgg

    _, frames = _frames()
    # A second tag, so the 3-D view has a legend too.
    for fr in frames[::3]:
        if fr["detections"]:
            d = json.loads(json.dumps(fr["detections"][0]))
            d["id"] = 9
            d["state"] = "bridged"
            fr["detections"].append(d)
    fig = poses_figure(frames)
    canvas = FigureCanvasAgg(fig)
    canvas.draw()
    r = canvas.get_renderer()
    ax = fig.tagsight_axes
    legends = [(name, a.get_legend()) for name, a in ax.items() if a.get_legend() is not None]
    # The status counts and, with two tags, which tag is which.
    assert {n for n, _ in legends} == {"status", "error"}
    fb = fig.bbox
    for name, leg in legends:
        box = leg.get_window_extent(r)
        for other, a in ax.items():
            # No panel is covered (its own data area included), nor another panel's labels and titles.
            assert not box.overlaps(a.get_window_extent(r)), (name, other)
            if other != name:
                assert not box.overlaps(a.get_tightbbox(r)), (name, other, box, a.get_tightbbox(r))
        assert not box.overlaps(ax[name].title.get_window_extent(r))
        assert box.x0 >= fb.x0 and box.x1 <= fb.x1 and box.y0 >= fb.y0 and box.y1 <= fb.y1
    texts = [t.get_text() for t in ax["error"].get_legend().get_texts()]
    assert texts == ["tag 7", "tag 9"]


def test_gaps_are_shown_as_gaps():
    _, frames = _frames(gaps=((10, 14), (25, 26)))
    ax = poses_figure(frames).tagsight_axes
    (line,) = ax["error"].get_lines()
    x = np.asarray(line.get_xdata(), dtype=float)
    y = np.asarray(line.get_ydata(), dtype=float)
    # One break per gap, at the gap, and no segment drawn across it.
    breaks = np.flatnonzero(np.isnan(y))
    assert len(breaks) == 2
    assert x[breaks[0] - 1] == 9 and x[breaks[0] + 1] == 14
    assert x[breaks[1] - 1] == 24 and x[breaks[1] + 1] == 26
    ok = ~np.isnan(x)
    assert np.all(np.diff(x[ok][:breaks[0]]) == 1)
    # The trajectory lines break there too.
    traj = [ln for ln in ax["top"].get_lines() if len(ln.get_xdata()) > 5]
    assert traj and all(np.isnan(np.asarray(ln.get_xdata(), dtype=float)).sum() == 2 for ln in traj)


def test_frames_without_detections_plot_and_broken_ones_are_one_line(tmp_path):
    _, frames = _frames()
    for fr in frames[:5]:
        fr["detections"] = []
    p = _write(tmp_path / "p.jsonl", frames)
    r = _run("plot", p, "-o", tmp_path / "p.png")
    assert r.returncode == 0, r.stderr
    assert (tmp_path / "p.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Not a single pose: still a plot (saying so).
    _write(tmp_path / "none.jsonl", [{"frame": i, "time": i / 30, "detections": []} for i in range(3)])
    assert _run("plot", tmp_path / "none.jsonl", "-o", tmp_path / "none.png").returncode == 0
    # A detection that is an empty object (it used to be a KeyError traceback), bad poses, no frames.
    for k, bad in enumerate(['{"frame": 0, "time": 0, "detections": [{}]}',
                             '{"frame": 0, "time": 0, "detections": [{"id": 1, "corners": [[0,0],[1,0],[1,1],[0,1]],'
                             ' "pose": {"R": [[1,0,0]], "t": [0,0,1]}}]}',
                             '{"frame": 0, "time": 0}',
                             '{"frame": 0, "time": "x", "detections": []}',
                             '[' * 100000 + ']' * 100000,
                             ''], start=1):
        q = tmp_path / f"bad{k}.jsonl"
        q.write_text(bad + "\n")
        r = _run("plot", q, "-o", tmp_path / f"bad{k}.png")
        assert r.returncode == 2 and "Traceback" not in r.stderr, r.stderr
        (line,) = r.stderr.strip().splitlines()
        assert line.startswith("tagsight: error: ") and q.name in line, line
        assert not (tmp_path / f"bad{k}.png").exists()


def test_a_failed_plot_keeps_the_old_file(tmp_path):
    _, frames = _frames()
    out = tmp_path / "p.png"
    out.write_bytes(b"old plot")
    with pytest.raises(ValueError):
        plot_poses([{"frame": 0, "time": 0, "detections": [{"id": "x"}]}], out)
    assert out.read_bytes() == b"old plot"
    plot_poses(frames, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert sorted(os.listdir(tmp_path)) == ["p.png"]  # no temporary file left


def test_ar_records_the_tag_size_and_plot_uses_it(tmp_path):
    seq = list(synth.handheld_sequence(6, W, H, seed=2))
    inp = tmp_path / "in.mp4"
    with video.open_sink(inp, fps=30, crf=18, fragmented=False) as s:
        for f, _ in seq:
            s.write(f)
    K = np.asarray(seq[0][1]["K"])
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": K.tolist()}))
    poses = tmp_path / "p.jsonl"
    r = _run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", cam, "--tag-size", "0.2", "--poses", poses, "-q")
    assert r.returncode == 0, r.stderr
    header, frames = read_poses(poses, with_header=True)
    assert header["tag_size"] == 0.2 and np.allclose(header["K"], K)
    _, C = camera_centers(frames)
    # The truth is in tag sides: the camera centres are 0.2 x the true ones.
    true_C = [-np.asarray(tr["tags"][0]["R"]).T @ np.asarray(tr["tags"][0]["t"]) for _, tr in seq]
    assert np.allclose(C, 0.2 * np.asarray(true_C)[: len(C)], atol=0.02)
    fig = poses_figure(poses)
    assert np.allclose(fig.tagsight_axes["top"].patches[0].get_xy().max(0), [0.2, 0.2])
    r = _run("plot", poses, "-o", tmp_path / "t.png")
    assert r.returncode == 0 and "warning" not in r.stderr, r.stderr
    # --tag-size different from the file's: drawn as asked, with a warning.
    r = _run("plot", poses, "-o", tmp_path / "t2.png", "--tag-size", "1")
    assert r.returncode == 0 and "overrides" in r.stderr
