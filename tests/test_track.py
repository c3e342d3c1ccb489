"""Tracking: One-Euro filter, bridging aligner, tracker state machine, temporally consistent poses."""

import math

import cv2
import numpy as np
import pytest

import tagsight
from tagsight.track import OneEuroFilter, Tracker, align_tag, choose_pose


def test_one_euro_reduces_jitter_with_little_lag():
    rng = np.random.default_rng(1)
    f = OneEuroFilter()
    dt = 1 / 30
    raw, out = [], []
    for i in range(300):
        # Noise at the detector's scale (a few hundredths of a pixel; the defaults are tuned for it).
        x = np.array([[100.0, 50.0]] * 4) + rng.normal(0, 0.05, (4, 2))
        y = f(i * dt, x)
        assert y.shape == (4, 2)
        if i > 30:
            raw.append(x - [100, 50])
            out.append(y - [100, 50])
    assert np.var(out) < 0.5 * np.var(raw)
    # A 300 px/s pan: after settling, the lag is about a pixel (a plain 1.5 Hz low-pass lags ~32 px).
    f = OneEuroFilter()
    for i in range(60):
        t = i * dt
        y = f(t, [[300 * t, 0.0]])
    lag = 300 * t - y[0, 0]
    assert 0 < lag < 1.5
    with pytest.raises(ValueError):
        f(t + dt, [[1.0, 2.0], [3.0, 4.0]])  # shape changed
    with pytest.raises(ValueError):
        f(t - 1.0, [[1.0, 2.0]])  # time went backwards
    with pytest.raises(ValueError):
        OneEuroFilter(min_cutoff=-1)


def _texture(h, w, seed=3):
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (h // 8 + 1, w // 8 + 1), dtype=np.uint8)
    img = cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    return cv2.GaussianBlur(img, (0, 0), 1.2)


def test_aligner_recovers_a_known_homography():
    h, w = 360, 480
    base = _texture(h * 2, w * 2)  # the world plane, sampled finer than the frames
    # Frame k sees the plane through homography Hk (plane → image).
    S = np.diag([0.5, 0.5, 1.0])
    H0 = S
    c, s = math.cos(0.03), math.sin(0.03)
    M = np.array([[1.02 * c, -s, 6.4], [s, 0.99 * c, -3.7], [1.5e-5, -1e-5, 1.0]])
    H1 = M @ S
    f0 = cv2.warpPerspective(base, H0, (w, h), flags=cv2.INTER_LINEAR)
    f1 = cv2.warpPerspective(base, H1, (w, h), flags=cv2.INTER_LINEAR)
    plane_quad = np.array([[300, 250], [560, 250], [560, 510], [300, 510]], float)

    def proj(H, q):
        p = np.c_[q, np.ones(4)] @ H.T
        return p[:, :2] / p[:, 2:]

    c0, truth = proj(H0, plane_quad), proj(H1, plane_quad)
    m = 0.25  # a margin the frames (and the crop below) hold; the default 1.5 tag sides reach past them
    a = align_tag(f0, c0, f1, c0, margin=m)
    assert np.abs(a.corners - truth).max() < 0.1
    assert a.score > 0.95 and a.converged
    # A BGR frame works the same.
    b = align_tag(cv2.cvtColor(f0, cv2.COLOR_GRAY2BGR), c0, cv2.cvtColor(f1, cv2.COLOR_GRAY2BGR), c0, margin=m)
    assert np.abs(b.corners - truth).max() < 0.1
    # Against an unrelated frame the score is low, so the pipeline rejects it.
    other = _texture(h, w, seed=99)
    try:
        bad = align_tag(f0, c0, other, c0, margin=m)
        assert bad.score < 0.5
    except tagsight.DegenerateError:
        pass
    with pytest.raises(ValueError):
        align_tag(f0, c0[:3], f1)
    # The previous frame may be a crop around the tag (corners in its coordinates).
    crop = f0[90:300, 110:320]
    c = align_tag(crop, c0 - (110, 90), f1, c0, margin=m)
    assert np.abs(c.corners - truth).max() < 0.1
    with pytest.raises(ValueError):
        align_tag(f0, c0, f1, c0 + 1000)  # predicted far off the frame


def test_tracker_states_and_prediction():
    tr = Tracker(max_bridge=2)
    q = np.array([[10, 10], [50, 10], [50, 50], [10, 50]], float)
    tr.detected(4, 0.0, q)
    tr.detected(4, 0.1, q + [2, 0])  # 20 px/s to the right
    assert tr.state(4) == "detected" and tr.ids() == [4]
    pred = tr.predict(4, 0.2)
    assert np.allclose(pred[:, 0], q[:, 0] + 4)
    assert tr.bridged(4, 0.2, pred) is not None and tr.state(4) == "bridged"
    assert tr.bridged(4, 0.3, pred) is not None
    assert tr.bridged(4, 0.4, pred) is None  # third bridged frame in a row: lost
    assert tr.state(4) == "lost" and tr.ids() == []
    tr.prune()
    assert 4 not in tr
    with pytest.raises(ValueError):
        tr.bridged(4, 0.5, q)


def _project(K, R, t, pts):
    p = (K @ (R @ pts.T + t[:, None])).T
    return p[:, :2] / p[:, 2:]


def _rot(rvec):
    return cv2.Rodrigues(np.asarray(rvec, float))[0]


def _angle(A, B):
    return math.degrees(math.acos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1)))


@pytest.mark.parametrize("tilt,distance", [(0.25, 14.0), (0.25, 18.0), (0.3, 14.0)])
def test_pose_choice_never_flips_where_lowest_error_does(tilt, distance):
    # A small tag (45-55 px) with noisy corners (0.3 px): the two planar-ambiguity poses have similar
    # errors and picking the lower error each frame flips the pose back and forth; the track keeps the
    # branch consistent with the previous frame (and the true one).
    K = np.array([[800.0, 0, 320], [0, 800, 240], [0, 0, 1]])
    obj = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    R_true = _rot([tilt, 0.05, 0.0])
    t_true = np.array([-0.5, -0.5, distance])
    clean = _project(K, R_true, t_true, obj)
    rng = np.random.default_rng(5)
    tr = Tracker(smooth=False)
    flips_track = flips_min = far = 0
    prev_track = prev_min = None
    for i in range(80):
        c = clean + rng.normal(0, 0.3, (4, 2))
        pose = tagsight.estimate_pose(c, K)
        alt = pose.alternative
        assert alt is not None
        tr.detected(0, i / 30, c)
        k = tr.choose_pose(0, [pose.R, alt.R], [pose.reprojection_error, alt.reprojection_error])
        chosen = pose if k == 0 else alt
        if prev_track is not None and _angle(prev_track, chosen.R) > 15:
            flips_track += 1
        if prev_min is not None and _angle(prev_min, pose.R) > 15:
            flips_min += 1
        far += _angle(chosen.R, R_true) > 12
        prev_track, prev_min = chosen.R, pose.R
    assert flips_min >= 3, "the sequence should be ambiguous enough to flip the lowest-error choice"
    assert flips_track <= 1  # at most the one switch away from a wrong first pick
    assert far <= 10


def test_choose_pose_function():
    a, b = _rot([0.3, 0, 0]), _rot([-0.3, 0, 0])
    assert choose_pose(None, [a, b], [0.5, 0.4]) == 1
    assert choose_pose(_rot([0.28, 0, 0]), [a, b], [0.5, 0.4]) == 0
    assert choose_pose(_rot([0.28, 0, 0]), [a, b], [9.0, 0.4]) == 1
    with pytest.raises(ValueError):
        choose_pose(None, [], [])


def test_smooth_poses_fills_short_gaps_and_keeps_close_to_the_truth():
    # A hand-held clip; two frames' records removed: they come back as "interpolated" records whose pose
    # is near the truth, the other frames' poses stay as accurate as the raw ones (no lag).
    import math

    import tagsight
    from tagsight import synth
    from tagsight.track import smooth_poses

    seq = list(synth.handheld_sequence(30, 640, 480, seed=5))
    K = np.asarray(seq[0][1]["K"])
    pipe = tagsight.ARPipeline(camera=K, cube=False)
    frames = [(tr["time"], pipe.process(f, tr["time"], draw=False)[1]) for f, tr in seq]
    assert all(len(recs) == 1 for _, recs in frames)
    frames[12] = (frames[12][0], [])
    frames[13] = (frames[13][0], [])
    out = smooth_poses(frames, K)
    err = lambda R, i: math.degrees(tagsight.rotation_angle(R, np.asarray(seq[i][1]["tags"][0]["R"])))  # noqa: E731
    for i in (12, 13):
        (r,) = out[i][1]
        assert r["state"] == "interpolated" and r["smoothed"] and err(r["_pose"].R, i) < 1.0
        true_c = np.asarray(seq[i][1]["tags"][0]["corners"])
        assert np.abs(np.asarray(r["corners"]) - true_c).max() < 3.0
    raw = [err(recs[0]["_pose"].R, i) for i, (_, recs) in enumerate(frames) if recs]
    sm = [err(recs[0]["_pose"].R, i) for i, (_, recs) in enumerate(out) if i not in (12, 13)]
    assert np.median(sm) <= np.median(raw) + 0.05 and max(sm) < 1.0
    assert frames[12][1] == []  # the input is not changed
    with pytest.raises((TypeError, ValueError), match="pose_noise_px"):
        smooth_poses(frames, K, pose_noise_px="a lot")
    with pytest.raises(ValueError, match="unknown|no parameter|not a parameter"):
        smooth_poses(frames, K, noise=1.0)
