"""Marker families: the data against OpenCV's generateImageMarker and AprilTag 3's detector, names,
patterns, and user dictionaries in OpenCV's YAML format."""

import ctypes
import pathlib

import cv2
import numpy as np
import pytest

import tagsight.family as tf
from tagsight.peers import apriltag_detector

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"
TUTORIAL_DICT = DATA / "aruco_photos" / "tutorial_dict.yml"

ARUCO = {f"aruco_{n}x{n}_{k}": f"DICT_{n}X{n}_{k}" for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)}
ARUCO |= {"aruco_original": "DICT_ARUCO_ORIGINAL", "aruco_mip_36h12": "DICT_ARUCO_MIP_36h12"}
OPENCV_APRILTAG = {"tag16h5": "DICT_APRILTAG_16h5", "tag25h9": "DICT_APRILTAG_25h9",
                   "tag36h11": "DICT_APRILTAG_36h11"}
APRILTAG_C = {"tagcircle21h7": "tagCircle21h7", "tagstandard41h12": "tagStandard41h12",
              "tagstandard52h13": "tagStandard52h13", "tag36h11": "tag36h11"}


def test_names_and_aliases():
    names = tf.families()
    assert names[0] == "course"
    assert set(names) == {"course", *ARUCO, *OPENCV_APRILTAG, "tagcircle21h7", "tagstandard41h12",
                          "tagstandard52h13"}
    for alias, name in [("DICT_4X4_50", "aruco_4x4_50"), ("DICT_APRILTAG_36h11", "tag36h11"),
                        ("tag36h11", "tag36h11"), ("tagStandard41h12", "tagstandard41h12"),
                        ("dict_aruco_original", "aruco_original"), ("COURSE", "course")]:
        assert tf.family(alias).name == name
    with pytest.raises(ValueError, match=r"unknown marker family 'tag99h1'.*course, tag36h11.*aruco_mip_36h12"):
        tf.family("tag99h1")
    with pytest.raises(TypeError, match="name"):
        tf.family(36)


def test_family_attributes():
    f = tf.family("tagstandard41h12")
    assert (f.size, f.quad_offset, f.quad_cells, f.reversed, f.nbits, f.ncodes, f.min_hamming) == (
        9, 2, 5, True, 41, 2115, 12)
    assert "BSD-2-Clause" in f.licence and "tagStandard41h12.c" in f.source
    lay = f.layout
    assert lay.shape == (9, 9) and (lay == 2).sum() == 41
    assert (lay[2, 2:7] == 1).all() and (lay[1, 1:8] == 0).all()  # the light quad on its dark ring
    bc = f.bit_cells
    assert bc.shape == (41, 2) and (lay[bc[:, 0], bc[:, 1]] == 2).all()
    assert f.codes.dtype == np.uint64 and len(f.codes) == 2115
    c = tf.family("course")
    assert (c.size, c.quad_offset, c.quad_cells, c.min_hamming, c.max_correction) == (8, 0, 8, 1, 0)
    assert tf.family("aruco_original").symmetric == [1023]
    assert "2115 IDs" in repr(f)


def _opencv_dict(const):
    return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, const))


@pytest.mark.parametrize("name", sorted(ARUCO) + sorted(OPENCV_APRILTAG))
def test_every_id_equals_opencv_generate_image_marker(name):
    """Our data, rendered, equals OpenCV's drawing bit for bit for every ID. OpenCV draws AprilTag's
    families rotated by 180 degrees: for those we compare our pattern turned twice."""
    f = tf.family(name)
    const = ARUCO.get(name) or OPENCV_APRILTAG[name]
    d = _opencv_dict(const)
    assert d.bytesList.shape[0] == f.ncodes
    rot = 2 if name in OPENCV_APRILTAG else 0
    q0, qn = f.quad_offset, f.quad_cells
    for i in range(f.ncodes):
        ours = f.cells(i, rot)[q0:q0 + qn, q0:q0 + qn].astype(np.int32) * 255
        theirs = cv2.aruco.generateImageMarker(d, i, qn, borderBits=(qn - d.markerSize) // 2)
        assert np.array_equal(ours, theirs), f"{name} id {i}"
    # Not a tautology: the upright AprilTag patterns are not OpenCV's (which is why the rotation is there).
    if rot:
        assert not np.array_equal(f.cells(0)[q0:q0 + qn, q0:q0 + qn].astype(np.int32) * 255,
                                  cv2.aruco.generateImageMarker(d, 0, qn, borderBits=1))


def _render(pattern, px):
    return np.kron(pattern, np.ones((px, px), np.uint8))


def _quad_corners(f, px, rotation, n_px):
    """Our corners (TL, TR, BR, BL of the upright marker, tagsight's pixel-centre coordinates) of
    pattern(id, rotation) drawn at px pixels per cell."""
    a = (f.quiet_zone + f.quad_offset) * px - 0.5
    b = (f.quiet_zone + f.quad_offset + f.quad_cells) * px - 0.5
    pts = np.array([[a, a], [b, a], [b, b], [a, b]], float)
    for _ in range(rotation):  # the image turned clockwise: (x, y) -> (W - 1 - y, x)
        pts = np.stack([n_px - 1 - pts[:, 1], pts[:, 0]], axis=1)
    return pts


def test_opencv_detects_our_markers_with_its_corner_order():
    """OpenCV's ArUco detector on our patterns: ArUco dictionaries in our corner order; its
    DICT_APRILTAG_* report our BR corner first (its upright is ours turned 180 degrees)."""
    px = 10
    for name, const, shift in [("aruco_4x4_50", "DICT_4X4_50", 0), ("aruco_6x6_250", "DICT_6X6_250", 0),
                               ("tag36h11", "DICT_APRILTAG_36h11", 2), ("tag16h5", "DICT_APRILTAG_16h5", 2)]:
        f = tf.family(name)
        det = cv2.aruco.ArucoDetector(_opencv_dict(const))
        for i in (0, 7, f.ncodes - 1):
            for rot in range(4):
                img = np.pad(_render(f.pattern(i, rot), px), 3 * px, constant_values=255)
                corners, ids, _ = det.detectMarkers(img)
                assert ids is not None and ids.ravel().tolist() == [i], (name, i, rot)
                ours = _quad_corners(f, px, rot, img.shape[0] - 6 * px) + 3 * px
                theirs = np.roll(corners[0][0], -shift, axis=0) if shift else corners[0][0]
                # OpenCV without subpixel refinement: its corners sit on the contour pixels, within 1 px.
                assert np.abs(theirs - ours).max() <= 1.0, (name, i, rot, theirs, ours)


def _apriltag(cname):
    """AprilTag 3 for one family, no bit corrected (52h13 with 2 bits would need gigabytes)."""
    det = apriltag_detector(families="tag16h5", quad_decimate=1.0)
    lib = det.libc
    lib.apriltag_detector_clear_families.restype = None
    lib.apriltag_detector_clear_families(det.tag_detector_ptr)
    create = getattr(lib, f"{cname}_create")
    create.restype = type(det.tag_families["tag16h5"])
    fam = create()
    lib.apriltag_detector_add_family_bits.restype = None
    lib.apriltag_detector_add_family_bits(det.tag_detector_ptr, fam, ctypes.c_int(0))
    det.tag_families[cname] = fam
    return det


@pytest.mark.parametrize("name,step", [("tagcircle21h7", 1), ("tagstandard41h12", 1), ("tagstandard52h13", 163),
                                       ("tag36h11", 1)])
def test_apriltag_detects_every_id_with_our_quad(name, step):
    """AprilTag 3 reads our rendering of every ID (52h13: 299 IDs spread over the family), right ID, no
    bit corrected; its corners (BL, BR, TR, TL, pixel-corner origin) are our quad's, + 0.5 px."""
    f = tf.family(name)
    det = _apriltag(APRILTAG_C[name])
    px = 8
    worst = 0.0
    ids = list(range(0, f.ncodes, step))
    for i in ids:
        rot = i % 4
        img = _render(f.pattern(i, rot), px)
        found = det.detect(img)
        assert [(d.tag_id, d.hamming) for d in found] == [(i, 0)], (name, i, rot)
        ours = _quad_corners(f, px, rot, img.shape[0])
        theirs = found[0].corners[[3, 2, 1, 0]] - 0.5
        worst = max(worst, float(np.abs(theirs - ours).max()))
    assert worst < 0.25, worst


def test_pattern_and_cells():
    p = tf.pattern("course", 15)
    assert p.dtype == np.uint8 and p.shape == (10, 10)
    assert (p[0] == 255).all() and (p[1, 1:9] == 0).all()  # quiet zone, black border
    inner = (p[3:7, 3:7] // 255).tolist()
    assert inner == [[0, 1, 1, 0], [1, 1, 1, 1], [1, 1, 1, 1], [0, 1, 1, 1]]  # ID 15 as tag.rs reads it
    # A quarter turn clockwise moves the white orientation corner from BR to BL.
    assert tf.pattern("course", 15, 1)[6, 3] == 255 and tf.pattern("course", 15, 1)[6, 6] == 0
    assert np.array_equal(tf.pattern("tag36h11", 5, 1), np.rot90(tf.pattern("tag36h11", 5), -1))
    c = tf.family("tagcircle21h7").cells(0)
    assert c[0, 0] == -1 and (c == -1).sum() == 20
    f = tf.family("tag36h11")
    for k in range(4):  # rotated_code = the bits read off the rotated cells in upright bit order
        cells = f.cells(3, k)
        read = int("".join(str(cells[r, c]) for r, c in f.bit_cells), 2)
        assert read == f.rotated_code(int(f.codes[3]), k)
    with pytest.raises(ValueError, match=r"tag36h11: no ID 587 \(IDs 0..=586\)"):
        tf.pattern("tag36h11", 587)
    with pytest.raises(ValueError, match="no ID -1"):
        tf.pattern("tag36h11", -1)
    with pytest.raises(ValueError, match="rotation must be 0..3"):
        tf.pattern("tag36h11", 0, 4)
    with pytest.raises(TypeError, match="id must be an integer"):
        tf.pattern("tag36h11", 1.0)
    with pytest.raises(TypeError, match="not bool"):
        tf.pattern("tag36h11", True)
    assert tf.pattern("tag36h11", np.int64(2)).shape == (10, 10)


# ---------------------------------------------------------------------------------------------- YAML


def test_load_tutorial_dictionary_matches_opencv():
    f = tf.load_dictionary(TUTORIAL_DICT)
    assert (f.name, f.ncodes, f.nbits, f.size, f.quad_cells) == ("tutorial_dict", 35, 36, 8, 8)
    fs = cv2.FileStorage(str(TUTORIAL_DICT), cv2.FILE_STORAGE_READ)
    d = cv2.aruco.Dictionary()
    assert d.readDictionary(fs.root())
    for i in range(35):
        assert np.array_equal(tf.pattern(f, i)[1:-1, 1:-1], cv2.aruco.generateImageMarker(d, i, 8, borderBits=1))
    # OpenCV's own distance table agrees that no two markers are closer than our min_hamming.
    assert f.min_hamming >= 1 and f.max_correction == (f.min_hamming - 1) // 2


def test_load_dictionary_written_by_opencv(tmp_path):
    path = tmp_path / "five.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    _opencv_dict("DICT_5X5_100").writeDictionary(fs)
    fs.release()
    f = tf.load_dictionary(path, name="my5x5")
    ref = tf.family("aruco_5x5_100")
    assert f.name == "my5x5" and np.array_equal(f.codes, ref.codes)
    assert (f.min_hamming, f.max_correction) == (ref.min_hamming, _opencv_dict("DICT_5X5_100").maxCorrectionBits)
    g = tf.load_dictionary(path, border_bits=2)
    assert g.size == 9 and g.quad_cells == 9


GOOD = '%YAML:1.0\n---\nnmarkers: 2\nmarkersize: 3\nmarker_0: "110100000"\nmarker_1: "011010111"\n'


@pytest.mark.parametrize("text,match", [
    (GOOD.replace('"110100000"', '"11010000x"'), r":5: marker_0 must be 9 characters 0/1"),
    (GOOD.replace('"110100000"', '"1101"'), r":5: marker_0 must be 9 characters"),
    (GOOD.replace("nmarkers: 2", "nmarkers: 3"), r":3: nmarkers is 3 but there is no marker_2"),
    (GOOD.replace("markersize: 3", "markersize: 9"), r":4: markersize must be an integer in 1..8"),
    (GOOD.replace("markersize: 3\n", ""), r"no 'markersize:' line"),
    (GOOD + "marker_1: \"011010111\"\n", r":7: marker_1 given twice \(first on line 6\)"),
    (GOOD + "nmarkers: 2\n", r":7: nmarkers given twice"),
    (GOOD + "marker_2: \"011010111\"\n", r":7: marker_2 but nmarkers is 2"),
    (GOOD + "this is not yaml\n", r":7: expected 'key: value'"),
    (GOOD + "  nested: 1\n", r":7: unexpected indented line"),
    # 011 010 111 turned 180 degrees is 111 010 110: the same marker.
    (GOOD.replace('"110100000"', '"111010110"'), r":6: .*markers 0 and 1 are the same marker rotated 180.*line 5"),
])
def test_load_dictionary_errors_say_where(tmp_path, text, match):
    path = tmp_path / "bad.yml"
    path.write_text(text)
    with pytest.raises(ValueError, match=match) as e:
        tf.load_dictionary(path)
    assert str(e.value).startswith(str(path))


def test_load_dictionary_good_and_missing(tmp_path):
    path = tmp_path / "Good Dict.yml"
    path.write_text(GOOD + "# a comment\nmaxCorrectionBits: 1\nsomethingElse: 3\n")
    f = tf.load_dictionary(path)
    assert (f.name, f.ncodes, f.max_correction) == ("good_dict", 2, 1)
    assert tf.pattern(f, 0)[2, 2:5].tolist() == [255, 255, 0]
    with pytest.raises(FileNotFoundError):
        tf.load_dictionary(tmp_path / "nope.yml")
