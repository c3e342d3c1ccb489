"""Synthetic ground truth (tagsight.synth): the truth must match the rendered pixels, presets must
deliver what they promise, and everything must be reproducible from a seed."""

import json
import math
import subprocess
import sys

import cv2
import numpy as np

import tagsight
import pytest

from tagsight import synth


def rot(rx, ry, rz):
    return cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))[0]


W, H = 640, 480
K = tagsight.default_camera(W, H)


def poly_area_centroid(c):
    x, y = c[:, 0], c[:, 1]
    x1, y1 = np.roll(x, -1), np.roll(y, -1)
    cross = x * y1 - x1 * y
    a = cross.sum() / 2
    return abs(a), np.array([((x + x1) * cross).sum(), ((y + y1) * cross).sum()]) / (6 * a)


def darkness(img, white=255.0):
    g = img.astype(np.float64).mean(axis=2) if img.ndim == 3 else img.astype(np.float64)
    return (white - g) / white


def solid_scene(R, t, side=1.0, supersample=8):
    """A solid black square (1x1 pattern) on white, no paper, no degradation."""
    return synth.render_scene(W, H, K, [dict(pattern=np.zeros((1, 1), np.uint8), R=R, t=t, side=side, margin=0.0,
                                             black=0, white=255)], background=255, supersample=supersample)


def test_fronto_parallel_black_area_is_analytic():
    # Tag ID 0 fronto-parallel at a subpixel offset: the dark mass equals (#black cells) x (cell area).
    t = np.array([-0.4313, -0.2871, 3.1])
    img, truth = synth.render_scene(W, H, K, [dict(id=0, R=np.eye(3), t=t, margin=0.3, black=0, white=255)],
                                    background=255, supersample=8)
    side_px = K[0, 0] / t[2]
    black_cells = int((synth.tag_pattern(0) == 0).sum())
    want = black_cells * (side_px / 8) ** 2
    got = darkness(img).sum()
    assert abs(got - want) < 1e-3 * want, (got, want)
    assert abs(truth["tags"][0]["side_px"] - side_px) < 1e-9


@pytest.mark.parametrize("R", [np.eye(3), rot(0.6, -0.2, 0.3), rot(-0.3, 0.9, 2.0)])
def test_rendered_square_has_the_truth_polygon_area_and_centroid(R):
    # At any tilt, a solid square's dark mass and centroid equal the truth quad's area and centroid.
    t = np.array([0.0, 0.0, 3.0]) - R @ np.array([0.5, 0.5, 0]) + np.array([0.0113, -0.0271, 0])
    img, truth = solid_scene(R, t)
    c = np.asarray(truth["tags"][0]["corners"])
    area, centroid = poly_area_centroid(c)
    d = darkness(img)
    ys, xs = np.mgrid[0:H, 0:W]
    mass = d.sum()
    got = np.array([(d * xs).sum(), (d * ys).sum()]) / mass
    assert abs(mass - area) < 1e-3 * area
    assert np.linalg.norm(got - centroid) < 0.05, (got, centroid)


def test_truth_corners_are_the_projections_of_the_tag_corners():
    R, t = rot(0.4, 0.2, -0.5), np.array([-0.3, -0.2, 4.0])
    side = 2.5
    _, truth = synth.render_scene(W, H, K, [dict(id=7, R=R, t=t, side=side)], background=128)
    obj = np.array([[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0]], float)
    ref, _ = cv2.projectPoints(obj, cv2.Rodrigues(R)[0], t, K, None)
    tag = truth["tags"][0]
    assert np.abs(np.asarray(tag["corners"]) - ref.reshape(4, 2)).max() < 1e-9
    assert tag["id"] == 7 and tag["side"] == side
    Hm = np.asarray(tag["homography"])
    q = Hm @ np.array([1.0, 1.0, 1.0])
    assert np.allclose(q[:2] / q[2], ref.reshape(4, 2)[2])


def test_corners_agree_with_cv2_cornerSubPix_on_a_checker_junction():
    # Four solid squares meeting at one point (a saddle): cornerSubPix finds the truth corner.
    R = rot(0.3, -0.25, 0.2)
    base = np.array([0.0, 0.0, 5.0]) - R @ np.array([1.0, 1.0, 0])
    tags = [dict(pattern=np.zeros((1, 1), np.uint8), R=R, t=base + R @ np.array([dx, dy, 0]), margin=0.0, black=0, white=255)
            for dx, dy in ((0, 0), (1, 1))]
    img, truth = synth.render_scene(W, H, K, tags, background=255, supersample=8)
    junction = np.asarray(truth["tags"][0]["corners"])[2]  # BR of the first = TL of the second
    assert np.allclose(junction, np.asarray(truth["tags"][1]["corners"])[0])
    gray = cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)
    p = np.round(junction).astype(np.float32).reshape(1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 100, 1e-4)
    got = cv2.cornerSubPix(gray, p, (7, 7), (-1, -1), crit).reshape(2)
    assert np.linalg.norm(got - junction) < 0.05, (got, junction)


def test_lighting_gradient_and_noise_levels():
    R, t = np.eye(3), np.array([-0.5, -0.5, 2.0])
    white_sheet = dict(pattern=np.full((1, 1), 255, np.uint8), R=R, t=t, margin=0.0, black=0, white=200)
    img, truth = synth.render_scene(W, H, K, [white_sheet], background=0, lighting=(0.5, 1.0), seed=3)
    c = np.asarray(truth["tags"][0]["corners"])
    x0, y0 = np.ceil(c.min(axis=0)).astype(int) + 1
    x1, y1 = np.floor(c.max(axis=0)).astype(int) - 1
    sheet = img[y0:y1, x0:x1, 0].astype(float)
    assert abs(sheet.min() - 100) <= 3 and abs(sheet.max() - 200) <= 3
    clean, _ = synth.render_scene(W, H, K, [], background=128, seed=1)
    noisy, _ = synth.render_scene(W, H, K, [], background=128, noise_sigma=6.0, seed=1)
    assert abs((noisy.astype(float) - clean).std() - 6.0) < 0.2


def test_degradations_change_the_image_and_jpeg_round_trips():
    R, t = rot(0.2, 0.1, 0.3), np.array([-0.47, -0.52, 3.1])  # not aligned with JPEG's 8x8 blocks
    tags = [dict(id=3, R=R, t=t)]
    base, _ = synth.render_scene(W, H, K, tags, background=128, seed=0)
    for kw in (dict(gaussian_blur=1.5), dict(motion_blur=(9, 30)), dict(jpeg_quality=60)):
        img, truth = synth.render_scene(W, H, K, tags, background=128, seed=0, **kw)
        assert img.shape == (H, W, 3) and img.dtype == np.uint8
        diff = np.abs(img.astype(float) - base)
        assert 0.05 < diff.mean() < 20 and diff.max() >= 5, kw


def test_seed_determinism():
    a = list(synth.make_dataset("hard", 2, seed=5, size=(320, 240)))
    b = list(synth.make_dataset("hard", 2, seed=5, size=(320, 240)))
    c = list(synth.make_dataset("hard", 2, seed=6, size=(320, 240)))
    for (ia, ta), (ib, tb) in zip(a, b):
        assert np.array_equal(ia, ib)
        assert json.dumps(synth.truth_to_json(ta)) == json.dumps(synth.truth_to_json(tb))
    assert not np.array_equal(a[0][0], c[0][0])
    # Frame i depends on (seed, i) only.
    one = list(synth.make_dataset("hard", 2, seed=5, size=(320, 240)))[1]
    assert np.array_equal(one[0], a[1][0])


def test_random_tag_pose_meets_its_constraints():
    rng = np.random.default_rng(0)
    for _ in range(40):
        R, t = synth.random_tag_pose(K, W, H, (30, 200), 55, rng)
        Hm = synth.tag_homography(K, R, t)
        c = synth.tag_corners(Hm)
        side_px = math.sqrt(poly_area_centroid(c)[0])
        assert 30 * 0.999 <= side_px <= 200 * 1.001
        assert c.min() >= 2 and c[:, 0].max() <= W - 3 and c[:, 1].max() <= H - 3
        centre = R @ np.array([0.5, 0.5, 0]) + t
        tilt = math.degrees(math.acos(abs(R[:, 2] @ centre) / np.linalg.norm(centre)))
        assert tilt <= 55 + 1e-6
        assert np.allclose(R @ R.T, np.eye(3)) and np.linalg.det(R) > 0
    with pytest.raises(ValueError, match="could not place|cannot fit"):
        synth.random_tag_pose(K, W, H, (900, 1000), 10, rng)
    with pytest.raises(ValueError, match="side_px_range"):
        synth.random_tag_pose(K, W, H, (50, 10), 10, rng)
    with pytest.raises(ValueError, match="tilt"):
        synth.random_tag_pose(K, W, H, (10, 50), 95, rng)


PROMISES = {
    "standard": dict(px=(40, 400), tilt=60, n=1, size=(1280, 720)),
    "hard": dict(px=(14, 40), tilt=40, n=1, size=(1280, 720)),
    "hard_tilted": dict(px=(14, 40), tilt=60, n=1, size=(1280, 720)),
    "motion": dict(px=(40, 400), tilt=60, n=1, size=(1280, 720)),
    "lighting": dict(px=(40, 400), tilt=60, n=1, size=(1280, 720)),
    "multi": dict(px=(40, 300), tilt=60, n=3, size=(1920, 1080)),
    "decoys": dict(px=None, tilt=None, n=0, size=(1280, 720)),
    "cut": dict(px=(60, 400), tilt=60, n=1, size=(1280, 720)),
    "occluded": dict(px=(50, 300), tilt=55, n=1, size=(1280, 720)),
}


@pytest.mark.parametrize("preset", list(PROMISES))
def test_presets_deliver_what_they_promise(preset):
    pr = PROMISES[preset]
    for img, truth in synth.make_dataset(preset, 3, seed=11):
        w, h = pr["size"]
        assert img.shape == (h, w, 3) and img.dtype == np.uint8
        assert truth["preset"] == preset and len(truth["tags"]) == pr["n"]
        assert np.allclose(truth["K"], tagsight.default_camera(w, h))
        for tag in truth["tags"]:
            c = np.asarray(tag["corners"])
            assert pr["px"][0] * 0.999 <= tag["side_px"] <= pr["px"][1] * 1.001
            assert 0 < tag["min_edge_px"] <= 1.0001 * np.linalg.norm(c[1] - c[0])
            assert tag["tilt_deg"] <= pr["tilt"] + 1e-6
            inside = c.min() >= 0 and c[:, 0].max() <= w - 1 and c[:, 1].max() <= h - 1
            assert inside == tag["inside"] == (preset != "cut")
            if preset == "cut":
                centre = tag["homography"] @ np.array([0.5, 0.5, 1.0])
                cx, cy = centre[:2] / centre[2]
                assert 0 <= cx <= w - 1 and 0 <= cy <= h - 1
            assert 0 <= tag["id"] <= 15
        if preset.startswith("hard"):
            assert truth["gaussian_blur"] <= 1.5 and truth["noise_sigma"] <= 8 and 60 <= truth["jpeg_quality"] <= 95
        if preset == "motion":
            assert 0 <= truth["motion_blur"][0] <= 9
        if preset == "lighting":
            lo, hi = truth["lighting"]
            assert 0.45 <= lo <= 0.6 and hi == 1.0
        if preset == "multi":
            ids = [t["id"] for t in truth["tags"]]
            assert len(set(ids)) == 3
            boxes = [(np.asarray(t["corners"]).min(0), np.asarray(t["corners"]).max(0)) for t in truth["tags"]]
            for i in range(3):
                for j in range(i + 1, 3):
                    (a0, a1), (b0, b1) = boxes[i], boxes[j]
                    assert not (np.all(a0 <= b1) and np.all(b0 <= a1)), "tags overlap"
        if preset == "decoys":
            assert 2 <= len(truth["decoys"]) <= 5
            assert all(d["kind"] in synth.DECOY_KINDS for d in truth["decoys"])


def test_decoy_patterns_are_never_course_tags():
    rng = np.random.default_rng(2)
    valid = set()
    for i in range(16):
        p = synth.tag_pattern(i) > 127
        for k in range(4):
            valid.add(np.rot90(p, k).tobytes())
    for _ in range(300):
        c = synth.decoy_pattern("random_cells", rng)
        assert c.shape == (8, 8)
        assert (c > 127).tobytes() not in valid
        assert not c[0].any() and not c[:, 0].any()  # the outer border stays black
    blank = synth.decoy_pattern("blank_frame", rng)
    assert blank[blank.shape[0] // 2, blank.shape[1] // 2] == 255 and blank[0, 0] == 0
    for kind in ("apriltag", "aruco"):
        m = synth.decoy_pattern(kind, rng)
        assert m.shape == (8, 8) and not m[0].any() and not m[-1].any()
    with pytest.raises(ValueError, match="unknown decoy"):
        synth.decoy_pattern("zebra", rng)
    img, truth = synth.render_scene(W, H, K, [], decoys=["blank_frame", "checker"], background=128, seed=1)
    assert [d["kind"] for d in truth["decoys"]] == ["blank_frame", "checker"] and not truth["tags"]
    assert (img != 128).any()


def test_backgrounds():
    rng = np.random.default_rng(0)
    for kind in synth.BACKGROUND_KINDS:
        b = synth.make_background(200, 150, kind, rng)
        assert b.shape == (150, 200, 3) and b.dtype == np.uint8
        if kind != "plain":
            assert b.std() > 5, kind
    photo = np.zeros((50, 70, 3), np.uint8)
    img, _ = synth.render_scene(W, H, K, [], background=photo)
    assert img.shape == (H, W, 3)
    with pytest.raises(ValueError, match="unknown background"):
        synth.make_background(10, 10, "lava")


def test_render_scene_rejects_bad_arguments():
    R, t = np.eye(3), np.array([0, 0, 3.0])
    good = dict(id=1, R=R, t=t)
    bad_calls = [
        (ValueError, "shape", dict(K=np.eye(2))),
        (ValueError, "upper triangular", dict(K=-K)),
        (ValueError, "0..15", dict(tags=[dict(good, id=16)])),
        (ValueError, "exactly one", dict(tags=[dict(R=R, t=t)])),
        (ValueError, "no 'R'", dict(tags=[dict(id=1, t=t)])),
        (ValueError, "rotation", dict(tags=[dict(good, R=2 * R)])),
        (ValueError, "margin", dict(tags=[dict(good, margin=-1)])),
        (TypeError, "list of dicts", dict(tags=good)),
        (TypeError, "dict", dict(tags=[5])),
        (ValueError, "supersample", dict(supersample=0)),
        (ValueError, "jpeg_quality", dict(jpeg_quality=0)),
        (ValueError, "gaussian_blur", dict(gaussian_blur=-1)),
        (ValueError, "motion_blur", dict(motion_blur=5)),
        (ValueError, "noise_sigma", dict(noise_sigma=-2)),
        (ValueError, "lighting", dict(lighting=(0.5,))),
        (ValueError, "image size", dict(width=4)),
        (TypeError, "background", dict(background=[1, 2])),
    ]
    for exc, msg, kw in bad_calls:
        args = dict(width=W, height=H, K=K, tags=[good])
        args.update(kw)
        with pytest.raises(exc, match=msg):
            synth.render_scene(**args)
    with pytest.raises(ValueError, match="unknown preset"):
        list(synth.make_dataset("nope", 1))
    with pytest.raises(ValueError, match="non-negative"):
        list(synth.make_dataset("standard", -1))


def test_write_dataset_images_and_video(tmp_path):
    p = synth.write_dataset(tmp_path / "imgs", "standard", 2, seed=1, size=(320, 240))
    meta = json.loads(p.read_text())
    assert meta["n"] == 2 and len(meta["frames"]) == 2 and meta["width"] == 320
    from PIL import Image

    for fr in meta["frames"]:
        im = np.asarray(Image.open(tmp_path / "imgs" / fr["file"]))
        assert im.shape == (240, 320, 3)
        assert len(fr["tags"][0]["corners"]) == 4
    # The PNG holds exactly the rendered pixels.
    img0, _ = next(synth.make_dataset("standard", 1, seed=1, size=(320, 240)))
    assert np.array_equal(np.asarray(Image.open(tmp_path / "imgs" / "000000.png"))[:, :, ::-1], img0)
    p = synth.write_dataset(tmp_path / "vid", "motion", 3, seed=2, video=True, size=(320, 240))
    lines = p.read_text().splitlines()
    assert [json.loads(s)["frame"] for s in lines] == [0, 1, 2]
    import av

    with av.open(str(tmp_path / "vid" / "video.mp4")) as c:
        frames = [f.to_ndarray(format="bgr24") for f in c.decode(video=0)]
        assert c.streams.video[0].codec_context.name == "h264"
    assert len(frames) == 3 and frames[0].shape == (240, 320, 3)


def test_cli(tmp_path):
    run = lambda *a: subprocess.run([sys.executable, "-m", "tagsight", "synth", *a], capture_output=True, text=True)
    r = run("-o", str(tmp_path / "o"), "--preset", "decoys", "-n", "2", "--size", "320x240", "--seed", "3")
    assert r.returncode == 0, r.stderr
    assert len(json.loads((tmp_path / "o" / "truth.json").read_text())["frames"]) == 2
    r = run("-o", str(tmp_path / "x"), "--preset", "nope")
    assert r.returncode == 2 and "unknown preset" in r.stderr and "Traceback" not in r.stderr
    r = run("-o", str(tmp_path / "x"), "--size", "big")
    assert r.returncode == 2 and "--size" in r.stderr
    r = run("-o", str(tmp_path / "x"), "-n", "0")
    assert r.returncode == 2 and "-n" in r.stderr


def test_handheld_sequence_is_smooth_and_keeps_the_tag_in_view():
    frames = list(synth.handheld_sequence(12, 640, 360, seed=4))
    assert len(frames) == 12
    prev = None
    for i, (img, truth) in enumerate(frames):
        assert img.shape == (360, 640, 3) and truth["frame"] == i
        tag = truth["tags"][0]
        c = np.asarray(tag["corners"])
        assert tag["id"] == 15
        assert c.min() >= 0 and c[:, 0].max() < 640 and c[:, 1].max() < 360
        if prev is not None:
            assert np.abs(c - prev).max() < 25  # smooth: a few px per frame at 30 fps
        prev = c
    poses = synth.camera_path(90, seed=1)
    t = np.array([p[1] for p in poses])
    assert np.all(t[:, 2] > 1.5)  # always in front, at a sane distance
    assert np.abs(np.diff(t, 2, axis=0)).max() < 0.05  # smooth: small second differences


def test_handheld_clip_renders_as_many_as_keep_every_streak_continuous():
    """Each frame averages renders spread over the shutter; their number follows the fastest tag corner, so
    that no corner steps more than max_substep px between two renders (a fixed 3 left the second tag, which
    moves up to 54 px a frame on the 1080p two-tag clip, as three copies of each edge)."""
    n, shutter = 6, 0.5
    for max_substep in (1.0, 2.0):
        out = list(synth.handheld_clip(n, 480, 270, seed=2, tags=2, max_substep=max_substep, noise_sigma=0.0))
        corners = [np.array([t["corners"] for t in truth["tags"]]) for _, truth in out]
        for i in range(1, n - 1):
            renders = out[i][1]["renders"]
            assert renders % 2 == 1 and 3 <= renders <= 17, renders
            # The fastest corner's path over the shutter, from the truth of the frames on either side.
            travel = shutter * np.linalg.norm(corners[i + 1] - corners[i - 1], axis=-1).max() / 2
            assert travel > 2.5 * max_substep  # the premise: more than the minimum 3 renders are needed
            assert travel / (renders - 1) <= 1.25 * max_substep, (max_substep, i, travel, renders)
            assert renders <= travel / max_substep + 4  # and not many more than needed
    # With steps allowed as large as the motion, the minimum number of renders.
    out = list(synth.handheld_clip(2, 480, 270, seed=2, tags=2, max_substep=1000.0, noise_sigma=0.0))
    assert [truth["renders"] for _, truth in out] == [3, 3]
    with pytest.raises(ValueError, match="max_substep"):
        next(synth.handheld_clip(1, 480, 270, max_substep=0))


def test_template_image_has_an_up():
    tpl = synth.make_template_image(256)
    assert tpl.shape == (256, 256, 3) and tpl.dtype == np.uint8
    assert np.abs(tpl.astype(float) - tpl[::-1].astype(float)).mean() > 20  # not symmetric top/bottom
    assert tpl.std() > 30
    with pytest.raises(ValueError):
        synth.make_template_image(3)


def test_same_scenes_with_peer_markers():
    a = list(synth.make_dataset("standard", 2, seed=9, size=(480, 360)))
    b = list(synth.make_dataset("standard", 2, seed=9, size=(480, 360), marker="tag36h11"))
    for (ia, ta), (ib, tb) in zip(a, b):
        assert tb["marker"] == "tag36h11"
        ca, cb = np.asarray(ta["tags"][0]["corners"]), np.asarray(tb["tags"][0]["corners"])
        assert np.array_equal(ca, cb) and ta["tags"][0]["id"] == tb["tags"][0]["id"]
        # Identical outside the tag's black square (same background, paper, noise), different inside.
        outside = ~_mask(cb, ia.shape, 4.0)  # beyond the blur kernel
        assert np.array_equal(ia[outside], ib[outside])
        assert not np.array_equal(ia, ib)
    with pytest.raises(ValueError, match="unknown marker"):
        list(synth.make_dataset("standard", 1, marker="qr"))


def _mask(corners, shape, grow):
    m = np.zeros(shape[:2], np.uint8)
    c = np.asarray(corners, float)
    centre = c.mean(axis=0)
    d = c - centre
    c2 = centre + d * (1 + grow / np.linalg.norm(d, axis=1, keepdims=True))
    cv2.fillConvexPoly(m, np.round(c2 * 16).astype(np.int32), 1, shift=4)
    return m.astype(bool)


def test_apriltag_finds_rendered_tag36h11_corners_at_the_truth():
    # An external oracle for the corner convention: AprilTag 3 (pupil-apriltags, no decimation) on
    # clean renders of tag36h11 lands on the truth corners (after its +0.5 px origin shift).
    pytest.importorskip("pupil_apriltags")
    from tagsight.peers import apriltag_detector  # a destructor that does not corrupt the heap

    det = apriltag_detector(families="tag36h11", nthreads=1, quad_decimate=1.0, refine_edges=True)
    rng = np.random.default_rng(12)
    errs = []
    for k in range(6):
        R, t = synth.random_tag_pose(K, W, H, (80, 250), 45, rng)
        img, truth = synth.render_scene(W, H, K, [dict(pattern=synth.tag36h11_pattern(k), id=k, R=R, t=t, margin=0.3)],
                                        background="noise", seed=k)
        found = [d for d in det.detect(cv2.cvtColor(img, cv2.COLOR_BGR2GRAY)) if d.tag_id == k]
        assert len(found) == 1
        c = np.asarray(truth["tags"][0]["corners"])
        d = found[0].corners - 0.5
        errs.append(min(np.abs(np.roll(dd, s, axis=0) - c).max() for dd in (d, d[::-1]) for s in range(4)))
    assert np.median(errs) < 0.1 and max(errs) < 0.25, errs
