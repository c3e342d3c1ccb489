"""The AR pipeline and the `tagsight ar` / `tagsight plot` commands, on synthetic video with ground truth."""

import csv
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

import tagsight
from tagsight import synth, video
from tagsight.ar import ARPipeline, PosesWriter

W, H = 320, 240
N = 16


def _angle(A, B):
    return math.degrees(math.acos(np.clip((np.trace(np.asarray(A).T @ np.asarray(B)) - 1) / 2, -1, 1)))


@pytest.fixture(scope="module")
def seq():
    return list(synth.handheld_sequence(N, W, H, seed=3))


@pytest.fixture(scope="module")
def clip(tmp_path_factory, seq):
    """The sequence as an mp4 (near-lossless), plus K as a camera file."""
    d = tmp_path_factory.mktemp("clip")
    p = d / "in.mp4"
    with video.open_sink(p, fps=30, crf=10, fragmented=False) as s:
        for f, _ in seq:
            s.write(f)
    cam = d / "cam.json"
    cam.write_text(json.dumps({"K": np.asarray(seq[0][1]["K"]).tolist()}))
    return p, cam


def _occlude(frame, corners):
    """A grey bar over the middle 60% of the tag's width: the detector loses it, even near the track's
    prediction (the top and bottom sides are less than half seen; a bar a cell wide, which leaves every
    side half seen, is found there: `quad::fit_near`), the aligner does not."""
    img = frame.copy()
    c = np.asarray(corners)
    x0, y0 = c.min(0).astype(int)
    x1, y1 = c.max(0).astype(int)
    xm, hw = (x0 + x1) // 2, int(0.3 * (x1 - x0))
    img[y0 - 3:y1 + 3, xm - hw:xm + hw] = 128
    return img


def test_pipeline_follows_the_ground_truth(seq):
    K = seq[0][1]["K"]
    tpl = synth.make_template_image(64)
    pipe = ARPipeline(camera=K, template=tpl, cube=True)
    for i, (frame, truth) in enumerate(seq):
        gt = truth["tags"][0]
        out, recs = pipe.process(frame, truth["time"])
        assert len(recs) == 1 and recs[0]["id"] == 15
        r = recs[0]
        assert np.abs(np.asarray(r["corners"]) - gt["corners"]).max() < 1.0
        assert r["pose"] is not None and r["pose"]["reprojection_error"] < 1.0
        assert _angle(r["pose"]["R"], gt["R"]) < 3.0
        assert np.linalg.norm(np.asarray(r["pose"]["t"]) - gt["t"]) < 0.1 * np.linalg.norm(gt["t"])
        assert r["state"] == "detected" and r["tracked"] == (i > 0)
        # Drawn: the tag's centre changed; the frame border (far from tag and cube) did not.
        cx, cy = np.asarray(gt["corners"]).mean(0).round().astype(int)
        assert np.abs(out[cy, cx].astype(int) - frame[cy, cx].astype(int)).max() > 0
        assert np.array_equal(out[:3], frame[:3])
        assert out.shape == frame.shape and out is not frame
    assert pipe.stats["crop_hits"] > 0  # later frames were found in the crop around the prediction


def test_frame_without_tag_passes_through(seq):
    pipe = ARPipeline(camera=seq[0][1]["K"])
    blank = np.full((H, W, 3), 120, np.uint8)
    out, recs = pipe.process(blank, 0.0)
    assert recs == [] and out is blank


def test_a_bar_across_the_tag_is_read_near_the_track(seq):
    """A grey bar a cell wide across the tag cuts its border into two brackets: the detector alone loses
    it, but near the track's prediction the edges of the predicted sides find it (`quad::fit_near`, every
    side more than half seen): detected (flagged occluded), not bridged, corners within 1 px of the truth."""
    K = seq[0][1]["K"]
    pipe = ARPipeline(camera=K, cube=True)
    for i, (frame, truth) in enumerate(seq[:8]):
        gt = np.asarray(truth["tags"][0]["corners"])
        img = frame
        if i in (5, 6):
            img = frame.copy()
            (x0, y0), (x1, y1) = gt.min(0).astype(int), gt.max(0).astype(int)
            img[y0 - 3:y1 + 3, (x0 + x1) // 2 - 4:(x0 + x1) // 2 + 4] = 128
            assert tagsight.detect(img) == []
            # Near the tag (here its true corners, 20 px off), the seeded fit finds it, the bar's stretches hidden.
            near = tagsight.Detector().detect_near(img, gt + [12.0, -16.0], expect_id=15)
            assert len(near) == 1 and near[0].occluded and np.abs(near[0].corners - gt).max() < 1.0, near
        _, recs = pipe.process(img, truth["time"])
        assert len(recs) == 1 and recs[0]["state"] == "detected" and recs[0]["id"] == 15, (i, recs)
        assert np.abs(np.asarray(recs[0]["corners"]) - gt).max() < 1.0


def test_the_track_reads_no_tag_into_a_border_without_one(seq):
    """The seeded fit near a track's prediction finds quads, not tags: the same bar a cell wide across the
    tag, but its orientation cells painted white (a black frame around blank paper, no tag's pattern), is
    not reported, neither certain nor as the track's ID, while the bar alone is (the test above)."""
    vd = tagsight.VideoDetector(tagsight.Detector())
    for i, (frame, truth) in enumerate(seq[:8]):
        gt = np.asarray(truth["tags"][0]["corners"])
        img = frame
        if i >= 5:
            img = frame.copy()
            h = tagsight.square_homography(gt)
            # Pixels inside the tag's inner 4x4 cells (tag units 0.25-0.75) take the paper's white there.
            (x0, y0), (x1, y1) = gt.min(0).astype(int), gt.max(0).astype(int)
            ys, xs = np.mgrid[y0:y1 + 1, x0:x1 + 1]
            uv = np.linalg.solve(h, np.stack([xs.ravel(), ys.ravel(), np.ones(xs.size)]))
            u, v = uv[0] / uv[2], uv[1] / uv[2]
            inner = (u > 0.25) & (u < 0.75) & (v > 0.25) & (v < 0.75)
            centre = np.round(tagsight.apply_homography(h, np.array([[0.5, 0.5]]))[0]).astype(int)
            img[ys.ravel()[inner], xs.ravel()[inner]] = img[centre[1], centre[0]]
            img[y0 - 3:y1 + 3, (x0 + x1) // 2 - 4:(x0 + x1) // 2 + 4] = 128
        dets = vd.detect(img)
        if i < 5:
            assert len(dets) == 1 and dets[0].id == 15 and dets[0].id_certain, (i, dets)
        else:
            assert dets == [], (i, dets)


def test_detection_dropout_is_bridged(seq):
    K = seq[0][1]["K"]
    pipe = ARPipeline(camera=K, cube=True)
    for i, (frame, truth) in enumerate(seq[:8]):
        gt = truth["tags"][0]["corners"]
        img = _occlude(frame, gt) if i in (5, 6) else frame
        if i in (5, 6):
            assert tagsight.detect(img) == []  # the detector really loses it
        out, recs = pipe.process(img, truth["time"])
        assert len(recs) == 1
        assert recs[0]["state"] == ("bridged" if i in (5, 6) else "detected")
        assert np.abs(np.asarray(recs[0]["corners"]) - gt).max() < 1.0
    # Without tracking the same frames have no tag.
    raw = ARPipeline(camera=K, track=False)
    for i, (frame, truth) in enumerate(seq[:7]):
        img = _occlude(frame, truth["tags"][0]["corners"]) if i in (5, 6) else frame
        _, recs = raw.process(img, truth["time"])
        assert len(recs) == (0 if i in (5, 6) else 1)
        assert all(not r["tracked"] for r in recs)


def test_bridging_stops_after_max_bridge(seq):
    pipe = ARPipeline(camera=seq[0][1]["K"], max_bridge=1, cube=False)
    states = []
    for i, (frame, truth) in enumerate(seq[:8]):
        img = _occlude(frame, truth["tags"][0]["corners"]) if i >= 4 else frame
        _, recs = pipe.process(img, truth["time"])
        states.append(recs[0]["state"] if recs else None)
    assert states[:4] == ["detected"] * 4
    assert states[4] == "bridged" and states[5:] == [None, None, None]


def test_pipeline_rejects_bad_arguments():
    with pytest.raises(ValueError):
        ARPipeline(tag_size=0)
    with pytest.raises(ValueError):
        ARPipeline(template=np.zeros((4, 4), np.float32))
    with pytest.raises(ValueError):
        ARPipeline(camera=[[1, 2], [3, 4]])
    with pytest.raises(ValueError):
        ARPipeline().process(np.zeros((10, 10), np.float64))


def test_poses_writer_csv_and_jsonl(tmp_path, seq):
    pipe = ARPipeline(camera=seq[0][1]["K"], cube=False)
    recs = [pipe.process(f, tr["time"])[1] for f, tr in seq[:3]]
    for name in ("p.jsonl", "p.csv"):
        with PosesWriter(tmp_path / name) as w:
            for i, r in enumerate(recs):
                w.write(i, i / 30, r)
            w.write(3, 0.1, [])
    lines = (tmp_path / "p.jsonl").read_text().splitlines()
    assert len(lines) == 4
    d = json.loads(lines[1])
    assert d["frame"] == 1 and d["time"] == pytest.approx(1 / 30, abs=1e-6)
    (det,) = d["detections"]
    assert set(det) >= {"id", "corners", "pose", "tracked"}
    assert set(det["pose"]) == {"R", "t", "rvec", "reprojection_error", "ambiguous"}  # detected: sigma known
    assert json.loads(lines[3])["detections"] == []
    rows = list(csv.DictReader(open(tmp_path / "p.csv")))
    assert len(rows) == 4 and rows[3]["id"] == ""
    assert float(rows[1]["x0"]) == pytest.approx(det["corners"][0][0])
    assert float(rows[1]["tz"]) == pytest.approx(det["pose"]["t"][2])
    # Both forms read back the same.
    from tagsight.plot import read_poses

    a, b = read_poses(tmp_path / "p.jsonl"), read_poses(tmp_path / "p.csv")
    assert [len(f["detections"]) for f in a] == [len(f["detections"]) for f in b] == [1, 1, 1, 0]
    assert np.allclose(a[2]["detections"][0]["pose"]["R"], b[2]["detections"][0]["pose"]["R"])


# ------------------------------------------------------------------------------------------------- CLI


def _run(*args, cwd=None):
    env = dict(os.environ, PYTHONWARNINGS="default")
    return subprocess.run([sys.executable, "-m", "tagsight", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=120)


def _one_line_error(r):
    assert r.returncode != 0
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("tagsight: error: ") and "Traceback" not in r.stderr
    return lines[0]


def test_cli_ar_video_with_poses_and_plot(tmp_path, clip, seq):
    inp, cam = clip
    out = tmp_path / "out.mp4"
    poses = tmp_path / "poses.jsonl"
    plot = tmp_path / "traj.png"
    tpl = tmp_path / "tpl.png"
    video.write_image(tpl, synth.make_template_image(64))
    r = _run("ar", inp, "-o", out, "--template", tpl, "--cube", "--camera", cam, "--poses", poses,
             "--plot", plot)
    assert r.returncode == 0, r.stderr
    src = video.open_source(out)
    assert (src.width, src.height) == (W, H) and src.fps == pytest.approx(30)
    assert len(list(src)) == N
    header, *lines = [json.loads(x) for x in poses.read_text().splitlines()]
    # The header record says what the poses mean: the camera, the tag size, the input.
    h = header["header"]
    assert np.allclose(h["K"], seq[0][1]["K"]) and h["tag_size"] == 1.0 and h["dist"] is None
    assert h["input"] == str(inp) and h["fps"] == pytest.approx(30) and (h["width"], h["height"]) == (W, H)
    assert h["camera_guessed"] is False and h["tagsight"] == tagsight.__version__
    assert [d["frame"] for d in lines] == list(range(N))
    for d, (_, truth) in zip(lines, seq):
        (det,) = d["detections"]
        assert det["id"] == 15 and isinstance(det["tracked"], bool)
        assert np.abs(np.asarray(det["corners"]) - truth["tags"][0]["corners"]).max() < 1.5
        assert _angle(det["pose"]["R"], truth["tags"][0]["R"]) < 3.0
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # The poses file plots on its own too.
    r = _run("plot", poses, "-o", tmp_path / "p2.png")
    assert r.returncode == 0, r.stderr and (tmp_path / "p2.png").exists()


def test_cli_ar_csv_and_guessed_camera_warns(tmp_path, clip):
    inp, _ = clip
    r = _run("ar", inp, "-o", tmp_path / "o.mp4", "--cube", "--poses", tmp_path / "p.csv", "--no-track")
    assert r.returncode == 0, r.stderr
    assert "guessing K" in r.stderr
    with open(tmp_path / "p.csv") as f:
        first = f.readline()
        rows = list(csv.DictReader(f))
    assert first.startswith("# ") and json.loads(first[2:])["header"]["camera_guessed"] is True
    assert len(rows) == N and all(row["tracked"] == "0" for row in rows)


def test_cli_image_and_folder_inputs(tmp_path, seq):
    img = tmp_path / "one.png"
    video.write_image(img, seq[0][0])
    r = _run("ar", img, "-o", tmp_path / "one_out.png", "--cube", "--camera", "288,288,159.5,119.5")
    assert r.returncode == 0, r.stderr
    o = video.read_image(tmp_path / "one_out.png")
    assert o.shape == (H, W, 3) and not np.array_equal(o, seq[0][0])
    frames = tmp_path / "frames"
    frames.mkdir()
    for i in range(3):
        video.write_image(frames / f"{i:03d}.png", seq[i][0])
    video.write_image(frames / "003.png", np.full((H, W, 3), 90, np.uint8))  # no tag: passes unchanged
    r = _run("ar", frames, "-o", tmp_path / "f.mp4", "--fps", "10")
    assert r.returncode == 0, r.stderr
    src = video.open_source(tmp_path / "f.mp4")
    assert src.fps == pytest.approx(10) and len(list(src)) == 4


def test_cli_truncated_input_leaves_valid_output(tmp_path, clip):
    inp, cam = clip
    data = inp.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    out = tmp_path / "o.mp4"
    r = _run("ar", cut, "-o", out, "--cube", "--camera", cam, "--poses", tmp_path / "p.jsonl")
    assert r.returncode == 0, r.stderr
    warns = [x for x in r.stderr.splitlines() if x.startswith("tagsight: warning:")]
    assert len(warns) == 1 and "truncated" in warns[0]
    n = len(list(video.open_source(out)))
    assert 0 < n < N
    assert len((tmp_path / "p.jsonl").read_text().splitlines()) == n + 1  # + the header


def test_cli_errors_are_one_line(tmp_path, clip):
    inp, _ = clip
    o = tmp_path / "o.mp4"
    assert "nope.mp4" in _one_line_error(_run("ar", tmp_path / "nope.mp4", "-o", o))
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00not a video" * 50)
    assert "junk.mp4" in _one_line_error(_run("ar", junk, "-o", o))
    badimg = tmp_path / "bad.png"
    badimg.write_bytes(b"nope")
    assert "template" in _one_line_error(_run("ar", inp, "-o", o, "--template", badimg))
    assert "template" in _one_line_error(_run("ar", inp, "-o", o, "--template", tmp_path / "missing.png"))
    badcam = tmp_path / "cam.json"
    badcam.write_text("{not json")
    assert "camera" in _one_line_error(_run("ar", inp, "-o", o, "--camera", badcam))
    badcam.write_text(json.dumps({"K": [[1, 2], [3, 4]]}))
    assert "camera" in _one_line_error(_run("ar", inp, "-o", o, "--camera", badcam))
    assert "camera" in _one_line_error(_run("ar", inp, "-o", o, "--camera", "1,2,x"))
    assert "missing.json" in _one_line_error(_run("ar", inp, "-o", o, "--camera", tmp_path / "missing.json"))
    assert ".docx" in _one_line_error(_run("ar", inp, "-o", tmp_path / "o.docx"))
    assert "tag-size" in _one_line_error(_run("ar", inp, "-o", o, "--tag-size", "-1"))
    notposes = tmp_path / "x.jsonl"
    notposes.write_text("hello\n")
    assert "x.jsonl" in _one_line_error(_run("plot", notposes, "-o", tmp_path / "p.png"))
    assert "nothere" in _one_line_error(_run("plot", tmp_path / "nothere.jsonl", "-o", tmp_path / "p.png"))


def test_progress_bar_draws_only_on_a_terminal():
    import io

    from tagsight.progress import Progress

    s = io.StringIO()
    with Progress(10, desc="x", stream=s, enabled=True) as bar:
        for _ in range(10):
            bar.update()
    out = s.getvalue()
    assert out.startswith("\r") and out.endswith("\n")
    assert "10/10 frames" in out and "frames/s" in out and "ETA" in out
    quiet = io.StringIO()  # not a tty: nothing at all
    with Progress(10, stream=quiet) as bar:
        bar.update(5)
    assert quiet.getvalue() == "" and bar.n == 5


def test_several_tags_each_get_their_template():
    K = tagsight.default_camera(480, 320)
    Ra = tagsight.rodrigues([0.3, 0.1, 0.0])
    Rb = tagsight.rodrigues([-0.2, 0.3, 0.1])
    tags = [dict(id=3, R=Ra, t=[-2.2, -0.5, 7.0], margin=0.3), dict(id=9, R=Rb, t=[1.0, -0.6, 7.5], margin=0.3)]
    red = np.zeros((32, 32, 3), np.uint8)
    red[:] = (0, 0, 255)
    blue = np.zeros((32, 32, 3), np.uint8)
    blue[:] = (255, 0, 0)
    pipe = ARPipeline(camera=K, template={3: red, 9: blue}, cube=False)
    for i in range(3):
        frame, truth = synth.render_scene(480, 320, K, tags, seed=i, noise_sigma=1.0)
        out, recs = pipe.process(frame, i / 30)
        assert sorted(r["id"] for r in recs) == [3, 9]
        for r in recs:
            gt = next(t for t in truth["tags"] if t["id"] == r["id"])
            assert np.abs(np.asarray(r["corners"]) - gt["corners"]).max() < 1.0
            cx, cy = np.asarray(gt["corners"]).mean(0).round().astype(int)
            want = red[0, 0] if r["id"] == 3 else blue[0, 0]
            assert np.abs(out[cy, cx].astype(int) - want).max() < 40  # this tag's own template
    assert pipe.stats["crop_hits"] >= 4  # both tracks found in their crops after the first frame


def test_interrupted_run_leaves_valid_output(tmp_path, clip, monkeypatch):
    from tagsight import ar

    inp, _ = clip
    real = ar.ARPipeline.process
    calls = {"n": 0}

    def process(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 6:
            raise KeyboardInterrupt
        return real(self, *a, **k)

    monkeypatch.setattr(ar.ARPipeline, "process", process)
    out, poses = tmp_path / "o.mp4", tmp_path / "p.jsonl"
    with pytest.raises(KeyboardInterrupt):
        ar.run_ar(inp, out, cube=True, camera=tagsight.default_camera(W, H), poses_path=poses, progress=False)
    assert len(list(video.open_source(out))) == 5
    assert [json.loads(x)["frame"] for x in poses.read_text().splitlines()[1:]] == [0, 1, 2, 3, 4]


def test_a_track_is_not_carried_onto_empty_floor():
    # The sheet is taken away from frame 4 on (the floor stays, and is most of the aligner's plane
    # template): the track must end at once, not follow the floor.
    K = tagsight.default_camera(640, 480)
    bg = synth.make_background(640, 480, "noise", rng=np.random.default_rng(1))
    R = synth._rotation_between(np.array([0.0, 0, 1]), np.array([0.15, -0.1, 1.0]))
    pipe = ARPipeline(camera=K, cube=False)
    states = []
    for i in range(10):
        t = np.array([-0.5 + 0.01 * i, -0.5, 6.0])
        tags = [dict(id=15, R=R, t=t, margin=0.5)] if i < 4 else []
        img, _ = synth.render_scene(640, 480, K, tags, background=bg, seed=i, noise_sigma=1.0)
        _, recs = pipe.process(img, i / 30)
        states.append(recs[0]["state"] if recs else None)
    assert states[:4] == ["detected"] * 4
    assert states[4:] == [None] * 6, states


def test_cli_follows_the_plane_back_to_the_frames_before_a_tag_is_read(tmp_path, seq):
    # The tag cannot be read in the first 4 frames (a bar across it): offline, the frames before its first
    # reading get poses by following its plane backwards from there; --causal (live) cannot.
    p = tmp_path / "late.mp4"
    with video.open_sink(p, fps=30, crf=10, fragmented=False) as s:
        for i, (f, tr) in enumerate(seq):
            s.write(_occlude(f, tr["tags"][0]["corners"]) if i < 4 else f)
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": np.asarray(seq[0][1]["K"]).tolist()}))
    for causal in (False, True):
        poses = tmp_path / f"p{causal}.jsonl"
        r = _run("ar", p, "-o", tmp_path / f"o{causal}.mp4", "--camera", cam, "--poses", poses, "-q",
                 *(["--causal"] if causal else []))
        assert r.returncode == 0, r.stderr
        frames = [json.loads(x) for x in poses.read_text().splitlines()[1:]]
        assert len(frames) == N
        for i in range(4):
            dets = frames[i]["detections"]
            if causal:
                assert dets == []
                continue
            (d,) = dets
            assert d["state"] == "bridged"
            assert np.abs(np.asarray(d["corners"]) - seq[i][1]["tags"][0]["corners"]).max() < 1.5
            assert _angle(d["pose"]["R"], seq[i][1]["tags"][0]["R"]) < 2.0


def test_pipeline_on_yuv_frames_matches_bgr_frames_and_draws_only_its_region(clip, seq):
    """`tagsight ar` keeps a video's frames as YUV (video.YuvImage): the luma is searched and only the
    region drawn on is converted. Same tags, same poses and the same picture as from BGR frames."""
    p, _ = clip
    K = seq[0][1]["K"]
    tpl = synth.make_template_image(64)
    with video.open_source(p, yuv=True) as s:
        yuv = [f.image for f in s]
    with video.open_source(p) as s:
        bgr = [f.image for f in s]
    assert isinstance(yuv[0], video.YuvImage) and isinstance(bgr[0], np.ndarray)
    a, b = ARPipeline(camera=K, template=tpl, cube=True), ARPipeline(camera=K, template=tpl, cube=True)
    for i, (fy, fb, (_, truth)) in enumerate(zip(yuv, bgr, seq)):
        before = fy.data.copy()
        out_y, ry = a.process(fy, truth["time"])
        out_b, rb = b.process(fb, truth["time"])
        assert [r["id"] for r in ry] == [r["id"] for r in rb] == [15]
        # The luma and swscale's BGR differ by its rounding (a level): corners agree to a few hundredths.
        assert np.abs(np.asarray(ry[0]["corners"]) - np.asarray(rb[0]["corners"])).max() < 0.1
        assert _angle(ry[0]["pose"]["R"], rb[0]["pose"]["R"]) < 0.5
        assert isinstance(out_y, video.YuvImage) and out_y is not fy
        assert np.array_equal(fy.data, before)  # not drawn in place unless asked
        pic = out_y.bgr().astype(int)
        assert np.abs(pic - out_b).mean() < 2.0  # the same picture (swscale's rounding apart)
        # Only the box around the tag and its cube was converted and drawn: the rest is the decoder's.
        x0, y0, x1, y1 = a._draw_box(ry, W, H)
        changed = np.argwhere(out_y.y != fy.y)
        assert changed.size and changed[:, 0].min() >= y0 and changed[:, 0].max() < y1
        assert changed[:, 1].min() >= x0 and changed[:, 1].max() < x1
        diff = np.abs(out_b.astype(int) - fb)  # everything the BGR drawing changed lies in the box too
        ys, xs = np.nonzero(diff.max(2) > 0)
        assert ys.min() >= y0 and ys.max() < y1 and xs.min() >= x0 and xs.max() < x1
