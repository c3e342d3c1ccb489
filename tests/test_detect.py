"""The course AR-tag detector: ground truth from tagsight.synth, the reference marker, real photos full
of other markers (must give nothing), the real course video (consistency), bad inputs (fuzz)."""

from __future__ import annotations

import json
import pathlib
import subprocess
import sys

import numpy as np
import pytest

import tagsight
from tagsight import synth

ROOT = pathlib.Path(__file__).resolve().parents[1]
DATA = ROOT.parent / "shared" / "data"
from tagsight.evaluate import evaluate, match, rotation_error_deg, summary

W, H = 640, 480
K = tagsight.default_camera(W, H)


def _rot(ax, ay, az):
    def rx(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[1, 0, 0], [0, c, -s], [0, s, c]])

    def ry(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])

    def rz(a):
        c, s = np.cos(a), np.sin(a)
        return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])

    return rz(np.radians(az)) @ ry(np.radians(ay)) @ rx(np.radians(ax))


def _scene(tag_id=15, roll=0.0, tilt=(10.0, -15.0), z=6.0, **kw):
    R = _rot(tilt[0], tilt[1], roll)
    t = np.array([-0.5, -0.5, z]) - R @ np.array([0.5, 0.5, 0.0]) + np.array([0.5, 0.5, 0.0])
    return synth.render_scene(W, H, K, [dict(id=tag_id, R=R, t=t)], background=200, seed=1, **kw)


@pytest.mark.parametrize("tag_id", range(16))
def test_every_id_in_every_orientation_upright_corners(tag_id):
    for roll in (0, 90, 180, 270, 37):
        img, truth = _scene(tag_id, roll=roll)
        dets = tagsight.detect(img)
        assert len(dets) == 1, (tag_id, roll, dets)
        d = dets[0]
        assert d.id == tag_id
        err = np.linalg.norm(d.corners - truth["tags"][0]["corners"], axis=1)
        # Corner order TL, TR, BR, BL of the upright tag, to hundredths of a pixel on an exact render.
        assert err.max() < 0.05, (roll, err)
        assert d.corners.dtype == np.float64 and d.corners.shape == (4, 2)
        # The homography maps the unit square's corners onto the corners.
        q = d.homography @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1]], float)
        assert np.allclose((q[:2] / q[2]).T, d.corners, atol=1e-6)
        assert 0.5 < d.margin <= 1.0


def test_gray_and_bgr_and_bgra_agree():
    img, truth = _scene(9)
    gray = tagsight._core.to_gray(img)
    bgra = np.dstack([img, np.full(img.shape[:2], 255, np.uint8)])
    a, b, c = (tagsight.detect(x) for x in (img, gray, bgra))
    assert [d.id for d in a] == [d.id for d in b] == [d.id for d in c] == [9]
    assert np.allclose(a[0].corners, b[0].corners) and np.allclose(a[0].corners, c[0].corners)


def test_reference_marker_warped_into_a_photo():
    from PIL import Image

    ref = np.asarray(Image.open(DATA / "course_artag" / "ref_marker.png").convert("L"))
    canvas = np.full((400, 500), 235, np.uint8)
    canvas[100:300, 150:350] = ref
    dets = tagsight.detect(canvas)
    assert [d.id for d in dets] == [15]
    # Pixel (150, 100) is the first black one: its outer edge is at 149.5 (pixel-centre convention).
    assert np.allclose(dets[0].corners, [[149.5, 99.5], [349.5, 99.5], [349.5, 299.5], [149.5, 299.5]], atol=0.01)
    # Rotated by 90 degrees the corners rotate with it: TL stays the upright tag's top-left.
    rot = np.ascontiguousarray(np.rot90(canvas))  # counter-clockwise
    d = tagsight.detect(rot)[0]
    assert d.id == 15
    assert np.allclose(d.corners[0], [99.5, 500 - 1 - 149.5], atol=0.01)


def test_pose_matches_truth_with_true_K():
    img, truth = _scene(3, roll=20, tilt=(35, 20), z=5.0)
    d = tagsight.detect(img, camera=K, tag_size=1.0)[0]
    assert rotation_error_deg(d.pose.R, truth["tags"][0]["R"]) < 0.1
    assert np.linalg.norm(d.pose.t - truth["tags"][0]["t"]) < 0.01 * 5.0
    assert d.pose.reprojection_error < 0.1
    assert d.pose.alternative is not None
    # (fx, fy, cx, cy) works as a camera too, and tag_size scales t.
    d2 = tagsight.detect(img, camera=(K[0, 0], K[1, 1], K[0, 2], K[1, 2]), tag_size=0.2)[0]
    assert np.allclose(d2.pose.t, d.pose.t * 0.2, rtol=1e-6, atol=1e-9)
    j = d.to_dict()
    assert j["id"] == 3 and len(j["corners"]) == 4 and "pose" in j
    json.dumps(j)


def test_multiple_tags_and_decimations():
    img, truth = next(iter(synth.make_dataset("multi", 1, seed=5)))
    for dec in (1, 2, 3):
        dets = tagsight.Detector(decimate=dec).detect(img)
        want = sorted(t["id"] for t in truth["tags"] if t["side_px"] > 4 * dec + 12)
        got = sorted(d.id for d in dets)
        assert set(want) <= set(got) and len(got) <= len(truth["tags"]), (dec, want, got)


def test_tag_cut_by_the_image_border_is_not_reported_with_wrong_corners():
    for shift in (-330, -300, -260, 230, 270):
        R = _rot(5, 5, 10)
        t = np.array([-0.5 + shift / K[0, 0] * 5.0, -0.5, 5.0])
        img, truth = synth.render_scene(W, H, K, [dict(id=7, R=R, t=t)], background=200, seed=2)
        tc = truth["tags"][0]["corners"]
        for d in tagsight.detect(img):
            assert np.linalg.norm(d.corners - tc, axis=1).max() < 0.1, (shift, d.corners, tc)


def test_synthetic_presets_meet_targets():
    """Small versions of the benchmark sets (bench/bench_detect.py runs the large ones)."""
    s = summary(evaluate("standard", 25, seed=11))
    assert s["recall"] >= 0.99 and s["false_positives"] == 0 and s["wrong_id"] == 0 and s["wrong_orientation"] == 0
    assert s["corner_rms_median"] <= 0.03
    assert s["rot_err_median"] <= 0.15
    for preset in ("motion", "lighting"):
        s = summary(evaluate(preset, 15, seed=12))
        assert s["recall"] >= 0.99 and s["false_positives"] == 0 and s["wrong_id"] == 0, s
        assert s["corner_rms_median"] <= 0.08, s
    s = summary(evaluate("hard", 40, seed=13))
    assert s["false_positives"] == 0 and s["wrong_id"] == 0 and s["wrong_orientation"] == 0, s
    assert s["recall"] >= 0.7, s  # measured 0.79 on 100 frames; the issue asks 0.85 (see the README)
    assert s["corner_rms_median"] <= 0.1, s


def test_over_exposed_blurred_tags_are_never_misread():
    """Blur then clipped whites erase lone black ID cells; such tags must be rejected, not read as the
    ID with those bits white (the detector did that before the bloom and corner-lift checks)."""
    s = summary(evaluate("overexposed", 150, seed=15, with_pose=False))
    assert s["false_positives"] == 0 and s["wrong_id"] == 0 and s["wrong_orientation"] == 0, s
    assert s["recall"] >= 0.3, s  # the milder frames still read (0.48 on 400 frames)


def _certain(dets, truth_id):
    """The detections with a certain ID; every unsure one must list `truth_id` among its candidates."""
    for d in dets:
        if not d.id_certain:
            assert truth_id in d.id_candidates and d.id in d.id_candidates, (truth_id, d)
    return [d for d in dets if d.id_certain]


def _over_exposed(tag_id, seed=3, blur=18, exposure=2.5):
    K = tagsight.default_camera(640, 480)
    R = synth._rotation_between(np.array([0.0, 0, 1]), np.array([0.2, -0.1, 1.0]))
    t = np.array([-0.5, -0.5, 6.0])
    return synth.render_scene(640, 480, K, [dict(id=tag_id, R=R, t=t)], background=120,
                              motion_blur=(blur, 10), exposure=exposure, seed=seed)


def test_over_exposed_tags_read_when_black_cells_would_show():
    # A 96 px tag, 14 px motion blur, 2.2x exposure: the white ID cells read brighter than the
    # hidden-cell bound measured on the border, so each ID is read without a prior, and right.
    for tag_id in (15, 14, 7, 0):
        img, _ = _over_exposed(tag_id, blur=14, exposure=2.2)
        assert [d.id for d in tagsight.detect(img)] == [tag_id]


def _lone_black_cell_renders(n, seed=5):
    """Small tags whose ID has one black cell, Gaussian blur 1.3-2 px, then 1.3-1.7x exposure: the
    black cell reads about 0.75 of white, past the threshold by a wide margin."""
    rng = np.random.default_rng(seed)
    K = tagsight.default_camera(640, 480)
    for i in range(n):
        sheet = synth.random_sheet(rng, K, 640, 480, (22, 34), 50)
        sheet["id"] = (7, 11, 13, 14)[i % 4]
        yield synth.render_scene(640, 480, K, [sheet], gaussian_blur=float(rng.uniform(1.3, 2.0)),
                                 exposure=float(rng.uniform(1.3, 1.7)), seed=rng)


def test_a_lifted_black_cell_never_outvotes_the_model():
    # The threshold reading used to overrule the cross-talk model's different guess whenever its
    # margin was large; here that read 7 as 15 (4 of 200 of these, 0 since the hidden-cell bound).
    right = 0
    for img, truth in _lone_black_cell_renders(120):
        for d in _certain(tagsight.detect(img), truth["tags"][0]["id"]):
            assert d.id == truth["tags"][0]["id"]
            right += 1
    assert right >= 20  # 36 of 120 read


def _crush_blacks(img, t):
    """A levels/contrast stretch: t..255 to 0..255, everything darker clipped to 0."""
    return np.clip((img.astype(np.float64) - t) * 255.0 / (255.0 - t), 0, 255).astype(np.uint8)


def test_crushed_blacks_never_give_a_wrong_id():
    # Blur, over-exposure, then a tone curve that clips the blacks: the crush erases the lift that blur
    # gives the border (what the checks and the hidden-cell bound measure) while a lone black ID cell
    # can survive it as white. The detector read 33 of 600 such renders as another ID before it
    # learned to spot clipped blacks (found in review).
    rng = np.random.default_rng(1)
    K = tagsight.default_camera(320, 240)
    read = 0
    for i in range(120):
        sheet = synth.random_sheet(rng, K, 320, 240, (22, 60), 40)
        sheet["id"] = (7, 11, 13, 14, 15, 3, 5)[i % 7]
        mb = (float(rng.uniform(4, 20)), float(rng.uniform(0, 180))) if i % 2 else None
        img, _ = synth.render_scene(320, 240, K, [sheet], background=120, gaussian_blur=float(rng.uniform(0.8, 3.5)),
                                    motion_blur=mb, exposure=float(rng.uniform(1.0, 2.5)), seed=rng)
        for d in _certain(tagsight.detect(_crush_blacks(img, float(rng.uniform(40, 140)))), sheet["id"]):
            assert d.id == sheet["id"], (i, d.id, sheet["id"])
            read += 1
    assert read >= 5  # the milder ones still read (12 of 120)
    # A sharp tag with crushed blacks is still read: there is nothing blur could have hidden.
    for tag_id in (7, 15):
        img, _ = _over_exposed(tag_id, blur=0, exposure=1.0)
        assert [d.id for d in tagsight.detect(_crush_blacks(img, 60))] == [tag_id]


def _s_curve(img, k, m):
    """A strong S-shaped (logistic) tone curve, end points kept."""
    f = lambda v: 1 / (1 + np.exp(-k * (v - m)))
    y = (f(img / 255.0) - f(0)) / (f(1) - f(0))
    return (y * 255).round().clip(0, 255).astype(np.uint8)


# ID-7 tags, Gaussian blur, over-exposure, then an S-curve: each read as 15 before the toe check
# (full precision: stress renders 224, 238 and 448 of a 600-render S-curve set).
_S_CURVE_CASES = [
    (dict(R=[[-0.8912984510103822, 0.03236598645798531, 0.4522604494614747], [0.06492871907922873, -0.9780585540554784, 0.19795384885785244], [0.44874417284821005, 0.205800650532277, 0.8696405921846493]],
          t=[2.9189505261796267, 1.0409943683058178, 7.09907345135068], margin=0.15826727956205786, black=38.57248955872013, white=203.68699501234886),
     2.76644832151279, 1.6233611800071794, 9.513698960212054, 0.6178215185523916),
    (dict(R=[[0.8894679197526367, -0.2021778723389755, 0.40984256448958756], [0.23906576250885003, 0.9701689541188115, -0.04024626268454197], [-0.38947962838507855, 0.1337770847361235, 0.9112679686417849]],
          t=[5.610109379908229, -1.2494698052702828, 13.390744995232742], margin=0.31659194807703045, black=13.139060120146373, white=231.97579381268963),
     1.2282344991107117, 1.6299014816789945, 6.555675783164611, 0.5886950152601492),
    (dict(R=[[-0.7959866552825012, 0.6050232988221602, -0.018763061971010447], [-0.6041937420922634, -0.7922463906625293, 0.08541415865500634], [0.036812587911260894, 0.07932505508694127, 0.996168845631467]],
          t=[-5.024699981707637, 4.33221190064844, 12.82700280741241], margin=0.3603613034402853, black=37.975775437922074, white=232.38444236375938),
     1.3438350781361899, 1.4107573982759138, 9.563251415165535, 0.597889766141526),
]


@pytest.mark.parametrize("case", range(len(_S_CURVE_CASES)))
def test_a_toe_in_the_tone_curve_stops_the_hidden_cell_bound(case):
    # The S-curve's toe squeezes the small lifts of the border (what the bound adds up) more than the
    # large lift of a lone black cell, which its shoulder then pushes to white. The black orientation
    # corners give it away: they read above the sum of their two one-sided border lifts.
    sheet, blur, exposure, k, m = _S_CURVE_CASES[case]
    K = tagsight.default_camera(320, 240)
    tag = dict(sheet, id=7, R=np.array(sheet["R"]), t=np.array(sheet["t"]), side=1.0)
    img, _ = synth.render_scene(320, 240, K, [tag], background=120, gaussian_blur=blur, exposure=exposure, seed=0)
    assert all(d.id == 7 for d in _certain(tagsight.detect(_s_curve(img, k, m)), 7))


def _s_curve_stress_render(i):
    """Render `i` of the S-curve stress set (bench/bench_stress.py, same seeds): a tag of 22-90 px,
    Gaussian blur, motion blur in half of them, over-exposure, then a logistic tone curve."""
    import zlib

    rng = np.random.default_rng([zlib.crc32(b"S-shaped tone curve"), i, 7])
    K = tagsight.default_camera(320, 240)
    sheet = synth.random_sheet(rng, K, 320, 240, (22, 90), 45)
    sheet["id"] = int(rng.integers(0, 16))
    mb = (float(rng.uniform(4, 20)), float(rng.uniform(0, 180))) if rng.random() < 0.5 else None
    img, truth = synth.render_scene(320, 240, K, [sheet], background=120, gaussian_blur=float(rng.uniform(0.5, 3.5)),
                                    motion_blur=mb, exposure=float(rng.uniform(1.0, 2.5)), seed=rng)
    return _s_curve(img, float(rng.uniform(5, 13)), float(rng.uniform(0.4, 0.65))), truth["tags"][0]["id"]


# Renders of that set which the checks read, certain, with black ID cells lost (as ID 15): the S-curve
# after blur squeezes the border's lifts back to black, so the image looks sharp to them. (Render 960:
# see the next test but one.)
_S_CURVE_MISREAD = [124, 247, 298, 446, 467, 647, 673, 693, 798, 886, 1026]


def test_the_tone_free_model_rules_out_hidden_cells_before_certainty():
    # On by default (decode_tau_certain=20, where the corners bend by over decode_min_corner_blur=0.2
    # cell): under blur, a shift of the quad's edges and any monotone tone response (decode/tone.rs), an
    # ID with those cells black explains each render better: the tag is reported unsure, the truth
    # among its candidates.
    det = tagsight.Detector()
    reported = 0
    for i in _S_CURVE_MISREAD:
        img, truth_id = _s_curve_stress_render(i)
        dets = det.detect(img)
        reported += len(dets)
        assert all(d.id == truth_id for d in _certain(dets, truth_id)), i
    assert reported >= 10  # reported unsure rather than dropped
    # Off: the checks alone misread them.
    off = tagsight.Detector(decode_tau_certain=0)
    wrong = sum(d.id_certain and d.id != t for i in _S_CURVE_MISREAD[:4]
                for img, t in [_s_curve_stress_render(i)] for d in off.detect(img))
    assert wrong >= 3
    # The trigger: with it at 0.35 cell (above the bend of most of these renders' corners) the test is
    # not run on them, and they are misread again.
    loose = tagsight.Detector(decode_min_corner_blur=0.35)
    wrong = sum(d.id_certain and d.id != t for i in _S_CURVE_MISREAD
                for img, t in [_s_curve_stress_render(i)] for d in loose.detect(img))
    assert wrong >= 2
    # A sharp tag stays certain: its corners show no blur to hide a cell in (the test is not run: an
    # infinite margin), and when the test is run anyway every alternative fits far worse.
    img, _ = _over_exposed(7, blur=0, exposure=1.0)
    d = det.detect(img)
    assert [(x.id, x.id_certain) for x in d] == [(7, True)] and d[0].llr_margin == float("inf"), d
    d = tagsight.Detector(decode_min_corner_blur=0).detect(img)
    assert [(x.id, x.id_certain) for x in d] == [(7, True)] and 100 < d[0].llr_margin < float("inf"), d


def test_the_tone_free_model_follows_a_diagonal_streak_at_the_image_edge():
    # Render 960 of the S-curve set: ID 4, 76 px, 17 px of motion blur at 38 degrees, its quad found
    # 0.3 cell small and 4 px from the image's bottom edge. The checks read 12 (a black ID cell lost);
    # the tone-free model read 12 too, by 232 nats, until (1) its samples were those inside the image
    # under every shift of the quad it searches (outward shifts had been refused), and (2) its blur
    # could run across the tag's axes (a streak, not only a Gaussian along each axis). Now 4 wins by
    # about 200 nats; the checks' reading stays a candidate (a model that overrides them does not make
    # a tag certain on its own).
    img, truth_id = _s_curve_stress_render(960)
    assert truth_id == 4
    (d,) = tagsight.Detector().detect(img)
    assert (d.id, d.id_certain, d.id_candidates) == (4, False, [4, 12]) and d.llr_margin > 100, d
    (d,) = tagsight.Detector(decode_tau_certain=0).detect(img)
    assert (d.id, d.id_certain) == (12, True)  # the checks alone: certain and wrong
    # A prior among the candidates settles it; llr_margin is then the reported ID's ratio to the next,
    # negative when the prior picked the ID the image supports less.
    (d,) = tagsight.Detector().detect(img, expect_id=4)
    assert (d.id, d.id_certain) == (4, True) and d.llr_margin > 100, d
    (d,) = tagsight.Detector().detect(img, expect_id=12)
    assert (d.id, d.id_certain) == (12, True) and d.llr_margin < -100, d


def test_expect_id_reads_degraded_tags_only_when_compatible():
    img, truth = _over_exposed(15)
    det = tagsight.Detector()
    # ID 15 is indistinguishable from IDs with a hidden black cell: reported, unsure, every ID a candidate.
    (u,) = det.detect(img)
    assert u.id == 15 and not u.id_certain and sorted(u.id_candidates) == list(range(16))
    img14, _ = _over_exposed(14)
    (u14,) = det.detect(img14)  # ... as the renders of those IDs show: 14 reads as 15, unsure
    assert not u14.id_certain and u14.id == 15 and 14 in u14.id_candidates
    assert [d.id for d in det.detect(img14, expect_id=15)] == [15]
    (d,) = det.detect(img, expect_id=15)
    assert d.id == 15
    assert np.abs(d.corners - truth["tags"][0]["corners"]).max() < 1.5
    (d,) = det.detect(img, expect_id=7)  # compatible: 7's black cell could be hidden
    assert d.id == 7
    # ID 0 (all ID cells black) contradicts any expected ID with a white bit: never reported as one.
    img0, _ = _over_exposed(0)
    assert all(d.id == 0 for e in (15, 1, 8) for d in det.detect(img0, expect_id=e))
    for bad in (16, -1, 1.5, True, "3"):
        with pytest.raises(ValueError, match="expect_id"):
            det.detect(img, expect_id=bad)


def test_decoys_give_nothing():
    s = summary(evaluate("decoys", 30, seed=14, with_pose=False))
    assert s["false_positives"] == 0


def test_likelihood_reading_reports_small_tags_the_checks_reject():
    """The likelihood reading (docs/detect.md, step 9) reports quads the checks reject when their
    orientation is certain: on `hard` (14-40 px) recall rises (0.90 -> 0.97 on these frames), every tag it
    adds has the true orientation (corners within a fraction of a side), its ID is never certain and the
    truth is among its candidates; nothing false is reported."""
    base = summary(evaluate("hard", 60, seed=31, detector=tagsight.Detector(decode_likelihood=False), with_pose=False))
    det = tagsight.Detector()
    s = summary(evaluate("hard", 60, seed=31, detector=det, with_pose=False))
    assert s["recall"] >= base["recall"] + 0.04, (base["recall"], s["recall"])
    assert s["false_positives"] == s["wrong_id"] == s["wrong_orientation"] == s["unsure_missing_truth"] == 0, s
    added = 0
    for img, truth in synth.make_dataset("hard", 60, seed=31):
        pairs, _ = match(det.detect(img), truth["tags"])
        for t, d in pairs:
            if d is not None and d.margin == 0:  # a likelihood reading (the checks' readings have a margin)
                added += 1
                assert not d.id_certain and t["id"] in d.id_candidates, (t["id"], d)
                assert np.abs(d.corners - t["corners"]).max() < 0.3 * t["side_px"], (t["corners"], d.corners)
    assert added >= 2


def test_a_decoy_one_cell_off_a_tag_is_not_a_tag():
    """A pattern that differs from a tag in one structural cell fits every other cell tightly and that
    one not at all: the likelihood reading's "not a tag" test (`max_outlier`) rejects it. Without the test,
    the decoys set gives false tags (16 in these 80 frames); with it, none."""
    loose = tagsight.Detector(decode_max_outlier=1e9)
    det = tagsight.Detector()
    fp_loose = fp = 0
    for img, truth in synth.make_dataset("decoys", 80, seed=99):
        fp_loose += len(loose.detect(img))
        fp += len(det.detect(img))
    assert fp_loose >= 3 and fp == 0, (fp_loose, fp)


def test_unsure_readings_need_a_certain_orientation():
    """Tiny texture quads that no reading rules any ID out for (all 16 candidates) were reported as
    unsure tags; the orientation rule (`tau_orientation`) applies to every unsure report (decoys seed 100,
    frame 108 had 14 of them)."""
    frames = synth.make_dataset("decoys", 109, seed=100)
    for _ in range(108):
        next(frames)
    img, _ = next(frames)
    assert len(tagsight.Detector(decode_likelihood=False).detect(img)) >= 5  # the checks alone: 14
    assert tagsight.Detector().detect(img) == []


@pytest.mark.parametrize("folder", ["apriltag_test", "aruco_photos"])
def test_real_photos_of_other_markers_give_nothing(folder):
    from tagsight.video import read_image

    files = sorted(p for p in (DATA / folder).iterdir() if p.suffix in (".jpg", ".png"))
    assert files
    for p in files:
        img = read_image(p)
        for dec in (1, 2):
            assert tagsight.Detector(decimate=dec).detect(img) == [], p


def test_real_course_video_consistency():
    """Tag0.mp4: one tag, ID 15, hand-held; no ground truth, so: never another certain ID, 15 among the
    candidates of every unsure reading, found in most frames, corner tracks continuous (the camera moves a
    few pixels a frame; a wrong orientation would move a corner by a side, 80-110 px)."""
    import av

    path = DATA / "course_artag" / "Tag0.mp4"
    found, n, prev, jumps = 0, 0, None, []
    with av.open(str(path)) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i >= 120:
                break
            dets = tagsight.detect(f.to_ndarray(format="gray"))
            n += 1
            assert len(dets) <= 1, (i, dets)
            assert all(d.id == 15 if d.id_certain else 15 in d.id_candidates for d in dets), (i, dets)
            if dets:
                found += 1
                if prev is not None:
                    jumps.append(np.abs(dets[0].corners - prev).max())
                prev = dets[0].corners
            else:
                prev = None
    assert found / n >= 0.95, found / n  # 0.98 with the likelihood reading (0.89 by the checks alone)
    assert np.median(jumps) < 12 and max(jumps) < 40, (np.median(jumps), max(jumps))


def test_one_id_in_use_makes_every_reading_certain():
    """With `ids=[15]` (the IDs in use), every tag read on Tag0 is certain: the checks' unsure readings and
    the likelihood's alike (a reading compatible with the one ID in use is that tag), and no frame is lost
    against all 16 IDs in use."""
    import av

    both, alone = tagsight.Detector(ids=[15]), tagsight.Detector()
    with av.open(str(DATA / "course_artag" / "Tag0.mp4")) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i >= 120:
                break
            g = f.to_ndarray(format="gray")
            d15, dall = both.detect(g), alone.detect(g)
            assert len(d15) == len(dall), (i, d15, dall)
            assert all(d.id == 15 and d.id_certain for d in d15), (i, d15)


# Tag0 frames where the tag is read only with the clipped cells censored in the likelihood reading
# (docs/detect.md, step 9): motion blur and clipped paper, the checks reject them (mostly "a border cell
# is not black") and the plain likelihood fit gave their orientation 14-18 nats, under tau_orientation.
def _tag0_gray(want):
    """{frame index: gray frame} of Tag0.mp4 for the indices in `want`."""
    import av

    frames = {}
    with av.open(str(DATA / "course_artag" / "Tag0.mp4")) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i in want:
                frames[i] = f.to_ndarray(format="gray")
            if i >= max(want):
                break
    return frames


TAG0_CENSORED_FRAMES = (98, 99, 258, 261, 307, 312, 325, 329, 337, 338, 352, 354, 402, 419, 420, 431, 474,
                        483, 491, 492, 493, 498, 500, 512, 513)


def test_clipped_blurred_tag0_frames_read_with_censored_cells():
    """The Tag0 frames the censored likelihood fit adds: each reports the tag, ID 15 certain or among the
    candidates, in the orientation of the last frame found before it (1 to 12 frames back): its top
    edge (TL to TR) within 30 degrees of that frame's."""
    frames = _tag0_gray({i - k for i in TAG0_CENSORED_FRAMES for k in range(15)})
    det = tagsight.Detector()
    for i in TAG0_CENSORED_FRAMES:
        dets = det.detect(frames[i])
        before = next(b for b in (det.detect(frames[i - k]) for k in range(1, 15)) if b)  # the last frame found
        assert len(dets) == 1 and len(before) == 1, (i, dets, before)
        d = dets[0]
        assert d.id == 15 if d.id_certain else 15 in d.id_candidates, (i, d)
        a, b = d.corners[1] - d.corners[0], before[0].corners[1] - before[0].corners[0]
        turn = np.degrees(np.arccos(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)))
        assert turn < 30, (i, turn)  # a wrong orientation turns the top edge by 90 degrees or more


TAG0_CLIPPED_SEARCH_FRAMES = [223, 224, 330, 400, 515, 516]


def test_the_second_search_finds_tag0_borders_washed_out_by_clipped_paper():
    """Frames where bloom and blur wash one side of the border to gray over paper clipped at 255: the first
    binary (44% of the clipped range) breaks the border into pieces that form no quad; the second search,
    at 72% in the clipped neighbourhoods only, closes it. Each frame reports the tag, 15 among the
    candidates, in the orientation of the last frame found before it; without the second search none is
    found."""
    frames = _tag0_gray({i - k for i in TAG0_CLIPPED_SEARCH_FRAMES for k in range(15)})
    det, first_only = tagsight.Detector(), tagsight.Detector(threshold_level_clipped_256=0)
    for i in TAG0_CLIPPED_SEARCH_FRAMES:
        assert first_only.detect(frames[i]) == [], i
        dets = det.detect(frames[i])
        before = next(b for b in (det.detect(frames[i - k]) for k in range(1, 15)) if b)
        assert len(dets) == 1 and len(before) == 1, (i, dets, before)
        d = dets[0]
        assert d.id == 15 if d.id_certain else 15 in d.id_candidates, (i, d)
        a, b = d.corners[1] - d.corners[0], before[0].corners[1] - before[0].corners[0]
        turn = np.degrees(np.arccos(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)))
        assert turn < 30, (i, turn)
    with pytest.raises(ValueError, match="threshold_level_clipped_256"):
        tagsight.Detector(threshold_level_clipped_256=300)


def _degrading_sequence(ids):
    """Frames of one tag drifting 3 px a frame to the right; frame i shows ID ids[i]. Frames 0-3 and
    10-11 are clean; 4-9 are over-exposed (2.5x) with 18 px motion blur, where a lone black ID cell
    vanishes and no reading alone can tell ID 15 from 14, 13, 11 or 7."""
    K = tagsight.default_camera(640, 480)
    R = synth._rotation_between(np.array([0.0, 0, 1]), np.array([0.2, -0.1, 1.0]))
    for i, tag_id in enumerate(ids):
        t = np.array([-0.5 + 0.03 * i, -0.5, 6.0])
        bad = 4 <= i <= 9
        yield synth.render_scene(640, 480, K, [dict(id=tag_id, R=R, t=t)], background=120,
                                 motion_blur=(18, 10) if bad else None, exposure=2.5 if bad else 1.0, seed=i)


@pytest.mark.parametrize("tag_id", [15, 14])
def test_video_detector_reads_degraded_frames_by_the_track(tag_id):
    frames = list(_degrading_sequence([tag_id] * 12))
    alone = [[d.id for d in _certain(tagsight.detect(img), tag_id)] for img, _ in frames]
    assert alone == [[tag_id]] * 4 + [[]] * 6 + [[tag_id]] * 2  # the degraded ones are unsure alone
    vd = tagsight.VideoDetector()
    for i, (img, truth) in enumerate(frames):
        (d,) = vd.detect(img)
        assert d.id == tag_id and d.id_from_track == (4 <= i <= 9), (i, d)
        assert np.abs(d.corners - truth["tags"][0]["corners"]).max() < 1.5, i
        d.corners[:] = 0  # the caller's arrays are theirs: the track keeps its own copy
    assert d.to_dict().get("id_from_track") is None
    vd.reset()  # a new video: no track, so the degraded frames' IDs stay unsure
    assert [d.id_certain for d in vd.detect(frames[5][0])] == [False]


def test_detect_near_searches_a_window_in_image_coordinates():
    img, truth = _over_exposed(14, blur=0, exposure=1.0)
    tc = truth["tags"][0]["corners"]
    det = tagsight.Detector()
    (d,) = det.detect_near(img, tc + 5.0)  # a prediction 5 px off still covers the tag
    (full,) = det.detect(img)
    assert d.id == 14 and np.abs(d.corners - full.corners).max() < 0.01  # (a decimation grid shifted)
    assert np.allclose(d.homography @ [1, 1, 1], np.r_[d.corners[2], 1] * (d.homography @ [1, 1, 1])[2])
    assert det.detect_near(img, tc + 300.0) == []  # the window misses the tag
    assert det.detect_near(img, tc + 5000.0) == []  # ... or the image
    for bad in (tc[:3], np.full((4, 2), np.nan), "corners"):
        with pytest.raises(ValueError, match="quad"):
            det.detect_near(img, bad)


def test_video_detector_keeps_several_tags_apart():
    # Three tags, two of them with the same ID, through the same degraded stretch: each is found at its
    # own place in every frame, none twice.
    K = tagsight.default_camera(960, 480)
    R = synth._rotation_between(np.array([0.0, 0, 1]), np.array([0.2, -0.1, 1.0]))
    vd = tagsight.VideoDetector()
    for i in range(12):
        bad = 4 <= i <= 9
        tags = [dict(id=tid, R=R, t=np.array([x + 0.03 * i, -0.5, 9.0])) for tid, x in ((15, -3.6), (15, -0.5), (14, 2.6))]
        img, truth = synth.render_scene(960, 480, K, tags, background=120, motion_blur=(18, 10) if bad else None,
                                        exposure=2.5 if bad else 1.0, seed=i)
        dets = vd.detect(img)
        assert len(dets) == 3 and all(d.id_from_track == bad for d in dets), (i, dets)
        matched = set()
        for d in dets:
            j = min(range(3), key=lambda j: np.abs(d.corners - truth["tags"][j]["corners"]).max())
            assert truth["tags"][j]["id"] == d.id and np.abs(d.corners - truth["tags"][j]["corners"]).max() < 1.5
            matched.add(j)
        assert matched == {0, 1, 2}


def test_video_detector_follows_a_fast_tag():
    # A tag jumping 1.2 of its sides a frame: the memory follows it (one entry, the right velocity)
    # instead of keeping a stale twin per frame.
    K = tagsight.default_camera(640, 480)
    vd = tagsight.VideoDetector()
    for i in range(6):
        img, truth = synth.render_scene(640, 480, K, [dict(id=9, R=np.eye(3), t=np.array([-3.0 + 1.2 * i, -0.5, 8.0]))],
                                        background=120, seed=i)
        if i == 5:  # the prediction made after frame 4: moved by the right velocity, f·1.2/8 = 86.4 px a frame
            assert np.abs(pred - truth["tags"][0]["corners"]).max() < 1.0
        assert [d.id for d in vd.detect(img)] == [9]
        (fam, tid, pred), = vd.tracks()
        assert (fam, tid) == ("course", 9)


def test_video_detector_never_carries_an_id_over_black_cells_it_sees():
    # The tracked ID 15 is replaced by ID 0 (all ID cells black): the prior is contradicted and the
    # degraded frames report nothing or 0, never 15.
    vd = tagsight.VideoDetector()
    for i, (img, _) in enumerate(_degrading_sequence([15] * 4 + [0] * 8)):
        ids = [d.id for d in vd.detect(img)]
        assert ids == [15] if i < 4 else ids in ([], [0]), (i, ids)
    with pytest.raises(ValueError, match="memory"):
        tagsight.VideoDetector(memory=0)
    with pytest.raises(TypeError, match="Detector"):
        tagsight.VideoDetector(detector="fast")


def test_the_track_orients_a_tag_its_cells_cannot():
    """Tag0 frames 220 and 221: the bloom leaves the orientation corners as notches, and the likelihood
    reading's orientation is short of tau_orientation; near the track's prediction the prior on the
    rotation (its corners' order, docs/detect.md, "The track's prior") orients them: reported, ID 15 from
    the track, top edge within 30 degrees of the frame before's (a wrong orientation turns it by 90 or
    more). Frame by frame, neither is reported."""
    frames = _tag0_gray(set(range(200, 222)))
    det = tagsight.Detector()
    vd = tagsight.VideoDetector(det)
    prev = None
    for i in range(200, 222):
        dets = vd.detect(frames[i])
        if i in (220, 221):
            assert det.detect(frames[i]) == [], i
            assert len(dets) == 1 and dets[0].id == 15 and dets[0].id_from_track and dets[0].id_certain, (i, dets)
            a, b = dets[0].corners[1] - dets[0].corners[0], prev[1] - prev[0]
            turn = np.degrees(np.arccos(np.dot(a, b) / np.linalg.norm(a) / np.linalg.norm(b)))
            assert turn < 30, (i, turn)
        if dets:
            prev = dets[0].corners


def test_the_track_finds_a_border_a_bright_band_cut_in_two():
    """Tag0 frame 401: a bright band (bloom along the motion) crosses the tag and cuts its black border
    into two brackets, neither of them a quad, so no search finds it frame by frame. Near the track's
    prediction (about 0.3 of the tag's size off: the camera jerks) the edges of the predicted sides give
    it (`quad::fit_near`), the band's stretches hidden: reported as ID 15 from the track, flagged
    `occluded`, each corner within 0.1 of the tag's size of the midpoint of the frames either side (the
    tag moves 0.6 of its size a frame)."""
    frames = _tag0_gray(set(range(385, 403)))
    det = tagsight.Detector()
    vd = tagsight.VideoDetector(det)
    got = {}
    for i in range(385, 403):
        dets = [d for d in vd.detect(frames[i]) if d.id == 15]
        if dets:
            got[i] = dets[0]
    assert det.detect(frames[401]) == []
    assert 401 in got and got[401].id_from_track and got[401].id_certain and got[401].occluded, got.get(401)
    assert not got[400].occluded and not got[402].occluded
    mid = (got[400].corners + got[402].corners) / 2
    (ax, ay), (bx, by) = mid[2] - mid[0], mid[3] - mid[1]
    size = np.sqrt(abs(ax * by - ay * bx) / 2)
    assert np.linalg.norm(got[401].corners - mid, axis=1).max() < 0.1 * size


def test_cli_detect_tracks_tags_through_a_real_video():
    """Tag0.mp4 through `tagsight detect`: alone, the detector reports the tag in most frames, with an
    unsure ID (every candidate listed, 15 among them) where blur and clipping could hide a black cell;
    the track's prior makes those certain. Never another certain ID."""
    path = DATA / "course_artag" / "Tag0.mp4"
    runs = {}
    for flags in ((), ("--independent-frames",)):
        r = _cli("detect", str(path), "--json", *flags)
        assert r.returncode == 0, r.stderr
        recs = [json.loads(x) for x in r.stdout.splitlines()]
        assert len(recs) == 554
        dets = [d for x in recs for d in x["detections"]]
        assert all("id_certain" in d for d in dets)
        assert all(d["id"] == 15 for d in dets if d["id_certain"])
        assert all(15 in d["id_candidates"] for d in dets if not d["id_certain"])
        runs[flags] = recs
    tracked, alone = runs[()], runs[("--independent-frames",)]
    certain = lambda recs: sum(any(d["id_certain"] for d in x["detections"]) for x in recs)  # noqa: E731
    n_alone = sum(bool(x["detections"]) for x in alone)
    assert n_alone >= 0.88 * 554 and certain(alone) >= 0.6 * 554, (n_alone, certain(alone))  # 502, 375
    n_tracked = certain(tracked)
    assert n_tracked >= certain(alone) + 100, (certain(alone), n_tracked)  # 375 and 503
    flagged = sum(d.get("id_from_track", False) for x in tracked for d in x["detections"])
    assert flagged >= 60 and not any("id_from_track" in d for x in alone for d in x["detections"])
    # --bridge: the AR pipeline's tracker also follows the tag through frames it cannot read.
    r = _cli("detect", str(path), "--json", "--bridge")
    assert r.returncode == 0, r.stderr
    bridged = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(bridged) == 554 and all(d["id"] == 15 for x in bridged for d in x["detections"])
    n_bridged = sum(bool(x["detections"]) for x in bridged)
    aligned = [d for x in bridged for d in x["detections"] if d.get("bridged")]
    # 554, 11 (22 before the track's rotation prior read some of them instead, docs/detect.md)
    assert n_bridged >= 545 and len(aligned) >= 8, (n_tracked, n_bridged, len(aligned))
    assert all(d["margin"] == 0 for d in aligned)


# ------------------------------------------------------------------------------------- robustness


@pytest.mark.parametrize(
    "bad, exc",
    [
        (np.zeros((10, 10), np.float32), TypeError),
        (np.zeros((10, 10), bool), TypeError),
        (np.zeros((10, 10), np.uint16), TypeError),
        ([[0, 1], [2, 3]], TypeError),
        ("image.png", TypeError),
        (None, TypeError),
        (np.zeros((10, 10, 5), np.uint8), ValueError),
        (np.zeros((4, 4, 3, 1), np.uint8), ValueError),
        (np.zeros(10, np.uint8), ValueError),
    ],
)
def test_bad_images_raise_clear_errors(bad, exc):
    with pytest.raises(exc) as e:
        tagsight.detect(bad)
    assert "image" in str(e.value)


def test_degenerate_and_strided_images():
    for shape in [(0, 0), (0, 10), (1, 1), (3, 5000), (5000, 3), (7, 7, 3), (2, 2, 4), (16, 16, 1), (9, 9, 2)]:
        assert tagsight.detect(np.zeros(shape, np.uint8)) == []
    img, truth = _scene(12)
    gray = tagsight._core.to_gray(img)
    # Views with every kind of stride: crops, flips, transposes, every other row.
    big = np.zeros((H * 2, W * 2), np.uint8)
    big[::2, ::2] = gray
    tc = truth["tags"][0]["corners"]
    mirrored_x = np.column_stack([W - 1 - tc[:, 0], tc[:, 1]])
    transposed = tc[:, ::-1]
    for view, want in [
        (gray[::-1, ::-1], 12),
        (big[::2, ::2], 12),
        (np.asfortranarray(gray), 12),
        (gray[10:-10, 20:-20], 12),
        (img[:, :, ::-1], 12),  # RGB instead of BGR still has the tag in it
    ]:
        assert [d.id for d in tagsight.detect(view)] == [want]
    # A mirror image of a tag is the image of another valid tag (the design is mirror-symmetric but for
    # the orientation cell and the ID): one detection, its corners on the mirrored quad.
    for view, quad in [(gray[:, ::-1], mirrored_x), (gray.T, transposed)]:
        dets = tagsight.detect(view)
        assert len(dets) == 1
        d = np.linalg.norm(dets[0].corners[:, None, :] - quad[None, :, :], axis=2).min(axis=1)
        assert d.max() < 0.05


def test_fuzz_random_and_structured_images_no_false_tags():
    rng = np.random.default_rng(0)
    det = tagsight.Detector()
    for k in range(40):
        h, w = rng.integers(8, 300, 2)
        kind = k % 4
        if kind == 0:
            img = rng.integers(0, 256, (h, w), dtype=np.uint8)
        elif kind == 1:
            cell = int(rng.integers(2, 20))
            yy, xx = np.mgrid[0:h, 0:w]
            img = (((yy // cell + xx // cell) % 2) * 255).astype(np.uint8)
        elif kind == 2:
            # Blocky random binary cells: the most tag-like noise there is.
            cell = int(rng.integers(2, 12))
            cells = rng.integers(0, 2, (h // cell + 1, w // cell + 1)) * 230 + 15
            img = np.kron(cells, np.ones((cell, cell)))[:h, :w].astype(np.uint8)
        else:
            img = np.full((h, w), 200, np.uint8)
            # Black frames with blank insides.
            for _ in range(3):
                s = int(rng.integers(12, 80))
                y, x = rng.integers(0, max(1, h - s)), rng.integers(0, max(1, w - s))
                img[y : y + s, x : x + s] = 20
                b = s // 4
                img[y + b : y + s - b, x + b : x + s - b] = 220
        assert det.detect(img) == [], k


def test_large_image():
    img = np.full((4000, 6000), 128, np.uint8)
    sc, truth = _scene(5)
    gray = tagsight._core.to_gray(sc)
    img[1000 : 1000 + H, 2000 : 2000 + W] = gray
    dets = tagsight.detect(img)
    assert [d.id for d in dets] == [5]
    assert np.linalg.norm(dets[0].corners - truth["tags"][0]["corners"] - [2000, 1000], axis=1).max() < 0.05


def test_detector_parameters_are_validated():
    with pytest.raises(ValueError, match="decimate"):
        tagsight.Detector(decimate=0)
    with pytest.raises(ValueError, match="decimate"):
        tagsight.Detector(decimate=-1)
    with pytest.raises(ValueError, match="min_tag_size"):
        tagsight.Detector(min_tag_size=2)
    with pytest.raises(ValueError, match="min_contrast"):
        tagsight.Detector(min_contrast=300)
    with pytest.raises(ValueError):
        tagsight.detect(_scene()[0], camera=[[1, 2], [3, 4]])
    with pytest.raises(ValueError, match="tag_size"):
        tagsight.detect(_scene()[0], camera=K, tag_size=0)
    d = tagsight.Detector(decimate=1, threads=1)
    assert d.params["decimate"] == 1 and d.params["threads"] == 1
    assert "Detector(" in repr(d)


# -------------------------------------------------------------------------------------------- CLI


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "tagsight", *args], capture_output=True, text=True, cwd=cwd)


def test_cli_detect_json_images_and_errors(tmp_path):
    from tagsight.video import write_image

    img, truth = _scene(6)
    good = tmp_path / "good.png"
    write_image(good, img)
    corrupt = tmp_path / "corrupt.jpg"
    corrupt.write_bytes(b"\xff\xd8 this is not a jpeg")
    cam = tmp_path / "cam.json"
    cam.write_text(json.dumps({"K": K.tolist(), "dist": [0, 0, 0, 0, 0]}))
    r = _cli("detect", str(good), str(tmp_path / "missing.png"), str(corrupt), str(good), "--json",
             "--camera", str(cam), "--tag-size", "0.1")
    assert r.returncode != 0
    lines = [json.loads(x) for x in r.stdout.splitlines()]
    assert len(lines) == 2 and all(x["image"] == str(good) for x in lines)  # the other inputs still processed
    d = lines[0]["detections"][0]
    assert d["id"] == 6 and np.allclose(d["corners"], truth["tags"][0]["corners"], atol=0.05)
    assert np.allclose(d["pose"]["t"], np.asarray(truth["tags"][0]["t"]) * 0.1, atol=0.01)
    err = r.stderr.strip().splitlines()
    assert len(err) == 2 and all(e.startswith("tagsight: error: ") for e in err), r.stderr
    assert "Traceback" not in r.stderr
    # The readable table.
    r = _cli("detect", str(good), "--camera", f"{K[0,0]},{K[1,1]},{K[0,2]},{K[1,2]}")
    assert r.returncode == 0 and "id  6" in r.stdout and "reproj" in r.stdout
    # Bad camera spec: one line, non-zero.
    r = _cli("detect", str(good), "--camera", "1,2,3")
    assert r.returncode != 0 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr


def test_cli_detect_video_frames_and_truncated_video(tmp_path):
    from tagsight.video import open_sink

    frames = [img for img, _ in synth.handheld_sequence(12, width=320, height=240, seed=3)]
    video = tmp_path / "v.mp4"
    with open_sink(video, fps=30) as sink:
        for f in frames:
            sink.write(f)
    r = _cli("detect", str(video), "--json")
    assert r.returncode == 0, r.stderr
    recs = [json.loads(x) for x in r.stdout.splitlines()]
    assert [x["frame"] for x in recs] == list(range(12))
    assert sum(1 for x in recs if [d["id"] for d in x["detections"]] == [15]) >= 10
    # Cut the file short: the frames that decode come out, a warning, no traceback.
    data = video.read_bytes()
    cut = tmp_path / "cut.mp4"
    cut.write_bytes(data[: len(data) * 2 // 3])
    r = _cli("detect", str(cut), "--json")
    assert "Traceback" not in r.stderr
    assert 0 < len(r.stdout.splitlines()) < 12 or r.returncode != 0


def test_border_ruler_undoes_clipping_bias():
    """Paper over-exposed 1.6x (clipped at 255, ink at ~45), no blur: the gradient centroid of every clipped
    edge sits on the black side (the quad shrinks by ~0.25 px); the border-as-ruler step (refine.rs) puts the
    corners back within 0.03 px median. Also with a σ = 0.8 px blur and with 6 px of motion blur on top."""
    rng = np.random.default_rng(3)
    W, H = 1280, 720
    K = tagsight.default_camera(W, H)

    def median_error(detector, **render):
        errs = []
        for i in range(12):
            s = synth.random_sheet(rng, K, W, H, (60, 200), 45)
            s["black"], s["white"] = 28.0, 235.0
            img, tr = synth.render_scene(W, H, K, [s], background=128, exposure=1.6, seed=i, **render)
            gt = tr["tags"][0]["corners"]
            d = [d for d in detector.detect(img) if np.linalg.norm(d.corners - gt, axis=1).max() < 3]
            assert len(d) == 1, f"frame {i}: tag not found"
            errs += list(np.linalg.norm(d[0].corners - gt, axis=1))
        return float(np.median(errs))

    plain = tagsight.Detector(refine_ruler=False)
    ruled = tagsight.Detector()
    assert median_error(plain) > 0.15
    assert median_error(ruled) < 0.03
    assert median_error(ruled, gaussian_blur=0.8) < 0.03
    assert median_error(ruled, motion_blur=(6, 30)) < 0.05


def test_border_model_under_clipping_and_heavy_motion_blur():
    """Paper over-exposed 1.6x and 12 px of motion blur in any direction on 60-200 px tags: the white ring is
    narrower than the blur, the border-as-ruler's premise fails, and the border's forward model (refine.rs,
    border_fit) fits each side's cross-profile under its own edge-spread function and the clipped tone
    response (refine_border_model, off by default: see its doc). Without it: median 0.157 px, p90 1.07 px;
    with it 0.078 / 0.31."""
    rng = np.random.default_rng(3)
    W, H = 1280, 720
    K = tagsight.default_camera(W, H)
    det = tagsight.Detector(refine_border_model=True)
    errs = []
    for i in range(24):
        s = synth.random_sheet(rng, K, W, H, (60, 200), 45)
        s["black"], s["white"] = 28.0, 235.0
        img, tr = synth.render_scene(W, H, K, [s], background=128, exposure=1.6, seed=i,
                                     motion_blur=(12, float(rng.uniform(0, 180))))
        gt = tr["tags"][0]["corners"]
        d = [d for d in det.detect(img) if np.linalg.norm(d.corners - gt, axis=1).max() < 3]
        assert len(d) == 1, f"frame {i}: tag not found"
        errs += list(np.linalg.norm(d[0].corners - gt, axis=1))
    assert np.median(errs) < 0.12
    assert np.percentile(errs, 90) < 0.5


def test_overexposed_motion_preset_targets():
    """The hand-held course footage preset (75-210 px, motion blur <= 12 px, paper 1.3-1.6x clipped): every
    tag found with its ID, corners to issue 10's 0.15 px median, and the tail the forward model removed
    (p90 0.69 px without it, the default, 0.26 with it)."""
    for model, p90 in ((False, None), (True, 0.45)):
        det = tagsight.Detector(refine_border_model=model)
        s = summary(evaluate("overexposed_motion", 50, seed=100, detector=det, with_pose=False))
        assert s["recall"] >= 0.99
        assert s["false_positives"] == 0 and s["wrong_id"] == 0
        assert s["corner_rms_median"] <= 0.15
        if p90 is not None:
            assert s["corner_rms_p90"] < p90


def test_ids_in_use_are_the_only_hypotheses(tmp_path):
    """ids=: a degraded ID-15 tag (18 px motion blur, 2.5x exposure) reads as an unsure ID without a prior
    (its black cells could be hidden), as 15 certain with ids=[15], as unsure between the two when two IDs
    in use are both compatible; a clean tag of another ID is dropped; ID 0's black cells contradict 15."""
    img, truth = _over_exposed(15)
    assert [d.id_certain for d in tagsight.Detector().detect(img)] == [False]
    (d,) = tagsight.Detector(ids=[15]).detect(img)
    assert d.id == 15 and not d.id_from_track and np.abs(d.corners - truth["tags"][0]["corners"]).max() < 1.5
    assert [x.id for x in tagsight.detect(img, ids=[15])] == [15]
    (u,) = tagsight.Detector(ids=[15, 7]).detect(img)  # both compatible: reported, unsure between them
    assert not u.id_certain and u.id_candidates == [15, 7]
    img0, _ = _over_exposed(0)
    assert tagsight.Detector(ids=[15]).detect(img0) == []
    clean, t6 = _scene(6)
    assert [x.id for x in tagsight.Detector(ids=[6, 9]).detect(clean)] == [6]
    assert tagsight.Detector(ids=[9]).detect(clean) == []
    assert tagsight.Detector(ids="0-3,9").params["ids"] == [0, 1, 2, 3, 9]
    for bad in ([], [16], [-1], "x", "3-1", [True], 5):
        with pytest.raises(ValueError, match="ids"):
            tagsight.Detector(ids=bad)
    # CLI: --ids on detect (and ar); bad lists are one line, exit 2.
    from tagsight.video import write_image

    p = tmp_path / "degraded.png"
    write_image(p, img)
    r = _cli("detect", str(p), "--json", "--ids", "15")
    assert r.returncode == 0 and [x["id"] for x in json.loads(r.stdout)["detections"]] == [15], r.stderr
    for bad in ("", "16", "a,b", "5-2"):
        for cmd in (["detect", str(p)], ["ar", str(p), "-o", str(tmp_path / "o.png")]):
            r = _cli(*cmd, "--ids", bad)
            assert r.returncode == 2 and r.stderr.count("\n") == 1 and "--ids" in r.stderr, (bad, r.stderr)
            assert "Traceback" not in r.stderr


def test_pose_ambiguity_is_judged_against_the_corners_noise():
    """Each detection carries its corners' noise (from the edge fits); its pose's log-likelihood ratio of
    best over alternative is Σ(‖r_alt‖² − ‖r_best‖²)/(2σ²), and a pose is flagged ambiguous below
    AMBIGUITY_LLR. On small noisy tags most poses far off are flagged; on normal tags almost none is."""
    flagged, far, far_flagged, n = {}, 0, 0, {}
    for preset in ("standard", "hard"):
        flagged[preset] = n[preset] = 0
        for img, tr in synth.make_dataset(preset, 60, seed=404):
            for t, d in match(tagsight.detect(img, camera=tr["K"]), tr["tags"])[0]:
                if d is None:
                    continue
                assert d.corner_sigma.shape == (4,) and (d.corner_sigma > 0).all()
                p = d.pose
                n[preset] += 1
                flagged[preset] += p.ambiguous
                if rotation_error_deg(p.R, t["R"]) > 5:
                    far += 1
                    far_flagged += p.ambiguous
                if p.alternative is not None:
                    obj = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
                    r = lambda q: ((tagsight.project(obj, tr["K"], q.R, q.t) - d.corners) ** 2).sum(1)
                    want = ((r(p.alternative) - r(p)) / (2 * np.maximum(d.corner_sigma, 1e-3) ** 2)).sum()
                    assert np.isclose(p.log_likelihood_ratio, want, rtol=1e-6, atol=1e-6)
                    assert p.ambiguous == (p.log_likelihood_ratio < tagsight.AMBIGUITY_LLR)
                    js = d.to_dict()["pose"]
                    assert js["ambiguous"] == p.ambiguous and "alternative" in js
    assert flagged["standard"] <= 0.05 * n["standard"]
    assert far >= 5 and far_flagged >= 0.7 * far, (far, far_flagged)
    # Without a noise level there is no verdict.
    img, tr = synth.make_dataset("standard", 1, seed=1).__next__()
    (d,) = tagsight.detect(img)
    assert tagsight.estimate_pose(d.corners, tr["K"]).log_likelihood_ratio is None
    assert tagsight.estimate_pose(d.corners, tr["K"], corner_sigma=0.05).log_likelihood_ratio is not None


def test_debug_shows_each_candidate_and_why_it_was_rejected(tmp_path):
    from tagsight.video import read_image, write_image

    img, _ = _over_exposed(0)
    cands = tagsight.Detector(ids=[15]).debug(img)  # ID 0's black cells contradict 15
    # The tag's quad from the first search, and where its paper clips, the second search's too (each listed).
    not_in_use = [c for c, o in cands if o == "an ID not in use"]
    assert 1 <= len(not_in_use) <= 2 and np.ptp([q.mean(axis=0) for q in not_in_use], axis=0).max() < 3
    c = not_in_use[0]
    assert c.shape == (4, 2) and all(isinstance(o, str) for _, o in cands)
    assert [o for _, o in tagsight.Detector().debug(img) if not isinstance(o, str)] == [0]
    clean, _ = _scene(6)
    assert [o for _, o in tagsight.Detector().debug(clean) if not isinstance(o, str)] == [6]
    p, out = tmp_path / "deg.png", tmp_path / "deg.debug.png"
    write_image(p, img)
    r = _cli("detect", str(p), "--debug", str(out), "--ids", "15")
    assert r.returncode == 0 and "rejected: an ID not in use" in r.stdout and out.exists(), r.stderr
    ann = read_image(out)
    assert ann.shape == img.shape and (np.abs(ann.astype(int) - img).sum(axis=2) > 0).any()
    # Red outline where the candidate was (BGR: red is channel 2).
    red = (ann[:, :, 2] > 200) & (ann[:, :, 1] < 80)
    assert red[int(c[:, 1].min()) - 3:int(c[:, 1].max()) + 4, int(c[:, 0].min()) - 3:int(c[:, 0].max()) + 4].sum() > 100
    for bad in ([str(p), str(p), "--debug", str(out)], [str(p), "--debug", str(tmp_path / "x.jpg")],
                [str(p), "--debug", str(p)]):
        r = _cli("detect", *bad)
        assert r.returncode == 2 and r.stderr.count("\n") == 1 and "Traceback" not in r.stderr, (bad, r.stderr)


def test_a_tag_touching_the_picture_edge_is_said_so(tmp_path):
    """The reference marker on its own (its black border is the picture's edge) is not read — a tag needs
    paper around it — and "no tags" says why, with the ID it reads as on paper; --debug too. A tag cut by
    the edge shows in --debug as a quad touching the image border."""
    ref = DATA / "course_artag" / "ref_marker.png"
    r = _cli("detect", str(ref))
    assert r.returncode == 0 and "no tags (a tag touches the picture's edge" in r.stdout and "ID 15" in r.stdout
    r = _cli("detect", str(ref), "--debug", str(tmp_path / "d.png"))
    assert r.returncode == 0 and "ID 15" in r.stdout, r.stdout
    # An ordinary scene without a tag gets no such note.
    empty = tmp_path / "empty.png"
    from tagsight.video import write_image

    write_image(empty, np.full((120, 160, 3), 200, np.uint8))
    r = _cli("detect", str(empty))
    assert r.returncode == 0 and r.stdout.strip().endswith("no tags"), r.stdout
    # Cut by the border (synth preset "cut": a corner outside the frame): the search skips it, debug says so.
    P = synth.PRESETS["cut"]
    rng = np.random.default_rng(1)
    said = 0
    for _ in range(8):
        img, truth = synth.render_scene(**P.make(rng, *P.size))
        assert tagsight.detect(img) == [] or all(d.id == truth["tags"][0]["id"] for d in tagsight.detect(img))
        said += any(o == "touches the image border (a tag needs light paper around it)"
                    for _, o in tagsight.Detector().debug(img))
    assert said >= 6
