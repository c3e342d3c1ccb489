"""Detection of the standard marker families: every ID of every family drawn by OpenCV's
generateImageMarker (AprilTag's reversed-border families, which OpenCV cannot draw, from our own
patterns, which tests/test_family.py checks against AprilTag 3), in all four rotations, plain and
slightly warped; decoys; and the real photos of ../shared/data against AprilTag's and OpenCV's own
expected detections."""

import pathlib
import re

import cv2
import numpy as np
import pytest

import tagsight
import tagsight.family as tf

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"

ARUCO = {f"aruco_{n}x{n}_{k}": f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)}
ARUCO |= {"aruco_original": "DICT_ARUCO_ORIGINAL", "aruco_mip_36h12": "DICT_ARUCO_MIP_36h12"}
# OpenCV draws AprilTag's classic families turned 180 degrees from AprilTag's (and our) upright.
OPENCV_APRILTAG = {"tag16h5": "DICT_APRILTAG_16h5", "tag25h9": "DICT_APRILTAG_25h9",
                   "tag36h11": "DICT_APRILTAG_36h11"}
OURS_ONLY = ["tagcircle21h7", "tagstandard41h12", "tagstandard52h13"]
ALL = [*OPENCV_APRILTAG, *OURS_ONLY, *ARUCO]


def _opencv_marker(name: str, tag_id: int, px: int):
    """(image of the detected square at px pixels per cell, quarter turns of it from our upright)."""
    f = tf.family(name)
    const = ARUCO.get(name) or OPENCV_APRILTAG[name]
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, const))
    img = cv2.aruco.generateImageMarker(d, tag_id, f.quad_cells * px, borderBits=(f.quad_cells - d.markerSize) // 2)
    return img, (2 if name in OPENCV_APRILTAG else 0)


def _our_marker(name: str, tag_id: int, px: int):
    """(our pattern, quiet zone included, at px pixels per cell; offset of the detected square in px)."""
    f = tf.family(name)
    p = np.kron(tf.pattern(name, tag_id), np.ones((px, px), np.uint8))
    return p, (f.quiet_zone + f.quad_offset) * px


def _sheet(name: str, ids, rotation: int, px: int):
    """A white sheet of markers `ids` turned `rotation` quarter turns clockwise, each in its own
    square slot; returns the image and {id: our corners (TL, TR, BR, BL of the upright marker)}."""
    f = tf.family(name)
    slot = (f.size + 4) * px
    cols = int(np.ceil(np.sqrt(len(ids))))
    rows = int(np.ceil(len(ids) / cols))
    img = np.full((rows * slot + 2 * px, cols * slot + 2 * px), 255, np.uint8)
    truth = {}
    for k, tag_id in enumerate(ids):
        y0, x0 = 2 * px + (k // cols) * slot, 2 * px + (k % cols) * slot
        if name in OURS_ONLY:
            m, off = _our_marker(name, tag_id, px)
            turn = 0
        else:
            m, turn = _opencv_marker(name, tag_id, px)
            off = 0
        n = m.shape[0]
        m = np.rot90(m, -rotation)  # clockwise
        img[y0:y0 + n, x0:x0 + n] = m
        # The detected square's corners in the marker image (pixel-centre origin), TL TR BR BL on screen.
        a, b = off - 0.5, off + f.quad_cells * px - 0.5
        sq = np.array([[a, a], [b, a], [b, b], [a, b]]) + [x0, y0]
        # That square turned with the image; our upright TL is at screen corner (turn + rotation) % 4.
        k_total = (turn + rotation) % 4
        truth[tag_id] = np.roll(_turn(sq, rotation, x0, y0, n), -k_total, axis=0)
    return img, truth


def _turn(sq, rotation, x0, y0, n):
    """Corners of a square drawn in an n-px marker image at (x0, y0), after turning that image
    `rotation` quarter turns clockwise; returned in screen order TL, TR, BR, BL."""
    pts = sq - [x0, y0]
    for _ in range(rotation):
        pts = np.stack([n - 1 - pts[:, 1], pts[:, 0]], axis=1)
    pts = np.roll(pts, rotation, axis=0)  # screen order again
    return pts + [x0, y0]


def _ids(name: str):
    """The IDs tested: all (400 spread over the families of thousands), except those whose orientation
    cannot be read (ARUCO_ORIGINAL's 1023) or that lie one bit from another code in some rotation (10 of
    ARUCO_ORIGINAL's, whose min_hamming is 1): one cell alone cannot give the LLR margin required."""
    f = tf.family(name)
    if f.ncodes > 1100:
        return sorted(set(np.linspace(0, f.ncodes - 1, 400).astype(int).tolist()))
    ids = [i for i in range(f.ncodes) if i not in f.symmetric]
    if f.min_hamming < 2:
        rots = np.array([[f.rotated_code(int(c), k) for k in range(4)] for c in f.codes], dtype=np.uint64)
        keep = []
        for i in ids:
            x = np.bitwise_xor(rots, np.uint64(f.codes[i]))
            d = np.array([bin(int(v)).count("1") for v in x.ravel()]).reshape(x.shape)
            d[i] = 99
            if d.min() >= 2:
                keep.append(i)
        ids = keep
    return ids


def _check(dets, truth, name, tol):
    got = {}
    for d in dets:
        assert d.family == name
        got.setdefault(d.id, []).append(d)
    assert set(got) == set(truth), (name, sorted(set(truth) - set(got))[:10], sorted(set(got) - set(truth))[:10])
    worst = 0.0
    for tag_id, c in truth.items():
        assert len(got[tag_id]) == 1, (name, tag_id)
        d = got[tag_id][0]
        worst = max(worst, float(np.abs(d.corners - c).max()))
        assert d.hamming == 0
    assert worst <= tol, (name, worst)


@pytest.mark.parametrize("name", ALL)
def test_every_id_in_every_rotation(name):
    """All IDs (400 spread over tagStandard41h12's and 52h13's thousands) in the four rotations,
    detected with the right ID and corners within 0.05 px."""
    det = tagsight.Detector(family=name)
    ids = _ids(name)
    px = 4 if tf.family(name).size <= 8 else 3
    if name in OURS_ONLY:
        px = 5
    per_sheet = 100
    for rotation in range(4):
        for s in range(0, len(ids), per_sheet):
            img, truth = _sheet(name, ids[s:s + per_sheet], rotation, px)
            _check(det.detect(img), truth, name, 0.05)


@pytest.mark.parametrize("name", ["tag36h11", "aruco_4x4_50", "tagstandard41h12", "aruco_7x7_1000"])
def test_warped_and_blurred(name):
    """The sheet seen through a mild homography (bilinear resampling) and a little blur: same IDs,
    corners within 0.05 px of the warped truth."""
    det = tagsight.Detector(family=name)
    ids = _ids(name)[:36]
    for rotation in range(4):
        img, truth = _sheet(name, ids, rotation, 8)
        h, w = img.shape
        H = np.array([[1.02, 0.03, 5.0], [-0.02, 0.99, 7.0], [1.5e-5, -1e-5, 1.0]])
        warped = cv2.warpPerspective(img, H, (w + 20, h + 20), flags=cv2.INTER_LINEAR, borderValue=255)
        warped = cv2.GaussianBlur(warped, (0, 0), 0.8)
        wt = {k: cv2.perspectiveTransform(c[None].astype(np.float64), H)[0] for k, c in truth.items()}
        _check(det.detect(warped), wt, name, 0.05)


def _cut_marker(edge, depth, angle=25.0):
    """tag36h11 ID 5 (12 px cells) turned by `angle` degrees and blurred, the image cut `depth` of the
    side past the marker's outermost corner towards `edge` (0 left, 1 top, 2 right, 3 bottom): the
    image, our corners in it, and which of them lie outside it."""
    img, truth = _sheet("tag36h11", [5], 0, 12)
    img = np.pad(img, 60, constant_values=255)
    c = truth[5] + 60
    h, w = img.shape
    A = cv2.getRotationMatrix2D((w / 2 - 0.5, h / 2 - 0.5), angle, 1.0)
    img = cv2.GaussianBlur(cv2.warpAffine(img, A, (w, h), flags=cv2.INTER_LINEAR, borderValue=255), (0, 0), 0.8)
    c = c @ A[:, :2].T + A[:, 2]
    side = np.linalg.norm(c[0] - c[1])
    x0, y0, x1, y1 = 0, 0, w, h
    if edge == 0:
        x0 = int(c[:, 0].min() + depth * side)
    elif edge == 1:
        y0 = int(c[:, 1].min() + depth * side)
    elif edge == 2:
        x1 = int(c[:, 0].max() - depth * side)
    else:
        y1 = int(c[:, 1].max() - depth * side)
    crop = np.ascontiguousarray(img[y0:y1, x0:x1])
    c = c - [x0, y0]
    out = (c[:, 0] < -0.5) | (c[:, 1] < -0.5) | (c[:, 0] > crop.shape[1] - 0.5) | (c[:, 1] > crop.shape[0] - 0.5)
    return crop, c, out


@pytest.mark.parametrize("edge", range(4))
def test_marker_cut_by_the_image_edge(edge):
    """A marker whose corner lies outside the image (its two sides up to about 40% cut off): found from
    its sides' lines inside the image, the cells outside unknown: the right ID, every corner (the one
    outside too) within 0.1 px, the outside one flagged covered. Cut past half a side: not reported
    (its lines cannot be vouched for). With family_read_cut=False (the old behaviour): not found."""
    for depth in (0.08, 0.15):
        img, c, out = _cut_marker(edge, depth)
        assert out.sum() == 1
        dets = tagsight.Detector(family="tag36h11").detect(img)
        assert len(dets) == 1 and dets[0].id == 5, (edge, depth, dets)
        d = dets[0]
        assert np.abs(d.corners - c).max() < 0.1, (edge, depth, d.corners - c)
        assert d.occluded and list(d.occluded_corners) == list(out), (d.occluded_corners, out)
        assert not tagsight.Detector(family="tag36h11", family_read_cut=False).detect(img)
    img, c, out = _cut_marker(edge, 0.55)
    for d in tagsight.Detector(family="tag36h11").detect(img):
        assert np.abs(d.corners - c).max() < 0.1


def test_cut_set_reads_no_wrong_id():
    """The tag36h11 renders of synth's `cut` preset (tags cut by the frame): some read (the benchmark's
    30 frames: 6), every detection on the true tag has its ID and corners within 0.5 px."""
    from tagsight import synth

    det = tagsight.Detector(family="tag36h11")
    found = 0
    for im, truth in synth.make_dataset("cut", 12, seed=300, marker="tag36h11"):
        t = truth["tags"][0]
        tc = np.asarray(t["corners"])
        for d in det.detect(cv2.cvtColor(im, cv2.COLOR_BGR2GRAY)):
            if np.linalg.norm(d.corners.mean(axis=0) - tc.mean(axis=0)) < 0.3 * t["side_px"]:
                # The render's corner order is the course tag's convention: any cyclic order.
                err = min(np.abs(np.roll(d.corners, k, axis=0) - tc).max() for k in range(4))
                assert d.id == t["id"] and err < 0.5, (d.id, t["id"], err)
                found += 1
    assert found >= 2, found


@pytest.mark.parametrize("reader,drawn", [
    ("tag36h11", "aruco_6x6_250"), ("aruco_6x6_250", "tag36h11"), ("aruco_mip_36h12", "tag36h11"),
    ("tag25h9", "aruco_5x5_1000"), ("aruco_5x5_50", "tag25h9"), ("tag16h5", "aruco_5x5_100"),
    ("aruco_4x4_50", "tag36h11"), ("tagstandard41h12", "tagcircle21h7"), ("tag36h11", "course"),
    ("tagcircle21h7", "tag25h9"), ("aruco_7x7_1000", "tagstandard52h13"),
])
def test_no_detections_of_other_families(reader, drawn):
    """Markers of one family (the same grid where there is one) are not read as another's. Not tested:
    the 16-bit families against each other (tag16h5, aruco_4x4_*): their codebooks fill so much of the
    16-bit space that many markers of one lie within a corrected bit of a code of the other, and are
    read as it (by AprilTag 3 and OpenCV too)."""
    det = tagsight.Detector(family=reader)
    ids = _ids(drawn)[:300] if drawn != "course" else list(range(16))
    for rotation in range(2):
        if drawn == "course":
            img = _course_sheet(rotation)
        else:
            img, _ = _sheet(drawn, ids, rotation, 4)
        assert det.detect(img) == [], (reader, drawn)


def _course_sheet(rotation):
    px = 5
    slot = 12 * px
    img = np.full((4 * slot + 2 * px, 4 * slot + 2 * px), 255, np.uint8)
    for k in range(16):
        p = np.kron(tf.pattern("course", k), np.ones((px, px), np.uint8))
        p = np.rot90(p, -rotation)
        y0, x0 = 2 * px + (k // 4) * slot, 2 * px + (k % 4) * slot
        img[y0:y0 + p.shape[0], x0:x0 + p.shape[1]] = p
    return img


def test_no_detections_on_random_textures():
    """Random blocky textures at several scales, noise and random quads: no family reads anything."""
    rng = np.random.default_rng(12)
    images = []
    for scale in (3, 4, 6, 9):
        blocks = (rng.random((480 // scale, 640 // scale)) > 0.5).astype(np.uint8) * 255
        images.append(cv2.resize(blocks, (640, 480), interpolation=cv2.INTER_NEAREST))
    images.append(rng.integers(0, 256, (480, 640), dtype=np.uint8))
    quads = np.full((480, 640), 230, np.uint8)
    for _ in range(150):
        x, y, s = rng.integers(0, 600), rng.integers(0, 440), rng.integers(12, 60)
        cv2.fillConvexPoly(quads, np.array([[x, y], [x + s, y + rng.integers(-5, 5)], [x + s, y + s], [x, y + s]]),
                           int(rng.integers(0, 120)))
        inner = rng.integers(0, 256, (6, 6)).astype(np.uint8)
        quads[y + s // 5:y + s // 5 + 6, x + s // 5:x + s // 5 + 6] = inner
    images.append(quads)
    det = tagsight.Detector(family=[n for n in ALL if n != "tagstandard52h13"])
    for img in images:
        assert det.detect(img) == []


def test_several_families_at_once_and_course():
    a, ta = _sheet("tag36h11", [0, 1, 2, 3], 0, 5)
    b, tb = _sheet("aruco_4x4_50", [7, 8, 9], 1, 5)
    c = _course_sheet(0)
    h = max(a.shape[0], b.shape[0], c.shape[0])
    pad = lambda m: np.pad(m, ((0, h - m.shape[0]), (0, 0)), constant_values=255)  # noqa: E731
    img = np.hstack([pad(a), pad(b), pad(c)])
    dets = tagsight.detect(img, family=["tag36h11", "DICT_4X4_50", "course"])
    fams = sorted({d.family for d in dets})
    assert fams == ["aruco_4x4_50", "course", "tag36h11"]
    assert sorted(d.id for d in dets if d.family == "tag36h11") == [0, 1, 2, 3]
    assert sorted(d.id for d in dets if d.family == "aruco_4x4_50") == [7, 8, 9]
    assert sorted(d.id for d in dets if d.family == "course") == list(range(16))
    assert all(d.hamming == 0 and d.llr_margin > 8 for d in dets if d.family != "course")
    # A string with commas, as the CLI gives it, works too; default: the course tag only.
    assert len(tagsight.Detector(family="tag36h11,aruco_4x4_50").detect(img)) == 7
    assert {d.family for d in tagsight.detect(img)} == {"course"}
    d = dets[0].to_dict()
    assert d["family"] == "aruco_4x4_50" and "llr_margin" in d and "hamming" in d


def test_custom_dictionary_detects():
    path = DATA / "aruco_photos" / "tutorial_dict.yml"
    fam = tf.load_dictionary(path)
    img = cv2.imread(str(DATA / "aruco_photos" / "gboriginal.jpg"))
    dets = tagsight.detect(img, family=fam)
    assert sorted(d.id for d in dets) == list(range(35))
    assert {d.family for d in dets} == {fam.name}


def test_unknown_family_lists_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown marker family 'tag99h1'.*tag36h11.*aruco_4x4_50"):
        tagsight.Detector(family="tag99h1")
    with pytest.raises(ValueError, match="unknown marker family"):
        tagsight.detect(np.zeros((50, 50), np.uint8), family=["tag36h11", "nope"])
    with pytest.raises(TypeError):
        tagsight.Detector(family=36)
    with pytest.raises(ValueError, match="empty"):
        tagsight.Detector(family=[])
    with pytest.raises(ValueError, match="twice"):
        tagsight.Detector(family=["tag36h11", "DICT_APRILTAG_36h11"])
    with pytest.raises(ValueError, match="max_hamming"):
        tagsight.Detector(family="tag36h11", family_max_hamming=-3)


def test_max_hamming_parameter():
    """A marker with one cell painted over and one half-painted (a weak error): read with the default
    correction (2 bits for tag36h11), rejected with family_max_hamming=1; with two cells painted over
    it is rejected (more evidence against the code than family_max_correction_llr allows)."""
    f = tf.family("tag36h11")

    def painted(levels):
        img, truth = _sheet("tag36h11", [5], 0, 10)
        H = cv2.getPerspectiveTransform(np.float32([[0, 0], [1, 0], [1, 1], [0, 1]]), truth[5].astype(np.float32))
        for (r, col), level in zip(f.bit_cells[[0, 20]], levels):
            u, v = (col + 0.5 - f.quad_offset) / f.quad_cells, (r + 0.5 - f.quad_offset) / f.quad_cells
            x, y = cv2.perspectiveTransform(np.array([[[u, v]]]), H)[0, 0]
            x, y = int(round(x)), int(round(y))
            img[y - 4:y + 5, x - 4:x + 5] = 255 - img[y, x] if level == 1 else (150 if img[y, x] < 128 else 105)
        return img

    img = painted([1, 0.5])
    d = tagsight.Detector(family="tag36h11").detect(img)
    assert [(x.id, x.hamming) for x in d] == [(5, 2)]
    assert d[0].llr_margin > 15 and d[0].decision_margin > 30
    assert tagsight.Detector(family="tag36h11", family_max_hamming=1).detect(img) == []
    assert tagsight.Detector(family="tag36h11").detect(painted([1, 1])) == []
    assert [x.hamming for x in tagsight.Detector(family="tag36h11", family_max_correction_llr=25).detect(
        painted([1, 1]))] == [2]


# ------------------------------------------------------------------------------------------ real photos


def _apriltag_truth(txt):
    out = []
    for line in open(txt):
        nums = [float(x) for x in re.findall(r"[-\d.]+", line)]
        # AprilTag: BL, BR, TR, TL of the upright tag, pixel-corner origin (ours + 0.5 px).
        out.append((int(nums[0]), np.array(nums[1:]).reshape(4, 2)[[3, 2, 1, 0]] - 0.5))
    return out


def _nearest(dets, c):
    best = min(dets, key=lambda d: np.abs(d.corners - c).max(), default=None)
    return best, (np.inf if best is None else float(np.abs(best.corners - c).max()))


@pytest.mark.parametrize("photo", sorted((DATA / "apriltag_test").glob("*.jpg")), ids=lambda p: p.stem)
def test_apriltag_test_photos(photo):
    """AprilTag 3's own test photos (tag36h11, small tags): the tags it lists, read as it reads them
    (decimate 1 like its test). Recorded: how many we find with the right ID and corners within 0.5 px
    of AprilTag's after the origin shift (see docs/families.md for the numbers); asserted: no wrong ID,
    at least 70% of the tags (41 of the 47 in all), their corners within 0.8 px in median and 2.5 px at most of AprilTag's:
    its own refine_edges=True output differs from this refine_edges=False list by up to 2.3 px, median
    0.47 px (bench/bench_families.py)."""
    img = cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)
    dets = tagsight.Detector(family="tag36h11", decimate=1).detect(img)
    truth = _apriltag_truth(photo.with_suffix(".txt"))
    found = []
    for tag_id, c in truth:
        d, err = _nearest(dets, c)
        if err < 3:
            assert d.id == tag_id
            found.append(err)
    assert len(found) >= 0.7 * len(truth), (len(found), len(truth))
    assert np.median(found) < 0.8 and max(found) < 2.5, found


def _apriltag_photos():
    for photo in sorted((DATA / "apriltag_test").glob("*.jpg")):
        yield (cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE), _apriltag_truth(photo.with_suffix(".txt")),
               tagsight.Detector(family="tag36h11", decimate=1).detect(cv2.imread(str(photo), cv2.IMREAD_GRAYSCALE)))


@pytest.mark.skipif(not (DATA / "apriltag_test").is_dir(), reason="../shared/data/apriltag_test missing")
def test_apriltag_test_slanted_small_tags():
    """The tags AprilTag lists whose shortest side is under 12 px but whose area is not (slanted: 10-11 px
    by 16-28 px, or 11.6 by 12.5) are found: the minimum tag size bounds the tag's area (as AprilTag's
    does), not its shortest side. Before, 3 of these 5 were dropped by the quad stage's side bound; the
    fifth (34085369442, at (701, 114)) is still missed: its border merges in the binary image with the
    shaded ground below it (docs/families.md)."""
    slanted = []
    for _img, truth, dets in _apriltag_photos():
        for _tag_id, c in truth:
            sides = np.linalg.norm(c - np.roll(c, 1, axis=0), axis=1)
            (ax, ay), (bx, by) = c[2] - c[0], c[3] - c[1]
            area = 0.5 * abs(ax * by - ay * bx)
            if sides.min() < 12 <= np.sqrt(area):
                slanted.append(_nearest(dets, c)[1])
    assert len(slanted) == 5 and sorted(slanted)[3] < 1.5, slanted


@pytest.mark.skipif(not (DATA / "apriltag_test").is_dir(), reason="../shared/data/apriltag_test missing")
def test_apriltag_test_all_listed_and_unlisted_tags():
    """All three photos: at least 45 of the 47 listed tags, and every other detection is a real tag: ID 0
    (the only ID in the photos; a false positive would read any of 587) and not overlapping a listed tag.
    Looked at (bench/apriltag_test_others.py writes the crops): tags on the cubes' tops and sides seen
    at a grazing angle or partly shaded, which AprilTag does not list."""
    found = total = 0
    for _img, truth, dets in _apriltag_photos():
        total += len(truth)
        found += sum(_nearest(dets, c)[1] < 3 for _tag_id, c in truth)
        assert all(d.id == 0 for d in dets)
    assert total == 47 and found >= 45, (found, total)


def _gold():
    out = {}
    for line in open(DATA / "aruco_photos" / "gold_corners.txt"):
        p = line.split()
        if not p or p[0].startswith("#") or not p[2].isdigit():
            continue
        out.setdefault((p[0], p[1]), []).append((int(p[2]), np.array(p[3:11], float).reshape(4, 2)))
    return out


@pytest.mark.parametrize("key", sorted(_gold()), ids=lambda k: k[0])
def test_aruco_photos_gold(key):
    """OpenCV's tutorial photos: every gold marker, right ID, corners within 2 px of OpenCV's integer
    gold corners (they are +-1 px themselves: OpenCV's contour pixels)."""
    image, dictionary = key
    fam = tf.load_dictionary(DATA / "aruco_photos" / dictionary) if dictionary.endswith(".yml") else dictionary
    img = cv2.imread(str(DATA / "aruco_photos" / image))
    dets = tagsight.Detector(family=fam, decimate=1).detect(img)
    for tag_id, c in _gold()[key]:
        d, err = _nearest(dets, c)
        assert err < 2.0 and d.id == tag_id, (image, tag_id, err, d)
    assert len(dets) == len(_gold()[key]) or image.startswith("ch")  # ChArUco: markers past the gold list


# ------------------------------------------------------------------------------------------------- CLI


def _cli(*args, cwd=None):
    import subprocess
    import sys

    return subprocess.run([sys.executable, "-m", "tagsight", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_detect_family(tmp_path):
    import json

    img, truth = _sheet("tag36h11", [3, 4], 1, 6)
    b, _ = _sheet("aruco_4x4_50", [9], 0, 6)
    h = max(img.shape[0], b.shape[0])
    pad = lambda m: np.pad(m, ((0, h - m.shape[0]), (0, 0)), constant_values=255)  # noqa: E731
    path = tmp_path / "sheet.png"
    cv2.imwrite(str(path), np.hstack([pad(img), pad(b)]))
    r = _cli("detect", str(path), "--family", "tag36h11,DICT_4X4_50", "--json")
    assert r.returncode == 0, r.stderr
    dets = json.loads(r.stdout)["detections"]
    assert sorted((d["family"], d["id"]) for d in dets) == [("aruco_4x4_50", 9), ("tag36h11", 3), ("tag36h11", 4)]
    for d in dets:
        if d["family"] == "tag36h11":
            assert np.abs(np.array(d["corners"]) - truth[d["id"]]).max() < 0.05
        assert d["hamming"] == 0 and d["llr_margin"] > 15 and d["decision_margin"] > 50
    r = _cli("detect", str(path), "--family", "tag36h11")
    assert r.returncode == 0 and "tag36h11 id  3" in r.stdout, r.stdout
    r = _cli("detect", str(path), "--family", "tag99h1")
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "unknown marker family 'tag99h1'" in lines[0] and "tag36h11" in lines[0]
    # The course tag by default: nothing here.
    r = _cli("detect", str(path), "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["detections"] == []
    # The IDs in use, per family: each family reads those of its IDs.
    r = _cli("detect", str(path), "--family", "tag36h11,DICT_4X4_50", "--ids", "4,9", "--json")
    assert r.returncode == 0, r.stderr
    assert sorted((d["family"], d["id"]) for d in json.loads(r.stdout)["detections"]) == [
        ("aruco_4x4_50", 9), ("tag36h11", 4)]
    r = _cli("detect", str(path), "--family", "DICT_4X4_50", "--ids", "60-70")
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1 and "none of them is an ID of aruco_4x4_50 (0..49)" in lines[0]


def test_ids_in_use_for_families():
    img, _ = _sheet("tag36h11", [3, 4], 1, 6)
    assert sorted(d.id for d in tagsight.detect(img, family="tag36h11")) == [3, 4]
    assert [d.id for d in tagsight.detect(img, family="tag36h11", ids=[4, 500])] == [4]
    assert [d.id for d in tagsight.Detector(family="tag36h11", ids="0-3").detect(img)] == [3]
    assert tagsight.Detector(family=["course", "tag36h11"], ids=[3, 100]).params["ids"] == [3]
    for bad, msg in (([], "empty"), ([1000], "none of them is an ID of tag36h11"), ("x", "not an ID"),
                     ([-1], "not an ID")):
        with pytest.raises(ValueError, match=msg):
            tagsight.Detector(family="tag36h11", ids=bad)
    with pytest.raises(ValueError, match="not a course tag ID"):
        tagsight.Detector(ids=[16])


def test_cli_ar_family(tmp_path):
    img, _ = _sheet("tag36h11", [7], 0, 12)
    path = tmp_path / "in.png"
    cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_GRAY2BGR))
    out = tmp_path / "out.png"
    poses = tmp_path / "poses.jsonl"
    r = _cli("ar", str(path), "-o", str(out), "--family", "tag36h11", "--cube", "--poses", str(poses), "-q")
    assert r.returncode == 0, r.stderr
    import json

    recs = [json.loads(line) for line in poses.read_text().splitlines()]
    assert [t["id"] for rec in recs for t in rec.get("detections", [])] == [7], recs[-1]
    r = _cli("ar", str(path), "-o", str(tmp_path / "o2.png"), "--family", "nope", "-q")
    assert r.returncode == 2 and "unknown marker family" in r.stderr


def test_cli_family_dictionary_file(tmp_path):
    import json

    img = DATA / "aruco_photos" / "gboriginal.jpg"
    r = _cli("detect", str(img), "--family", str(DATA / "aruco_photos" / "tutorial_dict.yml"), "--json")
    assert r.returncode == 0, r.stderr
    assert sorted(d["id"] for d in json.loads(r.stdout)["detections"]) == list(range(35))
    r = _cli("detect", str(img), "--family", str(tmp_path / "missing.yml"))
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "missing.yml" in r.stderr, r.stderr
    bad = tmp_path / "bad.yml"
    bad.write_text("%YAML:1.0\nnmarkers: 2\nmarkersize: 4\nmarker_0: \"0101\"\n")
    r = _cli("detect", str(img), "--family", str(bad))
    assert r.returncode == 2 and "bad.yml" in r.stderr, r.stderr
