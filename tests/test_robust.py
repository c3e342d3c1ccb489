"""Nothing lost, no crash, no hang, no traceback: the reproducers of issue 9 ("Data loss and crashes on
outputs and files") and issue 11 ("What a user meets"), each run through the real command line on small
synthetic inputs. Every refusal is one line on stderr and a non-zero exit; inputs stay untouched; what was
done before a failure stays consistent."""

import json
import os
import signal
import struct
import subprocess
import sys
import zlib

import numpy as np
import pytest

import tagsight
from tagsight import cli, synth, video
from tagsight.ar import ARPipeline, run_ar

W, H = 320, 240
N = 12
CAM = "288,288,159.5,119.5"


# ------------------------------------------------------------------------------------------ helpers


def _run(*args, cwd=None, timeout=120, **kw):
    env = dict(os.environ, PYTHONWARNINGS="default")
    env.pop("TAGSIGHT_DEBUG", None)
    return subprocess.run([sys.executable, "-m", "tagsight", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, env=env, timeout=timeout, **kw)


def _one_line_error(r, code=2):
    """The run failed with exit ``code``, one line on stderr, no traceback; returns that line."""
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode == code, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("tagsight: error: "), r.stderr
    return lines[0]


def _bomb_png(path, w=30000, h=30000):
    """A tiny PNG whose header claims w x h pixels (a decompression bomb, as far as its header goes)."""

    def chunk(kind, data):
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data) & 0xFFFFFFFF)

    ihdr = struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0)
    idat = zlib.compress(b"\x00" * 64, 9)
    path.write_bytes(b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", idat) + chunk(b"IEND", b""))
    return path


def _poses_frames(path):
    lines = [json.loads(x) for x in path.read_text().splitlines()]
    assert "header" in lines[0]
    return [d["frame"] for d in lines[1:]]


@pytest.fixture(scope="module")
def seq():
    return list(synth.handheld_sequence(N, W, H, seed=5))


@pytest.fixture(scope="module")
def clip(tmp_path_factory, seq):
    """A small mp4 with the tag in every frame."""
    d = tmp_path_factory.mktemp("clip")
    p = d / "in.mp4"
    with video.open_sink(p, fps=30, crf=18, fragmented=False) as s:
        for f, _ in seq:
            s.write(f)
    return p


@pytest.fixture()
def inp(tmp_path, clip):
    """A private copy of the clip (tests may try to destroy it)."""
    p = tmp_path / "in.mp4"
    p.write_bytes(clip.read_bytes())
    return p


@pytest.fixture()
def fifo(tmp_path):
    if not hasattr(os, "mkfifo"):
        pytest.skip("no FIFOs here")
    p = tmp_path / "pipe"
    os.mkfifo(p)
    return p


# ----------------------------------------------------------------- outputs that are inputs (issue 9)


@pytest.mark.parametrize("how", ["same", "symlink", "hardlink", "dotted"])
def test_output_that_is_the_input_is_refused_and_the_input_kept(tmp_path, inp, how):
    before = inp.read_bytes()
    if how == "same":
        out = inp
    elif how == "symlink":
        out = tmp_path / "link.mp4"
        out.symlink_to(inp)
    elif how == "hardlink":
        out = tmp_path / "hard.mp4"
        os.link(inp, out)
    else:
        (tmp_path / "sub").mkdir()
        out = tmp_path / "sub" / ".." / "in.mp4"
    line = _one_line_error(_run("ar", inp, "-o", out, "--cube", "--camera", CAM))
    assert "same file" in line and "in.mp4" in line
    assert inp.read_bytes() == before


def test_poses_or_plot_that_is_the_input_or_the_output_is_refused(tmp_path, inp, seq):
    before = inp.read_bytes()
    out = tmp_path / "o.mp4"
    _one_line_error(_run("ar", inp, "-o", out, "--poses", inp, "--camera", CAM))
    assert inp.read_bytes() == before and not out.exists()
    # --poses equal to -o would write JSON into the mp4.
    assert "same file" in _one_line_error(_run("ar", inp, "-o", out, "--poses", out, "--camera", CAM))
    assert not out.exists()
    # An image input, with --plot (an image) equal to it.
    img = tmp_path / "one.png"
    video.write_image(img, seq[0][0])
    img_before = img.read_bytes()
    assert "same file" in _one_line_error(_run("ar", img, "-o", tmp_path / "o.png", "--plot", img, "--camera", CAM))
    assert img.read_bytes() == img_before
    # --poses and --plot the same file, or the template the output.
    assert "same file" in _one_line_error(_run("ar", inp, "-o", out, "--poses", tmp_path / "x.png",
                                               "--plot", tmp_path / "x.png", "--camera", CAM))
    tpl = tmp_path / "t.png"
    video.write_image(tpl, seq[1][0])
    assert "same file" in _one_line_error(_run("ar", img, "-o", tpl, "--template", tpl))
    # Nor may an output overwrite the camera file or the template.
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": tagsight.default_camera(W, H).tolist()}))
    cam_before = cam.read_bytes()
    assert "same file" in _one_line_error(_run("ar", inp, "-o", out, "--camera", cam, "--poses", cam))
    assert cam.read_bytes() == cam_before
    assert "same file" in _one_line_error(_run("ar", inp, "-o", out, "--template", tpl, "--plot", tpl))
    assert tpl.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # tagsight plot: the plot may not overwrite its poses file.
    poses = tmp_path / "p.jsonl"
    assert _run("ar", inp, "-o", out, "--poses", poses, "--camera", CAM, "-q").returncode == 0
    p_before = poses.read_bytes()
    link = tmp_path / "p.png"
    link.symlink_to(poses)
    assert "same file" in _one_line_error(_run("plot", poses, "-o", link))
    assert poses.read_bytes() == p_before


# ------------------------------------------------------------------------- failed writes (issue 9)


def test_output_on_dev_full_fails_cleanly(tmp_path, inp):
    if not os.path.exists("/dev/full"):
        pytest.skip("no /dev/full")
    poses = tmp_path / "p.jsonl"
    full = tmp_path / "full.mp4"
    full.symlink_to("/dev/full")
    for out in ("/dev/full", full):  # a device is written as a video, with or without an extension
        r = _run("ar", inp, "-o", out, "--cube", "--camera", CAM, "--poses", poses, "-q")
        assert r.returncode == 1, (r.returncode, r.stderr)  # not 139 (segfault)
        line = _one_line_error(r, code=1)
        assert str(out) in line and "no space left" in line.lower() and "holds 0 frames" in line, line
        # The video holds no frame, so neither does the poses file (its header only, or nothing).
        if poses.exists():
            assert _poses_frames(poses) == []
    # /dev/null takes the video when only the poses are wanted.
    r = _run("ar", inp, "-o", "/dev/null", "--camera", CAM, "--poses", poses, "-q")
    assert r.returncode == 0, r.stderr
    assert _poses_frames(poses) == list(range(N))


def _limit_file_size(nbytes):
    def f():
        import resource

        resource.setrlimit(resource.RLIMIT_FSIZE, (nbytes, nbytes))
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)

    return f


@pytest.mark.skipif(sys.platform != "linux", reason="RLIMIT_FSIZE as a full disk")
def test_full_disk_mid_video_keeps_video_and_poses_at_the_same_frame(tmp_path, seq):
    # A longer clip so the video, not the poses file, hits the size limit first.
    src = tmp_path / "long.mp4"
    with video.open_sink(src, fps=30, crf=18, fragmented=False) as s:
        for k in range(4):
            for f, _ in seq:
                s.write(f)
    out, poses = tmp_path / "o.mp4", tmp_path / "p.jsonl"
    r = _run("ar", src, "-o", out, "--cube", "--camera", CAM, "--poses", poses, "-q", "--crf", "0",
             preexec_fn=_limit_file_size(200_000))
    line = _one_line_error(r, code=1)
    held = video.count_frames(out)
    assert line.endswith(f"{out}: cannot write video (File too large); {out} holds {held} frames, the poses file as "
                         "many"), line
    got = _poses_frames(poses)
    assert 0 < held < 4 * N
    assert got == list(range(held))
    # What the video holds plays (the reader warns that it was cut off).
    with pytest.warns(video.TruncatedVideoWarning):
        assert len(list(video.open_source(out))) == held


# ------------------------------------------------------------------- hostile inputs (issue 9)


def test_decompression_bomb_png_is_refused_as_input_and_template(tmp_path, inp, seq):
    bomb = _bomb_png(tmp_path / "bomb.png")
    assert bomb.stat().st_size < 400
    line = _one_line_error(_run("ar", bomb, "-o", tmp_path / "o.png"))
    assert "bomb.png" in line and "900.0 Mpx" in line
    line = _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--template", bomb, "--camera", CAM))
    assert "bomb.png" in line and "template" in line
    assert not (tmp_path / "o.mp4").exists()
    # 12000x12000 (144 Mpx, over the 64 Mpx cap but under Pillow's own limit) is refused from its header too.
    big = _bomb_png(tmp_path / "big.png", 12000, 12000)
    line = _one_line_error(_run("ar", big, "-o", tmp_path / "o.png"))
    assert "12000x12000" in line and "cap" in line
    with pytest.raises(ValueError, match="cap"):
        video.read_image(big)
    # The cap is configurable.
    with pytest.raises(ValueError, match="1000 pixels"):
        video.read_image(_small_png(tmp_path, seq), max_pixels=1000)


def _small_png(tmp_path, seq):
    p = tmp_path / "small.png"
    video.write_image(p, seq[0][0])
    return p


def test_template_files_go_through_the_one_image_reader(tmp_path, fifo):
    """tagsight.overlay / ARPipeline with a template path: regular files only, the pixel cap, transparency
    kept (the same reader as every image input)."""
    from PIL import Image

    f = np.zeros((50, 60, 3), np.uint8)
    H = np.array([[30.0, 0, 5], [0, 30, 5], [0, 0, 1]])
    with pytest.raises(ValueError, match="FIFO"):
        tagsight.overlay(f, H, fifo)
    with pytest.raises(ValueError, match="900.0 Mpx"):
        tagsight.overlay(f, H, _bomb_png(tmp_path / "bomb.png"))
    with pytest.raises(ValueError, match="FIFO"):
        ARPipeline(template=fifo)
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[:, :, 0] = 255  # red
    rgba[:, :4, 3] = 255  # left half opaque, right half transparent
    Image.fromarray(rgba).save(tmp_path / "t.png")
    a = video.read_image(tmp_path / "t.png", keep_alpha=True)
    assert a.shape == (8, 8, 4) and (a[0, 0] == [0, 0, 255, 255]).all() and a[0, 7, 3] == 0
    assert video.read_image(tmp_path / "t.png").shape == (8, 8, 3)
    assert ARPipeline(template=tmp_path / "t.png").template.shape == (8, 8, 4)
    out = tagsight.overlay(f, H, tmp_path / "t.png")
    assert out[20, 10, 2] > 200 and out[20, 30].max() == 0  # drawn where opaque, untouched where transparent


def test_detect_goes_on_after_a_refused_input(tmp_path, seq):
    bomb = _bomb_png(tmp_path / "bomb.png")
    good = _small_png(tmp_path, seq)
    r = _run("detect", bomb, good, "--json")
    assert r.returncode == 2 and "Traceback" not in r.stderr
    err = r.stderr.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("tagsight: error: ") and "bomb.png" in err[0]
    (rec,) = [json.loads(x) for x in r.stdout.splitlines()]
    assert rec["image"] == str(good) and [d["id"] for d in rec["detections"]] == [15]


def test_deeply_nested_camera_json_is_one_line(tmp_path, inp):
    cam = tmp_path / "cam.json"
    cam.write_text("[" * 100000 + "]" * 100000)
    line = _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", cam))
    assert "cam.json" in line and "nested" in line
    line = _one_line_error(_run("detect", inp, "--camera", cam))
    assert "cam.json" in line
    cam.write_text('{"K": ' + "[" * 100000 + "]" * 100000 + "}")
    _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", cam))


@pytest.mark.parametrize("argv", [
    ["detect", "{inp}", "--decimate", "99999999999999999999"],
    ["ar", "{img}", "-o", "{tmp}/o.mp4", "--fps", "0.0001"],
    ["ar", "{img}", "-o", "{tmp}/o.mp4", "--fps", "1e12"],
    ["ar", "{img}", "-o", "{tmp}/o.mp4", "--fps", "nan"],
    ["ar", "{inp}", "-o", "{tmp}/o.mp4", "--crf", "-5"],
    ["ar", "{inp}", "-o", "{tmp}/o.mp4", "--crf", "2.5"],
    ["ar", "{inp}", "-o", "{tmp}/o.mp4", "--tag-size", "inf"],
    ["demo", "-o", "{tmp}/d", "--seconds", "1e300"],
])
def test_out_of_range_numbers_are_usage_errors(tmp_path, inp, seq, argv):
    img = _small_png(tmp_path, seq)
    args = [a.format(inp=inp, img=img, tmp=tmp_path) for a in argv]
    line = _one_line_error(_run(*args))
    assert args[-2] in line  # names the option
    assert not (tmp_path / "o.mp4").exists() and not (tmp_path / "d").exists()


def test_fifo_inputs_are_refused_without_blocking(tmp_path, inp, fifo, seq):
    # Nobody writes to the FIFO: opening it for reading the usual way would block forever.
    o = tmp_path / "o.mp4"
    for args in (["ar", fifo, "-o", o],
                 ["ar", inp, "-o", o, "--camera", fifo],
                 ["ar", inp, "-o", o, "--template", fifo, "--camera", CAM],
                 ["plot", fifo, "-o", tmp_path / "p.png"],
                 ["detect", fifo]):
        line = _one_line_error(_run(*args, timeout=60))
        assert "FIFO" in line and str(fifo) in line, line
    assert not o.exists()


def test_fifo_and_folder_outputs_are_refused(tmp_path, inp, fifo):
    assert "FIFO" in _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--poses", fifo, "--camera", CAM,
                                          timeout=60))
    folder = tmp_path / "d.mp4"
    folder.mkdir()
    assert "d.mp4" in _one_line_error(_run("ar", inp, "-o", folder))


def test_playlists_and_concat_lists_are_refused(tmp_path, inp):
    secret = tmp_path / "secret.mp4"
    secret.write_bytes(inp.read_bytes())
    m3u8 = tmp_path / "list.m3u8"
    m3u8.write_text(f"#EXTM3U\n#EXT-X-VERSION:3\n#EXTINF:1.0,\n{secret}\n#EXT-X-ENDLIST\n")
    concat = tmp_path / "list.ffconcat"
    concat.write_text(f"ffconcat version 1.0\nfile '{secret}'\n")
    disguised = tmp_path / "list.mp4"
    disguised.write_text(m3u8.read_text())
    for p in (m3u8, concat, disguised):
        line = _one_line_error(_run("ar", p, "-o", tmp_path / "o.mp4", "--camera", CAM))
        assert p.name in line
        r = _run("detect", p)
        assert r.returncode == 2 and r.stdout == "" and "Traceback" not in r.stderr
    assert not (tmp_path / "o.mp4").exists()
    assert "playlist" in _one_line_error(_run("ar", disguised, "-o", tmp_path / "o.mp4"))
    with pytest.raises(ValueError, match="concat"):
        video.open_source(concat)


def test_bad_distortion_is_refused_by_the_pipeline(tmp_path, inp):
    K = tagsight.default_camera(W, H)
    for dist in ([0.1, 0.01, 0, 0, 0, 0.2, 0.1, 0.05], [float("nan"), 0, 0, 0, 0], [0.1, 0.2]):
        with pytest.raises(ValueError, match="dist"):
            ARPipeline(camera=K, dist=dist)
        with pytest.raises(ValueError, match="dist"):
            run_ar(inp, tmp_path / "o.mp4", camera=K, dist=dist, progress=False)
        with pytest.raises(ValueError):
            tagsight.detect(np.zeros((H, W), np.uint8), camera=K, dist=dist)
    assert not (tmp_path / "o.mp4").exists()
    # The same from a camera file on the command line.
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": K.tolist(), "dist": [0.1, 0.01, 0, 0, 0, 0.2, 0.1, 0.05]}))
    assert "dist" in _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", cam))
    assert "dist" in _one_line_error(_run("detect", inp, "--camera", cam))
    # Zeros past the fifth coefficient are fine, and give poses.
    pipe = ARPipeline(camera=K, dist=[0, 0, 0, 0, 0, 0, 0, 0])
    assert pipe.dist is None


# --------------------------------------------------------------------- what a user meets (issue 11)


def test_template_stays_visible_under_the_cube(seq):
    """--template with --cube (the README's example): the cube is translucent unless an opacity is asked
    for, so the template shows through it."""
    from tagsight.ar import TEMPLATE_CUBE_ALPHA

    frame, truth = seq[0]
    K = truth["K"]
    blue = np.zeros((32, 32, 3), np.uint8)
    blue[:] = (255, 0, 0)  # BGR; the cube's faces are orange
    c = np.asarray(truth["tags"][0]["corners"]).mean(0).round().astype(int)
    outs = {}
    for name, kw in (("default", {}), ("opaque", {"cube_style": {"alpha": 1.0}}), ("none", {"cube": False})):
        pipe = ARPipeline(camera=K, template=blue, **({"cube": True} | kw))
        out, recs = pipe.process(frame.copy(), 0.0)
        assert len(recs) == 1
        outs[name] = out[c[1] - 1:c[1] + 2, c[0] - 1:c[0] + 2].reshape(-1, 3).astype(float).mean(0)
        if name == "default":
            assert pipe.cube_style["alpha"] == TEMPLATE_CUBE_ALPHA
    assert ARPipeline(camera=K, cube=True).cube_style.get("alpha", 1.0) == 1.0  # no template: opaque
    # Under the opaque cube the template is hidden; under the default one it shows, in between.
    blue_of = {k: v[0] - v[1:].mean() for k, v in outs.items()}
    assert blue_of["none"] > 200
    assert blue_of["opaque"] < 0
    # (a 60%-opaque cube: 40% of the template shows through)
    want = blue_of["opaque"] + (1 - TEMPLATE_CUBE_ALPHA) * (blue_of["none"] - blue_of["opaque"])
    assert blue_of["default"] == pytest.approx(want, abs=20)


def test_output_without_extension_is_an_error_unless_frames_are_asked_for(tmp_path, inp):
    out = tmp_path / "out" / "ar"
    line = _one_line_error(_run("ar", inp, "-o", out, "--camera", CAM))
    assert "extension" in line and "--frames" in line
    assert not (tmp_path / "out").exists()
    r = _run("ar", inp, "-o", out, "--frames", "--camera", CAM, "-q")
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == [f"frame_{i:06d}.png" for i in range(N)]


def test_same_unreadable_file_same_exit_code_in_every_command(tmp_path):
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"\x00not a video" * 50)
    missing = tmp_path / "missing.mp4"
    for p in (junk, missing):
        a = _one_line_error(_run("ar", p, "-o", tmp_path / "o.mp4", "--cube"))
        d = _one_line_error(_run("detect", p))
        assert p.name in a and p.name in d
    # The camera guess is not announced for a run that cannot start: the read error is the only line.
    assert "guessing" not in _run("ar", junk, "-o", tmp_path / "o.mp4", "--cube").stderr
    notposes = tmp_path / "junk.jsonl"
    notposes.write_bytes(b"\x00\xff" * 20)
    _one_line_error(_run("plot", notposes, "-o", tmp_path / "p.png"))


def test_camera_guess_warning_comes_after_the_input_is_read(tmp_path, inp):
    r = _run("ar", inp, "-o", tmp_path / "o.mp4", "--cube", "-q")
    assert r.returncode == 0, r.stderr
    (w,) = [x for x in r.stderr.splitlines() if x.startswith("tagsight: warning:")]
    assert "guessing K" in w


def test_camera_error_names_the_option_once(tmp_path, inp):
    for spec in ("1,2,3", "1,2,x", "0,1,2,3"):
        line = _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", spec))
        assert line.startswith(f'tagsight: error: --camera "{spec}": ') and line.count(spec) == 1, line
        assert line.count("--camera") == 1 and line.count('camera "') == 1, line
        d = _one_line_error(_run("detect", inp, "--camera", spec))
        assert d == line
    cam = tmp_path / "cam.json"
    for data, what in (({"K": [[1, 2], [3, 4]]}, "K"), ({"K": np.eye(3).tolist(), "dist": [1] * 8}, "dist")):
        cam.write_text(json.dumps(data))
        line = _one_line_error(_run("ar", inp, "-o", tmp_path / "o.mp4", "--camera", cam))
        assert line.startswith(f"tagsight: error: --camera file '{cam}': {what}"), line
        assert line.count(str(cam)) == 1 and line.count(f"{what}:") <= 1 and f"{what}: {what}" not in line, line


def test_percent_in_a_folder_name_and_paths_in_output_errors(tmp_path, inp):
    d = tmp_path / "100%_sure"
    r = _run("ar", inp, "-o", d / "o.mp4", "--camera", CAM, "-q", "--poses", d / "p.jsonl", "--plot", d / "t.png")
    assert r.returncode == 0, r.stderr
    assert len(list(video.open_source(d / "o.mp4"))) == N
    # Outputs that cannot be written: the message names the path.
    afile = tmp_path / "afile"
    afile.write_text("x")
    for args in (["-o", afile / "o.mp4"], ["-o", tmp_path / "o.mp4", "--poses", afile / "p.jsonl"],
                 ["-o", tmp_path / "o.mp4", "--plot", afile / "t.png"], ["-o", d]):
        line = _one_line_error(_run("ar", inp, *args, "--camera", CAM))
        assert str(args[-1]) in line, line
    assert afile.read_text() == "x"
    ro = tmp_path / "ro"
    ro.mkdir()
    ro.chmod(0o500)
    try:
        if not os.access(ro, os.W_OK):  # (root writes anyway)
            line = _one_line_error(_run("ar", inp, "-o", ro / "o.mp4", "--camera", CAM))
            assert str(ro) in line and "permission" in line
    finally:
        ro.chmod(0o700)


# ----------------------------------------------------------------- interrupts (issue 9 and 11)


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_finishes_every_output(tmp_path, inp, monkeypatch, capsys, sig):
    """SIGTERM is handled like SIGINT: the frame in hand is finished, the video and the poses file end at the
    same frame, the plot is drawn, one line says what was saved, the exit code says which signal."""
    from tagsight import ar

    real = ar.ARPipeline.process
    calls = {"n": 0}

    def process(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            os.kill(os.getpid(), sig)
        return real(self, *a, **k)

    monkeypatch.setattr(ar.ARPipeline, "process", process)
    out, poses, plot = tmp_path / "o.mp4", tmp_path / "p.jsonl", tmp_path / "t.png"
    code = cli.main(["ar", str(inp), "-o", str(out), "--cube", "--camera", CAM, "--poses", str(poses),
                     "--plot", str(plot), "-q"])
    assert code == 128 + int(sig)
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and signal.Signals(sig).name in err[0], err
    assert "o.mp4 (5 frames)" in err[0] and "p.jsonl (5 frames)" in err[0] and "t.png" in err[0]
    assert len(list(video.open_source(out))) == 5
    assert _poses_frames(poses) == [0, 1, 2, 3, 4]
    assert plot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    # Outside the run, the handlers are the ones from before.
    assert signal.getsignal(sig) is not cli._on_signal


def test_second_signal_stops_at_once_and_outputs_stay_consistent(tmp_path, inp, monkeypatch, capsys):
    from tagsight import ar

    real = ar.ARPipeline.process
    calls = {"n": 0}

    def process(self, *a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)  # the second one interrupts this very frame
        return real(self, *a, **k)

    monkeypatch.setattr(ar.ARPipeline, "process", process)
    out, poses, plot = tmp_path / "o.mp4", tmp_path / "p.jsonl", tmp_path / "t.png"
    code = cli.main(["ar", str(inp), "-o", str(out), "--cube", "--camera", CAM, "--poses", str(poses),
                     "--plot", str(plot), "-q"])
    assert code == 143
    (line,) = capsys.readouterr().err.strip().splitlines()
    assert line == "tagsight: error: interrupted (SIGTERM)"
    assert len(list(video.open_source(out))) == 4
    assert _poses_frames(poses) == [0, 1, 2, 3]
    assert plot.exists()


def test_sigterm_from_outside_finishes_the_outputs(tmp_path, seq):
    """The same with a real SIGTERM sent to a running `tagsight ar` process."""
    import time

    src = tmp_path / "long.mp4"
    with video.open_sink(src, fps=30, crf=18, fragmented=False) as s:
        for k in range(25):
            for f, _ in seq:
                s.write(f)
    out, poses, plot = tmp_path / "o.mp4", tmp_path / "p.jsonl", tmp_path / "t.png"
    env = dict(os.environ)
    proc = subprocess.Popen([sys.executable, "-m", "tagsight", "ar", str(src), "-o", str(out), "--cube", "--camera",
                             CAM, "--poses", str(poses), "--plot", str(plot), "-q"], stderr=subprocess.PIPE,
                            text=True, env=env)
    try:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if poses.exists() and len(poses.read_text().splitlines()) > 10:
                break
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    if proc.returncode == 0:
        pytest.skip("the run ended before the signal arrived")
    assert proc.returncode == 143 and "Traceback" not in err, err
    (line,) = err.strip().splitlines()
    assert "SIGTERM" in line and "wrote" in line
    n = len(list(video.open_source(out)))
    assert 10 <= n < 25 * N
    assert _poses_frames(poses) == list(range(n))
    assert plot.exists()


# --------------------------------------------------------------------- demo and output size (issue 11)


def test_demo_writes_only_under_its_output_folder(tmp_path):
    work = tmp_path / "cwd"
    work.mkdir()
    repo = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    git = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True)
    r = _run("demo", "-o", tmp_path / "demo_out", "--seconds", "0.4", cwd=work, timeout=300)
    assert r.returncode == 0, r.stderr
    assert list(work.iterdir()) == []
    names = sorted(p.name for p in (tmp_path / "demo_out").iterdir())
    assert "demo.mp4" in names and "demo_frame.png" in names and "demo_poses.jsonl" in names
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cwd", "demo_out"]
    if git.returncode == 0:
        after = subprocess.run(["git", "status", "--porcelain"], cwd=repo, capture_output=True, text=True)
        assert after.stdout == git.stdout


def test_output_video_stays_near_the_input_size(tmp_path, seq):
    # A noisy input at a low bit rate: re-encoding it at CRF 23 without a cap would make it several times
    # larger.
    rng = np.random.default_rng(0)
    src = tmp_path / "noisy.mp4"
    with video.open_sink(src, fps=30, crf=40, fragmented=False) as s:
        for k in range(20):  # 8 s: longer than the rate control's 2-second buffer
            for f, _ in seq:
                s.write(np.clip(f.astype(int) + rng.integers(-40, 40, f.shape), 0, 255).astype(np.uint8))
    out = tmp_path / "o.mp4"
    r = _run("ar", src, "-o", out, "--cube", "--camera", CAM, "-q")
    assert r.returncode == 0, r.stderr
    assert out.stat().st_size < 1.6 * src.stat().st_size, (out.stat().st_size, src.stat().st_size)
    # --crf chooses the quality instead (no cap): a visibly larger file.
    out2 = tmp_path / "o2.mp4"
    assert _run("ar", src, "-o", out2, "--cube", "--camera", CAM, "-q", "--crf", "18").returncode == 0
    assert out2.stat().st_size > 2 * out.stat().st_size


@pytest.mark.skipif(not os.path.exists(os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data",
                                                    "course_artag", "Tag0.mp4")), reason="no ../shared/data")
def test_tag0_output_bit_rate_near_the_input(tmp_path):
    tag0 = os.path.join(os.path.dirname(__file__), "..", "..", "shared", "data", "course_artag", "Tag0.mp4")
    src = video.open_source(tag0)
    rate_in = src.bit_rate
    src.close()
    assert rate_in
    s = run_ar(tag0, tmp_path / "o.mp4", cube=True, progress=False, max_frames=150)
    assert s["frames"] == 150
    out = video.open_source(tmp_path / "o.mp4")
    n = len(list(out))
    out.close()
    rate_out = (tmp_path / "o.mp4").stat().st_size * 8 / (n / 30.0)
    assert rate_out < 1.5 * rate_in, (rate_out, rate_in)
