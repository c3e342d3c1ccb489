"""Video and image I/O: round trips, truncated and unreadable files."""

import warnings

import numpy as np
import pytest

from tagsight import video


def _frames(n, h=120, w=160, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        img = np.full((h, w, 3), 40, np.uint8)
        x = (5 * i) % (w - 30)
        img[20:70, x:x + 30] = (30, 200, 250)  # a moving block: frames differ
        img[80:, :, 0] = rng.integers(0, 255, (h - 80, w), dtype=np.uint8) // 8 + 100
        out.append(img)
    return out


@pytest.mark.parametrize("fragmented", [True, False])
@pytest.mark.parametrize("size,fps", [((160, 120), 30.0), ((161, 97), 25.0)])
def test_video_round_trip(tmp_path, size, fps, fragmented):
    w, h = size
    frames = _frames(12, h, w)
    p = tmp_path / "rt.mp4"
    with video.open_sink(p, fps=fps, fragmented=fragmented, crf=12) as sink:
        for f in frames:
            sink.write(f)
    assert sink.frames_written == 12
    src = video.open_source(p)
    assert (src.width, src.height) == (w, h)
    assert src.fps == pytest.approx(fps)
    back = list(src)
    assert len(back) == 12
    assert [f.index for f in back] == list(range(12))
    # Timestamps from the container: 1/fps apart, starting at 0.
    assert np.allclose([f.time for f in back], np.arange(12) / fps, atol=1e-3)
    for a, b in zip(frames, back):
        assert b.image.shape == (h, w, 3) and b.image.dtype == np.uint8
        # Lossy but close (the block is where it was).
        assert np.abs(a.astype(int) - b.image.astype(int)).mean() < 6


def test_truncated_video_yields_decodable_frames_and_warns(tmp_path):
    p = tmp_path / "full.mp4"
    with video.open_sink(p, fps=30, fragmented=False) as sink:
        for f in _frames(60):
            sink.write(f)
    data = p.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) // 2])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        src = video.open_source(cut)
        n = sum(1 for _ in src)
    assert 5 < n < 60
    assert src.truncated
    msgs = [str(x.message) for x in w if issubclass(x.category, video.TruncatedVideoWarning)]
    assert len(msgs) == 1 and "cut.mp4" in msgs[0] and "\n" not in msgs[0]


def test_truncated_fragmented_video_warns(tmp_path):
    p = tmp_path / "frag.mp4"
    with video.open_sink(p, fps=30) as sink:
        for f in _frames(90):
            sink.write(f)
    data = p.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: int(len(data) * 0.6)])
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        n = sum(1 for _ in video.open_source(cut))
    assert 10 < n < 90
    assert any(issubclass(x.category, video.TruncatedVideoWarning) for x in w)


def test_unreadable_inputs_raise_with_the_path(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.mp4"):
        video.open_source(tmp_path / "nope.mp4")
    junk = tmp_path / "junk.mp4"
    junk.write_bytes(b"this is not a video" * 100)
    with pytest.raises(ValueError, match="junk.mp4"):
        video.open_source(junk)
    bad = tmp_path / "bad.png"
    bad.write_bytes(b"\x89PNG not really")
    with pytest.raises(ValueError, match="bad.png"):
        video.open_source(bad)
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(ValueError, match="no images"):
        video.open_source(empty)


def test_image_and_folder_sources(tmp_path):
    frames = _frames(3)
    d = tmp_path / "frames"
    d.mkdir()
    # Written out of order: the folder source sorts by name.
    for i in (2, 0, 1):
        video.write_image(d / f"f{i:03d}.png", frames[i])
    src = video.open_source(d, fps=10)
    got = list(src)
    assert src.kind == "folder" and len(got) == 3
    for i, f in enumerate(got):
        assert np.array_equal(f.image, frames[i])  # PNG is lossless
        assert f.time == pytest.approx(i / 10)
    one = video.open_source(d / "f001.png")
    (f,) = list(one)
    assert one.kind == "image" and np.array_equal(f.image, frames[1])


def test_image_sinks(tmp_path):
    frames = _frames(3)
    single = video.open_sink(tmp_path / "one.png")
    single.write(frames[0])
    with pytest.raises(ValueError, match="one frame"):
        single.write(frames[1])
    assert np.array_equal(video.read_image(tmp_path / "one.png"), frames[0])
    with video.open_sink(tmp_path / "seq_%03d.png") as s:
        for f in frames:
            s.write(f)
    assert np.array_equal(video.read_image(tmp_path / "seq_002.png"), frames[2])
    with pytest.raises(ValueError, match="unknown output"):
        video.open_sink(tmp_path / "x.docx")


def test_sink_rejects_bad_frames(tmp_path):
    with video.open_sink(tmp_path / "v.mp4") as s:
        s.write(_frames(1)[0])
        with pytest.raises(ValueError, match="differs"):
            s.write(np.zeros((10, 10, 3), np.uint8))
        with pytest.raises(ValueError, match="uint8"):
            s.write(np.zeros((120, 160, 3), np.float32))
    assert len(list(video.open_source(tmp_path / "v.mp4"))) == 1


def test_unfinished_fragmented_mp4_is_playable(tmp_path):
    """A run killed before the writer is closed: the fragments written so far still decode."""
    import shutil

    p = tmp_path / "live.mp4"
    sink = video.open_sink(p, fps=30)
    frames = _frames(150)
    for f in frames:
        sink.write(f)
    snapshot = tmp_path / "snapshot.mp4"
    shutil.copyfile(p, snapshot)  # what is on disk now, as if the process had died here
    sink.close()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        got = list(video.open_source(snapshot))
    assert len(got) >= 60  # at least the first 2-second fragment
    assert np.abs(got[30].image.astype(int) - frames[30].astype(int)).mean() < 6
    assert len(list(video.open_source(p))) == 150


# --------------------------------------------------------------------- frames kept as YUV (YuvImage)


def _yuv_video(tmp_path, name="yuv.mp4", n=6, w=160, h=120, **kw):
    p = tmp_path / name
    with video.open_sink(p, fps=30, crf=12, **kw) as sink:
        for f in _frames(n, h, w):
            sink.write(f)
    return p


def test_yuv_source_matches_swscale_and_passes_through_losslessly(tmp_path):
    import av

    p = _yuv_video(tmp_path)
    with av.open(str(p)) as c:
        ref = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
    with video.open_source(p, yuv=True) as src:
        frames = list(src)
    assert all(isinstance(f.image, video.YuvImage) for f in frames)
    for f, r in zip(frames, ref):
        # Our BT.601 conversion against FFmpeg's swscale (the oracle): swscale rounds down (a flat Y of 50
        # is 39 there, 39.59 by the standard, 40 here) and interpolates chroma, so a level or two apart.
        d = np.abs(f.image.bgr().astype(int) - r)
        assert d.mean() < 2.0 and np.percentile(d, 99) <= 6
        # gray: the luma stretched to full range, what a BT.601 weighting of the BGR gives (up to rounding,
        # and where colours past the gamut clip in BGR: the block's saturated edges)
        b = f.image.bgr().astype(float)
        g = np.abs(f.image.gray - (0.114 * b[..., 0] + 0.587 * b[..., 1] + 0.299 * b[..., 2]))
        assert g.mean() < 0.5 and np.percentile(g, 95) <= 1.0
    # Written as they are (lossless x264: crf 0) and read back: the same bytes.
    q = tmp_path / "again.mp4"
    with video.open_sink(q, fps=30, crf=0) as sink:
        for f in frames:
            sink.write(f.image)
    with video.open_source(q, yuv=True) as src:
        again = list(src)
    assert len(again) == len(frames)
    for a, b in zip(again, frames):
        assert np.array_equal(a.image.data, b.image.data)


def test_yuv_region_round_trip_changes_only_the_region(tmp_path):
    p = _yuv_video(tmp_path)
    with video.open_source(p, yuv=True) as src:
        img = next(iter(src)).image
    before = img.data.copy()
    box = (20, 30, 84, 90)
    roi = img.bgr(box)
    assert roi.shape == (60, 64, 3)
    assert np.array_equal(roi, img.bgr()[30:90, 20:84])
    img.put_bgr(box, roi)  # untouched pixels come back within one level
    assert np.abs(img.data.astype(int) - before).max() <= 1
    roi[:] = (0, 0, 255)
    img.put_bgr(box, roi)
    full = img.bgr()
    assert np.abs(full[30:90, 20:84].astype(int) - (0, 0, 255)).max() <= 3
    y = img.y.astype(int) - before[:120].astype(int)
    y[30:90, 20:84] = 0
    assert not y.any()  # nothing outside the box moved
    with pytest.raises(ValueError, match="even"):
        img.put_bgr((1, 0, 9, 8), np.zeros((8, 8, 3), np.uint8))


def test_bt709_video_keeps_its_colours_and_says_so(tmp_path):
    import av

    w, h = 160, 120
    bgr = _frames(1, h, w)[0]
    from tagsight import _core

    i420 = _core.bgr_to_yuv420(bgr, "bt709", False)
    frame = video.YuvImage(i420, w, h, "bt709", False)
    p = tmp_path / "hd.mp4"
    with video.open_sink(p, fps=30, crf=0) as sink:
        sink.write(frame)
    with av.open(str(p)) as c:
        assert c.streams.video[0].codec_context.colorspace == 1  # BT.709 in the stream's metadata
    with video.open_source(p, yuv=True) as src:
        back = next(iter(src)).image
    assert back.matrix == "bt709"
    assert np.array_equal(back.data, frame.data)
    assert np.abs(back.bgr().astype(int) - bgr).mean() < 1.5
    # Read as BT.601 the colours would be off: the matrix matters.
    wrong = _core.yuv420_to_bgr(back.y, back.u, back.v, "bt601", False)
    assert np.abs(wrong.astype(int) - bgr).mean() > 2 * np.abs(back.bgr().astype(int) - bgr).mean()


def test_odd_sized_video_frames_stay_bgr(tmp_path):
    p = _yuv_video(tmp_path, w=161, h=97)
    with video.open_source(p, yuv=True) as src:
        f = next(iter(src))
    assert isinstance(f.image, np.ndarray) and f.image.shape == (97, 161, 3)
