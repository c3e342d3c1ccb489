"""Geometry: homography, pose from homography, projection, cameras — against synthetic ground truth and
OpenCV (cv2) as an oracle."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tagsight as ts
from tagsight import DegenerateError

# The real intrinsics published with the course video (../shared/data/course_artag/README.md), with skew.
K_REAL = np.array(
    [
        [1406.08415449821, 2.20679787308599, 1014.13643417416],
        [0.0, 1417.99930662800, 566.347754321696],
        [0.0, 0.0, 1.0],
    ]
)
# OpenCV's camera model has no skew: cv2.projectPoints, undistortPoints and solvePnP read only fx, fy,
# cx, cy (see test_opencv_ignores_skew). Comparisons with cv2 therefore use K_REAL without its skew.
K_NOSKEW = K_REAL.copy()
K_NOSKEW[0, 1] = 0.0
DIST = np.array([-0.21, 0.07, 0.0012, -0.0009, -0.01])
SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def apply_h(H, pts):
    p = np.c_[pts, np.ones(len(pts))] @ H.T
    return p[:, :2] / p[:, 2:]


def transfer_cost(H, src, dst):
    return float(((apply_h(H, src) - dst) ** 2).sum())


def rot_err_deg(A, B):
    return float(np.degrees(np.arccos(np.clip((np.trace(A.T @ B) - 1) / 2, -1, 1))))


def random_pose(rng, max_tilt_deg=60.0, dist_range=(3.0, 12.0)):
    """A camera looking at the unit tag from a random direction (tilt up to max_tilt_deg)."""
    ax = rng.normal(size=3)
    ax /= np.linalg.norm(ax)
    R = ts.rodrigues(ax * np.radians(rng.uniform(0, max_tilt_deg)))
    d = rng.uniform(*dist_range)
    t = np.array([rng.uniform(-0.3, 0.3) * d, rng.uniform(-0.2, 0.2) * d, d]) - R @ np.array([0.5, 0.5, 0.0])
    return R, t


def ippe_square(img, K, dist=None, side=1.0):
    """cv2.solvePnP(IPPE_SQUARE), converted from OpenCV's centred y-up square frame to the handout's."""
    s = side
    obj = np.array([[-s / 2, s / 2, 0], [s / 2, s / 2, 0], [s / 2, -s / 2, 0], [-s / 2, -s / 2, 0]])
    ok, rv, tv = cv2.solvePnP(obj, img.astype(np.float64), K, dist, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert ok
    Rc = cv2.Rodrigues(rv)[0]
    # P_cv = D P_handout + c
    D = np.diag([1.0, -1.0, -1.0])
    c = np.array([-s / 2, s / 2, 0.0])
    return Rc @ D, tv.ravel() + Rc @ c


# --------------------------------------------------------------------------------------------------
# homography


H_TRUE = np.array([[120.0, 15.0, 640.0], [-8.0, 130.0, 360.0], [0.02, -0.03, 1.0]])


def test_homography_four_points_exact():
    dst = apply_h(H_TRUE, SQUARE)
    H = ts.homography(SQUARE, dst)
    assert H.shape == (3, 3) and H.dtype == np.float64
    assert H[2, 2] == 1.0
    np.testing.assert_allclose(H, H_TRUE, rtol=1e-10, atol=1e-10)
    np.testing.assert_allclose(H, cv2.getPerspectiveTransform(SQUARE.astype(np.float32), dst.astype(np.float32)), rtol=1e-4, atol=1e-6)


def test_homography_many_points_exact_and_float32():
    rng = np.random.default_rng(1)
    src = rng.uniform(-0.5, 1.5, size=(25, 2))
    dst = apply_h(H_TRUE, src)
    np.testing.assert_allclose(ts.homography(src, dst), H_TRUE, rtol=1e-9, atol=1e-9)
    H32 = ts.homography(src.astype(np.float32), dst.astype(np.float32))
    assert H32.dtype == np.float64
    np.testing.assert_allclose(H32, H_TRUE, rtol=1e-3, atol=1e-3)
    # Lists are fine too.
    np.testing.assert_allclose(ts.homography(SQUARE.tolist(), apply_h(H_TRUE, SQUARE).tolist()), H_TRUE, rtol=1e-10)


def test_lm_never_worse_than_cv2_findhomography_on_noise():
    rng = np.random.default_rng(2)
    for trial in range(150):
        H = H_TRUE * rng.uniform(0.9, 1.1, size=(3, 3))
        H[2, 2] = 1
        n = int(rng.integers(5, 40))
        src = rng.uniform(-0.2, 1.2, size=(n, 2))
        dst = apply_h(H, src) + rng.normal(scale=rng.uniform(0.2, 3.0), size=(n, 2))
        ours = transfer_cost(ts.homography(src, dst), src, dst)
        cvH = cv2.findHomography(src, dst, 0)[0]
        theirs = transfer_cost(cvH, src, dst)
        assert ours <= theirs * (1 + 1e-9) + 1e-12, (trial, ours, theirs)
        # ... and the refinement did something: never worse than the plain DLT.
        dlt = transfer_cost(ts.homography(src, dst, refine=False), src, dst)
        assert ours <= dlt * (1 + 1e-12)


def test_raw_dlt_badly_conditioned_in_pixels():
    """normalize=False is the handout's DLT on raw pixel coordinates: on exact data its error is orders
    of magnitude above the normalised DLT's, and A's condition number shows why."""
    rng = np.random.default_rng(3)
    H = np.array([[0.9, 0.1, 300.0], [0.05, 1.1, 200.0], [1e-4, 2e-4, 1.0]])
    raw_err, norm_err = [], []
    for _ in range(20):
        src = rng.uniform(0, 1920, size=(20, 2))
        dst = apply_h(H, src)
        raw_err.append(np.abs(apply_h(ts.homography(src, dst, normalize=False, refine=False), src) - dst).max())
        norm_err.append(np.abs(apply_h(ts.homography(src, dst, refine=False), src) - dst).max())
    assert np.median(raw_err) > 100 * np.median(norm_err)
    assert np.median(raw_err) < 1e-3  # still a usable homography, just imprecise

    src = rng.uniform(0, 1920, size=(20, 2))
    dst = apply_h(H, src)
    # The handout's A (eq. 7) and Hartley's normalisation, as tagsight computes them.
    A = ts.dlt_matrix(src, dst)
    assert A.shape == (40, 9) and np.abs(A @ (H / H[2, 2]).ravel()).max() < 1e-6 * np.abs(A).max()
    (sn, Ts), (dn, Td) = ts.hartley_normalize(src), ts.hartley_normalize(dst)
    np.testing.assert_allclose(sn.mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(sn, axis=1).mean(), np.sqrt(2))
    np.testing.assert_allclose(apply_h(Ts, src), sn, atol=1e-12)
    c_raw = np.linalg.cond(A)
    c_norm = np.linalg.cond(ts.dlt_matrix(sn, dn))
    assert c_raw > 1e4 * c_norm


def test_homography_properties_scale_sign_order_inverse():
    dst = apply_h(H_TRUE, SQUARE)
    H = ts.homography(SQUARE, dst)
    # Scaling dst by s gives diag(s, s, 1) H: H is determined up to scale, normalised to H[2,2] = 1.
    S = np.diag([3.0, 3.0, 1.0])
    np.testing.assert_allclose(ts.homography(SQUARE, dst * 3.0), S @ H, rtol=1e-9)
    # A mirrored dst gives a negative determinant, but still H[2,2] = +1.
    Hm = ts.homography(SQUARE, dst * [-1.0, 1.0])
    assert Hm[2, 2] == 1.0 and np.linalg.det(Hm) < 0
    # Point order: a permutation of the correspondences gives the same H.
    perm = [2, 0, 3, 1]
    np.testing.assert_allclose(ts.homography(SQUARE[perm], dst[perm]), H, rtol=1e-10)
    # Inverse direction.
    Hi = ts.homography(dst, SQUARE)
    np.testing.assert_allclose(Hi, np.linalg.inv(H) / np.linalg.inv(H)[2, 2], rtol=1e-8, atol=1e-12)


def test_homography_h33_zero():
    """If the src origin maps to infinity, H[2,2] = 1 is impossible: H comes back with unit norm."""
    H = np.array([[1.0, 0.2, 3.0], [0.1, 1.0, 2.0], [0.5, 0.5, 0.0]])
    src = np.array([[1.0, 0.0], [2.0, 0.5], [1.5, 2.0], [0.3, 1.0]])
    E = ts.homography(src, apply_h(H, src))
    assert abs(np.linalg.norm(E) - 1) < 1e-12
    np.testing.assert_allclose(apply_h(E, src), apply_h(H, src), atol=1e-9)


convex_quads = st.tuples(
    st.floats(50, 400), st.floats(50, 400), st.floats(0, 2 * np.pi), st.floats(0.2, 0.9), st.floats(-0.4, 0.4)
)


@settings(max_examples=60, deadline=None)
@given(convex_quads, st.floats(0, 500), st.floats(0, 500))
def test_homography_round_trip_property(q, ox, oy):
    w, h, ang, squash, shear = q
    c, s = np.cos(ang), np.sin(ang)
    A = np.array([[c, -s], [s, c]]) @ np.array([[1, shear], [0, squash]])
    src = np.array([[0, 0], [w, 0], [w, h], [0, h]], dtype=float)
    dst = src @ A.T + [ox, oy]
    dst[2] += [w * 0.1, -h * 0.05]  # a projective (non-affine) distortion, still convex
    H = ts.homography(src, dst)
    assert H[2, 2] == 1.0
    np.testing.assert_allclose(apply_h(H, src), dst, atol=1e-8 * (1 + np.abs(dst).max()))
    Hi = ts.homography(dst, src)
    np.testing.assert_allclose(apply_h(Hi, apply_h(H, src)), src, atol=1e-7 * (1 + w + h))


def test_homographies_batch_matches_single_and_cv2():
    rng = np.random.default_rng(4)
    B = 500
    src = np.tile(SQUARE, (B, 1, 1)) * 100
    dst = src + rng.uniform(-30, 30, size=(B, 4, 2)) + 300
    Hs = ts.homographies(src, dst)
    assert Hs.shape == (B, 3, 3) and Hs.dtype == np.float64
    for b in range(0, B, 37):
        np.testing.assert_allclose(Hs[b], ts.homography(src[b], dst[b]), rtol=1e-12, atol=1e-12)
        cvH = cv2.findHomography(src[b], dst[b], 0)[0]
        np.testing.assert_allclose(Hs[b], cvH, rtol=1e-4, atol=1e-6)
        # The exact 4-point solution maps the corners at least as precisely as OpenCV's.
        ours = np.abs(apply_h(Hs[b], src[b]) - dst[b]).max()
        assert ours < 1e-9 and ours <= np.abs(apply_h(cvH, src[b]) - dst[b]).max() + 1e-12
    H32 = ts.homographies(src.astype(np.float32), dst.astype(np.float32))
    for b in range(0, B, 37):
        np.testing.assert_allclose(apply_h(H32[b], src[b]), dst[b], atol=1e-3)  # float32 input rounding
    # N > 4 per item (LM path), and an empty batch.
    src8 = rng.uniform(0, 1, size=(10, 8, 2))
    dst8 = np.stack([apply_h(H_TRUE, s) for s in src8])
    np.testing.assert_allclose(ts.homographies(src8, dst8), np.broadcast_to(H_TRUE, (10, 3, 3)), rtol=1e-8, atol=1e-8)
    assert ts.homographies(np.zeros((0, 4, 2)), np.zeros((0, 4, 2))).shape == (0, 3, 3)
    # A non-contiguous view works.
    np.testing.assert_allclose(ts.homographies(src[::2], dst[::2]), Hs[::2], rtol=1e-12)
    # Any thread count gives the same result, bit for bit (each item is computed alone).
    for n in (1, 2, 3):
        np.testing.assert_array_equal(ts.homographies(src, dst, threads=n), Hs)


def test_homographies_errors_name_the_item():
    src = np.tile(SQUARE, (5, 1, 1))
    dst = src * 10 + 3
    dst[3, 1] = dst[3, 0]
    with pytest.raises(DegenerateError, match=r"homography 3 of the batch: dst points 0 and 1 coincide"):
        ts.homographies(src, dst)
    out = ts.homographies(src, dst, on_error="nan")
    assert np.isnan(out[3]).all() and np.isfinite(out[[0, 1, 2, 4]]).all()
    with pytest.raises(DegenerateError, match=r"src and dst shapes differ: \(5, 4, 2\) vs \(4, 4, 2\)"):
        ts.homographies(src, dst[:4])
    with pytest.raises(DegenerateError, match=r"src must have shape \(B, N, 2\), got \(4, 2\)"):
        ts.homographies(SQUARE, SQUARE)
    with pytest.raises(DegenerateError, match="at least 4 point pairs, got 3"):
        ts.homographies(src[:, :3], dst[:, :3])
    with pytest.raises(ValueError, match="on_error must be"):
        ts.homographies(src, dst, on_error="ignore")
    for bad in (-1, 1.5, True, "2"):
        with pytest.raises(ValueError, match="threads must be an integer >= 0"):
            ts.homographies(src, dst, threads=bad)
    for big in (100_000, 10**30):
        with pytest.raises(ValueError, match=r"threads must be 0 \(all cores\) to \d+"):
            ts.homographies(src, dst, threads=big)


@pytest.mark.parametrize(
    "src,dst,message",
    [
        (SQUARE[:3], SQUARE[:3] * 2, "at least 4 point pairs, got 3"),
        (SQUARE, SQUARE[:3], "src has 4 points but dst has 3"),
        ([[0, 0], [1, 1], [2, 2], [0, 1]], SQUARE, "src points 0, 1 and 2 are collinear"),
        (SQUARE, [[0, 0], [1, 0], [3, 0], [0, 1]], "dst points 0, 1 and 2 are collinear"),
        (SQUARE, [[0, 0], [1, 0], [1, 1], [0.5, 0.5]], "dst points 0, 2 and 3 are collinear"),
        ([[0, 0], [0, 0], [1, 1], [0, 1]], SQUARE, "src points 0 and 1 coincide"),
        ([[2, 2]] * 4, SQUARE, "src points all coincide"),
        ([[0, 0], [1, 0], [np.nan, 1], [0, 1]], SQUARE, r"src point 2 is not finite \(NaN, 1\)"),
        (SQUARE, [[0, 0], [1, np.inf], [1, 1], [0, 1]], r"dst point 1 is not finite \(1, inf\)"),
        (np.zeros((4, 3)), SQUARE, r"src must have shape \(N, 2\), got \(4, 3\)"),
        (SQUARE.ravel(), SQUARE, r"src must have shape \(N, 2\), got \(8,\)"),
        ([[i, 2 * i] for i in range(6)], [[i, i * i] for i in range(6)], "all src points are collinear"),
        ([["a", "b"]] * 4, SQUARE, "src must be an array of numbers"),
    ],
)
def test_homography_errors(src, dst, message):
    with pytest.raises(DegenerateError, match=message):
        ts.homography(src, dst)


def test_degenerate_error_is_value_error():
    assert issubclass(DegenerateError, ValueError)
    with pytest.raises(ValueError):
        ts.homography(SQUARE[:2], SQUARE[:2])


# --------------------------------------------------------------------------------------------------
# rotations and projection


def test_rodrigues_matches_cv2_including_near_0_and_pi():
    rng = np.random.default_rng(5)
    vecs = [np.zeros(3), np.array([1e-12, 0, 0]), np.array([1e-7, -2e-7, 3e-7])]
    for _ in range(50):
        a = rng.normal(size=3)
        vecs.append(a / np.linalg.norm(a) * rng.uniform(0, np.pi))
    for a in rng.normal(size=(10, 3)):
        vecs.append(a / np.linalg.norm(a) * (np.pi - 1e-7))
    for v in vecs:
        R = ts.rodrigues(v)
        np.testing.assert_allclose(R, cv2.Rodrigues(v)[0], atol=1e-12)
        back = ts.rvec_from_matrix(R)
        np.testing.assert_allclose(back, v, atol=1e-6)
        if np.linalg.norm(v) < np.pi - 1e-5:
            np.testing.assert_allclose(back, cv2.Rodrigues(R)[0].ravel(), atol=1e-6)
        else:
            # Within 1e-5 of π OpenCV picks the axis sign with r_x >= 0, ignoring R's antisymmetric
            # part; ours keeps the sign that R still determines. Both are rotations by ~π.
            cvv = cv2.Rodrigues(R)[0].ravel()
            assert np.allclose(back, cvv, atol=1e-6) or np.allclose(back, -cvv, atol=1e-6)
    # Exactly π: either axis sign is right; the matrix must round-trip.
    Rpi = ts.rodrigues([0.0, np.pi, 0.0])
    b = ts.rvec_from_matrix(Rpi)
    assert abs(np.linalg.norm(b) - np.pi) < 1e-12
    np.testing.assert_allclose(ts.rodrigues(b), Rpi, atol=1e-12)


@pytest.mark.parametrize("dist", [None, DIST, DIST[:4]])
def test_project_matches_cv2_projectpoints(dist):
    rng = np.random.default_rng(6)
    pts = np.c_[rng.uniform(-0.5, 1.5, size=(50, 2)), rng.uniform(-1, 0, size=50)]
    R, t = random_pose(rng)
    ours = ts.project(pts, K_NOSKEW, R, t, dist)
    theirs = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K_NOSKEW, dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(ours, theirs, atol=1e-8)
    # R as a Rodrigues vector, a single point.
    np.testing.assert_allclose(ts.project(pts[0], K_NOSKEW, ts.rvec_from_matrix(R), t, dist), theirs[0], atol=1e-8)


def test_opencv_ignores_skew():
    """With the real (skewed) K, ours follows P = K[R|t] exactly; OpenCV drops K[0,1]."""
    rng = np.random.default_rng(16)
    pts = np.c_[rng.uniform(-0.5, 1.5, size=(20, 2)), np.zeros(20)]
    R, t = random_pose(rng)
    ours = ts.project(pts, K_REAL, R, t)
    hom = np.c_[pts, np.ones(20)] @ ts.projection_matrix(K_REAL, R, t).T
    np.testing.assert_allclose(ours, hom[:, :2] / hom[:, 2:], atol=1e-9)
    cv = cv2.projectPoints(pts, cv2.Rodrigues(R)[0], t, K_REAL, None)[0].reshape(-1, 2)
    xc = pts @ R.T + t
    np.testing.assert_allclose(ours[:, 0] - cv[:, 0], K_REAL[0, 1] * xc[:, 1] / xc[:, 2], atol=1e-8)
    np.testing.assert_allclose(ours[:, 1], cv[:, 1], atol=1e-8)


def test_project_cube_top_and_behind_camera():
    """Handout frame: z into the tag, so the cube's top face (z = -1) projects towards the camera (larger)."""
    R, t = np.eye(3), np.array([-0.5, -0.5, 5.0])
    base = ts.project(ts.tag_object_points(1.0), K_REAL, R, t)
    top = ts.project(ts.tag_object_points(1.0) - [0, 0, 1], K_REAL, R, t)
    assert np.ptp(top[:, 0]) > np.ptp(base[:, 0]) * 1.2
    P = ts.projection_matrix(K_REAL, R, t)
    hom = np.c_[ts.tag_object_points(1.0) - [0, 0, 1], np.ones(4)] @ P.T
    np.testing.assert_allclose(hom[:, :2] / hom[:, 2:], top, atol=1e-9)
    behind = ts.project([[0, 0, -10.0]], K_REAL, R, t)
    assert np.isnan(behind).all()


def test_projection_matrix_is_k_rt():
    R = ts.rodrigues([0.1, 0.2, 0.3])
    t = np.array([1.0, 2.0, 5.0])
    np.testing.assert_allclose(ts.projection_matrix(K_REAL, R, t), K_REAL @ np.c_[R, t], rtol=1e-14)
    with pytest.raises(DegenerateError, match=r"t must have 3 elements, got shape \(2,\)"):
        ts.projection_matrix(K_REAL, R, [1, 2])


def test_undistort_points_inverts_projection_distortion():
    rng = np.random.default_rng(7)
    pts = np.c_[rng.uniform(0, 1, size=(20, 2)), np.zeros(20)]
    R, t = random_pose(rng)
    observed = ts.project(pts, K_REAL, R, t, DIST)
    ideal = ts.project(pts, K_REAL, R, t)
    np.testing.assert_allclose(ts.undistort_points(observed, K_REAL, DIST), ideal, atol=1e-7)
    observed = ts.project(pts, K_NOSKEW, R, t, DIST)
    cv = cv2.undistortPoints(observed.reshape(-1, 1, 2), K_NOSKEW, DIST, P=K_NOSKEW).reshape(-1, 2)
    np.testing.assert_allclose(ts.undistort_points(observed, K_NOSKEW, DIST), cv, atol=1e-2)


# --------------------------------------------------------------------------------------------------
# pose


def test_pose_from_homography_exact_with_skewed_real_k():
    rng = np.random.default_rng(8)
    for _ in range(20):
        R, t = random_pose(rng)
        img = ts.project(ts.tag_object_points(1.0), K_REAL, R, t)
        H = ts.homography(SQUARE, img)
        for method in ("fixed", "handout"):
            p = ts.pose_from_homography(H, K_REAL, method=method)
            np.testing.assert_allclose(p.R, R, atol=1e-8)
            np.testing.assert_allclose(p.t, t, atol=1e-7)
        # Any scale and sign of H give the same pose.
        p = ts.pose_from_homography(-7.5 * H, K_REAL)
        np.testing.assert_allclose(p.R, R, atol=1e-8)
        np.testing.assert_allclose(p.P, K_REAL @ np.c_[R, t], rtol=1e-7, atol=1e-6)
        np.testing.assert_allclose(p.rvec, cv2.Rodrigues(R)[0].ravel(), atol=1e-8)


def test_handout_det_rule_vs_tz_in_both_axis_conventions():
    """The handout's det(B) > 0 rule puts the tag in front of the camera only in its own frame (z into the
    tag). In a y-up frame (z out of the tag, towards the camera) it picks the solution behind the
    camera; the t_z > 0 rule is right in both."""
    rng = np.random.default_rng(9)
    up = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])  # TL, TR, BR, BL with y up
    for _ in range(20):
        R, t = random_pose(rng)
        img = ts.project(ts.tag_object_points(1.0), K_REAL, R, t)
        H_down = ts.homography(SQUARE, img)
        H_up = ts.homography(up, img)
        assert ts.pose_from_homography(H_down, K_REAL, "handout").t[2] > 0
        assert ts.pose_from_homography(H_down, K_REAL).t[2] > 0
        assert ts.pose_from_homography(H_up, K_REAL, "handout").t[2] < 0
        fixed = ts.pose_from_homography(H_up, K_REAL)
        assert fixed.t[2] > 0
        np.testing.assert_allclose(ts.project(np.c_[up, np.zeros(4)], K_REAL, fixed.R, fixed.t), img, atol=1e-6)


def test_fixed_method_orthonormal_handout_not_on_noise():
    rng = np.random.default_rng(10)
    R, t = random_pose(rng)
    img = ts.project(ts.tag_object_points(1.0), K_REAL, R, t) + rng.normal(scale=2.0, size=(4, 2))
    H = ts.homography(SQUARE, img)
    fixed = ts.pose_from_homography(H, K_REAL)
    hand = ts.pose_from_homography(H, K_REAL, method="handout")
    np.testing.assert_allclose(fixed.R.T @ fixed.R, np.eye(3), atol=1e-12)
    assert abs(np.linalg.det(fixed.R) - 1) < 1e-12
    assert np.abs(hand.R.T @ hand.R - np.eye(3)).max() > 1e-4


def test_estimate_pose_exact_and_alternative():
    rng = np.random.default_rng(11)
    for _ in range(20):
        R, t = random_pose(rng)
        side = rng.uniform(0.05, 2.0)
        img = ts.project(ts.tag_object_points(side), K_REAL, R, t * side)
        p = ts.estimate_pose(img, K_REAL, side=side)
        np.testing.assert_allclose(p.R, R, atol=1e-7)
        np.testing.assert_allclose(p.t, t * side, atol=1e-6 * side)
        assert p.reprojection_error < 1e-6
        alt = p.alternative
        assert isinstance(alt, ts.Pose) and alt.alternative is None
        assert alt.reprojection_error >= p.reprojection_error
        assert alt.t[2] > 0
        # The alternative is the mirror solution: the same tag centre, a different tilt.
        c = np.array([side / 2, side / 2, 0])
        centre = R @ c + t * side
        # Unrefined, the IPPE mirror solution: the tag normal reflected about the line of sight to the
        # tag centre (same angle to it, the other side).
        plain = ts.estimate_pose(img, K_REAL, side=side, refine=False)
        mirror = plain.alternative
        los = centre / np.linalg.norm(centre)
        a_true = np.degrees(np.arccos(abs(R[:, 2] @ los)))
        assert abs(np.degrees(np.arccos(abs(mirror.R[:, 2] @ los))) - a_true) < 1e-6
        assert np.linalg.norm(mirror.R @ c + mirror.t - centre) < 0.05 * np.linalg.norm(centre)
        if a_true > 1:
            assert abs(rot_err_deg(mirror.R, R) - 2 * a_true) < 1e-6
        # Refined, it may move to the error's second local minimum, never to a worse fit.
        assert alt.reprojection_error <= mirror.reprojection_error + 1e-9
        if a_true > 10:
            assert rot_err_deg(alt.R, R) > 5


@pytest.mark.parametrize("dist", [None, DIST])
def test_estimate_pose_with_distortion_matches_solvepnp(dist):
    rng = np.random.default_rng(12)
    for _ in range(20):
        R, t = random_pose(rng)
        img = ts.project(ts.tag_object_points(1.0), K_NOSKEW, R, t, dist) + rng.normal(scale=0.3, size=(4, 2))
        p = ts.estimate_pose(img, K_NOSKEW, dist=dist)
        # OpenCV's iterative (LM) solvePnP from our answer: both should sit in the same minimum.
        ok, rv, tv = cv2.solvePnP(
            np.c_[SQUARE, np.zeros(4)], img, K_NOSKEW, dist, cv2.Rodrigues(p.R)[0], p.t.copy(), True, cv2.SOLVEPNP_ITERATIVE
        )
        assert ok
        Rc = cv2.Rodrigues(rv)[0]
        assert rot_err_deg(Rc, p.R) < 1e-3
        np.testing.assert_allclose(tv.ravel(), p.t, atol=1e-5 * np.linalg.norm(p.t))
        proj = cv2.projectPoints(np.c_[SQUARE, np.zeros(4)], rv, tv, K_NOSKEW, dist)[0].reshape(-1, 2)
        rms = np.sqrt(((proj - img) ** 2).sum(1).mean())
        assert abs(rms - p.reprojection_error) < 1e-6


def test_estimate_pose_not_worse_than_ippe_square_on_noise():
    """The issue's requirement, on a moderate sample (the benchmark runs the full table)."""
    rng = np.random.default_rng(13)
    ours, ippe, hand = [], [], []
    for _ in range(300):
        R, t = random_pose(rng)
        img = ts.project(ts.tag_object_points(1.0), K_NOSKEW, R, t) + rng.normal(scale=0.5, size=(4, 2))
        p = ts.estimate_pose(img, K_NOSKEW)
        ours.append(rot_err_deg(p.R, R))
        ippe.append(rot_err_deg(ippe_square(img, K_NOSKEW)[0], R))
        hand_pose = ts.pose_from_homography(ts.homography(SQUARE, img), K_NOSKEW, method="handout")
        hand.append(rot_err_deg(ts.rodrigues(hand_pose.rvec), R))
    assert np.median(ours) <= np.median(ippe)
    assert np.median(ours) < np.median(hand)


def test_estimate_pose_refine_lowers_error_many_points():
    rng = np.random.default_rng(14)
    R, t = random_pose(rng)
    obj = rng.uniform(0, 1, size=(30, 2))
    img = ts.project(np.c_[obj, np.zeros(30)], K_REAL, R, t) + rng.normal(scale=1.0, size=(30, 2))
    plain = ts.estimate_pose(img, K_REAL, refine=False, object_points=obj)
    refined = ts.estimate_pose(img, K_REAL, object_points=np.c_[obj, np.zeros(30)])
    assert refined.reprojection_error <= plain.reprojection_error
    assert 0.6 < refined.reprojection_error < 1.4  # about the noise level
    assert rot_err_deg(refined.R, R) < 1.0


def ippe_square_pair_refined(img, K):
    """Both cv2 IPPE_SQUARE solutions (solvePnPGeneric), each refined by cv2.solvePnPRefineLM, in the
    handout's frame: [(R, t, rms_px)] — the oracle for the two local minima of the reprojection error."""
    obj_c = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])
    obj = np.c_[SQUARE, np.zeros(4)]
    n, rvs, tvs, _ = cv2.solvePnPGeneric(obj_c, img, K, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
    assert n == 2
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 200, 1e-14)
    out = []
    for rv, tv in zip(rvs, tvs):
        Rc = cv2.Rodrigues(rv)[0]
        R = Rc @ np.diag([1.0, -1.0, -1.0])
        t = tv.reshape(3, 1) + (Rc @ [-0.5, 0.5, 0.0]).reshape(3, 1)
        rv2, tv2 = cv2.solvePnPRefineLM(obj, img, K, None, cv2.Rodrigues(R)[0], t, crit)
        proj = cv2.projectPoints(obj, rv2, tv2, K, None)[0].reshape(-1, 2)
        out.append((cv2.Rodrigues(rv2)[0], tv2.ravel(), float(np.sqrt(((proj - img) ** 2).sum(1).mean()))))
    return out


# Tag0.mp4 frame 495 (the course video, its published K with skew): a small, tilted, far tag.
TAG0_495 = np.array([[1044.17, 670.78], [1099.65, 703.62], [1079.05, 744.77], [1023.32, 712.03]])


def test_pose_ambiguity_regression_tag0_frame_495():
    """Regression: both solutions used to be the same pose (rvec (0.658, 0.308, 0.450), RMS 0.527 /
    0.528 px: the homography pose lies between the branches and its refinement fell into the same basin
    as one IPPE branch), while refining from the previous frame's pose (rvec (-0.834, -0.201, 0.506))
    reaches another minimum with 0.517 px."""
    p = ts.estimate_pose(TAG0_495, K_REAL, side=1.0)
    alt = p.alternative
    assert p.reprojection_error <= 0.517 + 1e-3
    assert rot_err_deg(p.R, alt.R) > 10  # the two branches, not one pose twice
    assert p.reprojection_error < alt.reprojection_error < 0.53
    prev = ts.rodrigues([-0.834, -0.201, 0.506])
    assert rot_err_deg(p.R, prev) < 1.0 and rot_err_deg(alt.R, ts.rodrigues([0.658, 0.308, 0.450])) < 1.0
    # Each is a local minimum: LM started from it (or from the previous frame's rotation) stays there.
    for start_R, start_t, sol in [(p.R, p.t, p), (alt.R, alt.t, alt), (prev, alt.t, p)]:
        r = ts.refine_pose(TAG0_495, K_REAL, ts.Pose(start_R, start_t), side=1.0)
        assert r.reprojection_error >= sol.reprojection_error - 1e-9
        assert rot_err_deg(r.R, sol.R) < 0.01
    # The same with OpenCV (K without skew): its IPPE pair refined = our two solutions.
    q = ts.estimate_pose(TAG0_495, K_NOSKEW, side=1.0)
    cv = sorted(ippe_square_pair_refined(TAG0_495, K_NOSKEW), key=lambda s: s[2])
    for ours, (Rc, tc, ec) in zip([q, q.alternative], cv):
        assert rot_err_deg(ours.R, Rc) < 1e-3 and abs(ours.reprojection_error - ec) < 1e-7


def test_unrefined_solutions_are_the_ippe_pair():
    """refine=False returns IPPE's two solutions (best first): the same as cv2's IPPE_SQUARE pair."""
    rng = np.random.default_rng(21)
    for _ in range(30):
        R, t = random_pose(rng, max_tilt_deg=70, dist_range=(5.0, 40.0))
        img = ts.project(ts.tag_object_points(1.0), K_NOSKEW, R, t) + rng.normal(scale=0.5, size=(4, 2))
        p = ts.estimate_pose(img, K_NOSKEW, refine=False)
        cv = [ippe_square(img, K_NOSKEW)]  # cv2's first; its second from solvePnPGeneric:
        obj_c = np.array([[-0.5, 0.5, 0], [0.5, 0.5, 0], [0.5, -0.5, 0], [-0.5, -0.5, 0]])
        _, rvs, _, _ = cv2.solvePnPGeneric(obj_c, img, K_NOSKEW, None, flags=cv2.SOLVEPNP_IPPE_SQUARE)
        cv_R = [cv2.Rodrigues(rv)[0] @ np.diag([1.0, -1.0, -1.0]) for rv in rvs]
        assert np.abs(cv[0][0] - cv_R[0]).max() < 1e-12
        for ours in (p, p.alternative):
            assert min(np.abs(ours.R - Rc).max() for Rc in cv_R) < 1e-8
        assert p.reprojection_error <= p.alternative.reprojection_error


def test_best_never_worse_than_refined_ippe_pair_on_ambiguous_tags():
    """Small, tilted, far noisy tags, where the planar ambiguity is real: `best` is never worse than
    either cv2 IPPE_SQUARE solution refined by cv2.solvePnPRefineLM, and where those are two distinct
    minima, our best and alternative are those two (cv2's LM stops a little early: ours are at least as
    low, within 0.1°)."""
    rng = np.random.default_rng(22)
    both = 0
    for _ in range(400):
        R, t = random_pose(rng, max_tilt_deg=75, dist_range=(10.0, 60.0))
        img = ts.project(ts.tag_object_points(1.0), K_NOSKEW, R, t) + rng.normal(scale=rng.uniform(0.2, 1.5), size=(4, 2))
        p = ts.estimate_pose(img, K_NOSKEW)
        cv = ippe_square_pair_refined(img, K_NOSKEW)
        assert p.reprojection_error <= min(e for _, _, e in cv) + 1e-9, (img, p.reprojection_error, cv)
        if rot_err_deg(cv[0][0], cv[1][0]) > 1.0:
            both += 1
            for Rc, _, ec in cv:
                match = min((p, p.alternative), key=lambda s: rot_err_deg(s.R, Rc))
                assert rot_err_deg(match.R, Rc) < 0.1 and match.reprojection_error <= ec + 1e-9
            assert rot_err_deg(p.R, p.alternative.R) > 1.0
    assert both > 200  # the sample really is ambiguous


@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(image_points=SQUARE[:3] * 100), r"image_points must be the tag's 4 corners, shape \(4, 2\), got \(3, 2\)"),
        (dict(image_points=np.zeros((4, 3))), r"image_points must have shape \(N, 2\), got \(4, 3\)"),
        (dict(image_points=[[100, 100], [200, 200], [300, 300], [100, 200]]), "image points 0, 1 and 2 are collinear"),
        (dict(image_points=[[100, 100], [np.nan, 100], [200, 200], [100, 200]]), "image point 1 is not finite"),
        (dict(image_points=SQUARE * 100, side=-1.0), "side must be a positive number"),
        (dict(image_points=SQUARE * 100, dist=[0.1, 0.2]), "4 or 5 coefficients, got 2"),
        (dict(image_points=SQUARE * 100, dist=[0.1, np.inf, 0, 0]), "dist coefficients must be finite"),
        (dict(image_points=SQUARE * 100, object_points=np.zeros((3, 2))), "image_points has 4 points but object_points has 3"),
        (dict(image_points=SQUARE * 100, object_points=np.ones((4, 3))), "object_points must be planar with z = 0"),
        (dict(image_points=SQUARE * 100, object_points=[[0, 0], [1, 0], [2, 0], [0, 1]]), "object points 0, 1 and 2 are collinear"),
        (dict(image_points=SQUARE * 100, K=np.diag([-1000.0, 1000.0, 1.0])), "fx = -1000, fy = 1000 must be > 0"),
        (dict(image_points=SQUARE * 100, K=[[1000, 0, 0], [5, 1000, 0], [0, 0, 1]]), "upper triangular"),
        (dict(image_points=SQUARE * 100, K=np.full((3, 3), np.nan)), "non-finite"),
    ],
)
def test_estimate_pose_errors(kwargs, message):
    kw = dict(K=K_REAL)
    kw.update(kwargs)
    with pytest.raises(DegenerateError, match=message):
        ts.estimate_pose(**kw)


def test_pose_from_homography_errors():
    with pytest.raises(DegenerateError, match="singular"):
        ts.pose_from_homography(np.diag([1.0, 1.0, 0.0]), K_REAL)
    with pytest.raises(DegenerateError, match="degenerate"):
        ts.pose_from_homography(np.zeros((3, 3)), K_REAL)
    with pytest.raises(DegenerateError, match="homography has non-finite entries"):
        ts.pose_from_homography(np.full((3, 3), np.inf), K_REAL)
    with pytest.raises(DegenerateError, match=r"H must have shape \(3, 3\), got \(2, 2\)"):
        ts.pose_from_homography(np.eye(2), K_REAL)
    with pytest.raises(ValueError, match="method must be"):
        ts.pose_from_homography(np.eye(3), K_REAL, method="svd")


# --------------------------------------------------------------------------------------------------
# Pose objects, cameras


def test_pose_object():
    R = ts.rodrigues([0.1, -0.2, 0.3])
    t = [0.1, 0.2, 3.0]
    p = ts.Pose(R, t, K=K_REAL, reprojection_error=0.25)
    np.testing.assert_allclose(p.rvec, [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(p.P, K_REAL @ np.c_[R, t])
    np.testing.assert_allclose(p.camera_center, -R.T @ np.array(t))
    d = json.loads(json.dumps(p.to_dict()))
    assert set(d) == {"R", "t", "rvec", "reprojection_error"} and d["reprojection_error"] == 0.25
    assert ts.Pose(R, t).P is None and ts.Pose(R, t).reprojection_error is None
    with pytest.raises(Exception):
        p.R = np.eye(3)  # frozen
    with pytest.raises(ValueError):
        p.R[0, 0] = 5.0  # read-only arrays
    with pytest.raises(DegenerateError, match=r"R must have shape \(3, 3\)"):
        ts.Pose(np.eye(2), t)
    with pytest.raises(DegenerateError, match="finite"):
        ts.Pose(R, [np.nan, 0, 1])
    np.testing.assert_allclose(p.project([[0, 0, 0]]), ts.project([[0, 0, 0]], K_REAL, R, t))
    assert "reprojection_error=0.25" in repr(p)


def test_camera_matrix_specs():
    K = ts.camera_matrix("1406.08,1418.0,1014.1,566.3")
    np.testing.assert_allclose(K, [[1406.08, 0, 1014.1], [0, 1418.0, 566.3], [0, 0, 1]])
    np.testing.assert_allclose(ts.camera_matrix((1406.08, 1418.0, 1014.1, 566.3)), K)
    np.testing.assert_allclose(ts.camera_matrix("1406.08 1418.0 1014.1 566.3 2.2")[0, 1], 2.2)
    np.testing.assert_allclose(ts.camera_matrix(K_REAL.tolist()), K_REAL)
    np.testing.assert_allclose(ts.camera_matrix(K_REAL * 2), K_REAL)  # K[2,2] normalised to 1
    with pytest.raises(ValueError, match="expected 'fx,fy,cx,cy'"):
        ts.camera_matrix("fx,fy")
    with pytest.raises(ValueError, match="expected 4 numbers fx,fy,cx,cy"):
        ts.camera_matrix("1,2,3")
    with pytest.raises(ValueError, match=r"got shape \(2, 2\)"):
        ts.camera_matrix(np.eye(2))
    with pytest.raises(DegenerateError, match="fx = 0, fy = 1000 must be > 0"):
        ts.camera_matrix((0, 1000, 500, 500))


def test_load_and_parse_camera(tmp_path):
    f = tmp_path / "cam.json"
    f.write_text(json.dumps({"K": K_REAL.tolist(), "dist": DIST.tolist()}))
    K, dist = ts.load_camera(f)
    np.testing.assert_allclose(K, K_REAL)
    np.testing.assert_allclose(dist, DIST)
    K2, d2 = ts.parse_camera(str(f))
    np.testing.assert_allclose(K2, K_REAL) and np.testing.assert_allclose(d2, DIST)
    f.write_text(json.dumps({"K": K_REAL.tolist()}))
    assert ts.load_camera(f)[1] is None
    f.write_text(json.dumps({"camera_matrix": K_REAL.tolist(), "distortion_coefficients": [DIST.tolist()]}))
    np.testing.assert_allclose(ts.load_camera(f)[1], DIST)
    f.write_text(json.dumps({"K": K_REAL.tolist(), "dist": [0.1, 0.0, 0.0, 0.0]}))
    assert ts.load_camera(f)[1] == [0.1, 0.0, 0.0, 0.0, 0.0]
    assert ts.parse_camera("1000,1000,640,360")[1] is None
    cases = [
        ("{not json", "not valid JSON"),
        (json.dumps([1, 2]), 'expected a JSON object with a "K" entry'),
        (json.dumps({"K": [[1, 2], [3, 4]]}), r"K: camera matrix must be a 3x3 array"),
        (json.dumps({"K": K_REAL.tolist(), "dist": [1, 2, 3]}), "dist must hold.*4 or 5 coefficients, got 3"),
        (json.dumps({"K": [[1000, 0, 0], [0, -5, 0], [0, 0, 1]]}), "K: .*must be > 0"),
    ]
    for text, message in cases:
        f.write_text(text)
        with pytest.raises(ValueError, match=message):
            ts.load_camera(f)
    with pytest.raises(ValueError, match="cannot read it"):
        ts.load_camera(tmp_path / "missing.json")


DATA = __import__("pathlib").Path(__file__).resolve().parents[1] / ".." / "shared" / "data"


@pytest.mark.skipif(not (DATA / "aruco_photos").is_dir(), reason="shared test data not present")
def test_load_opencv_calibration_yaml():
    K, dist = ts.load_camera(DATA / "aruco_photos" / "tutorial_camera_params.yml")
    fs = cv2.FileStorage(str(DATA / "aruco_photos" / "tutorial_camera_params.yml"), cv2.FILE_STORAGE_READ)
    np.testing.assert_allclose(K, fs.getNode("camera_matrix").mat())
    np.testing.assert_allclose(dist, fs.getNode("distortion_coefficients").mat().ravel())
    with pytest.raises(ValueError, match="no camera_matrix"):
        ts.load_camera(DATA / "aruco_photos" / "detector_params.yml")


@pytest.mark.skipif(not (DATA / "aruco_photos").is_dir(), reason="shared test data not present")
def test_real_marker_corners_fit_at_least_as_well_as_ippe_square():
    """Real photos (OpenCV's ArUco tutorial, its calibration with distortion, its gold corners ±1 px):
    our best solution's reprojection error is never above IPPE_SQUARE's, and the poses agree."""
    K, dist = ts.load_camera(DATA / "aruco_photos" / "tutorial_camera_params.yml")
    rows = [ln.split() for ln in (DATA / "aruco_photos" / "gold_corners.txt").read_text().splitlines()
            if ln.strip() and not ln.startswith("#") and len(ln.split()) == 11]
    assert len(rows) > 50
    agree = 0
    for r in rows:
        img = np.array(r[3:11], dtype=float).reshape(4, 2)
        p = ts.estimate_pose(img, K, side=1.0, dist=dist)
        Ri, ti = ippe_square(img, K, np.array(dist))
        proj = ts.project(ts.tag_object_points(1.0), K, Ri, ti, dist)
        e_ippe = np.sqrt(((proj - img) ** 2).sum(1).mean())
        assert p.reprojection_error <= e_ippe + 1e-9, (r[:3], p.reprojection_error, e_ippe)
        assert p.reprojection_error < 1.5  # integer corners
        candidates = [p] + ([p.alternative] if p.alternative is not None else [])
        agree += min(rot_err_deg(c.R, Ri) for c in candidates) < 5.0
    # IPPE's choice is one of our two solutions (small markers: the two can swap order).
    assert agree == len(rows)


def test_public_api_exported():
    for name in ts.geometry.__all__:
        assert hasattr(ts, name), name


finite_or_not = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True, width=64),
    st.sampled_from([0.0, 1.0, -1.0, 1e308, -1e-308, 5e-324]),
)


@settings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(finite_or_not, finite_or_not), min_size=0, max_size=7), st.integers(0, 2**32 - 1))
def test_no_input_crashes(pts, seed):
    """Arbitrary (also non-finite, tiny, huge, repeated) points: a result or a ValueError, never a crash
    or a RuntimeError (a caught Rust panic)."""
    src = np.array(pts, dtype=np.float64).reshape(-1, 2)
    dst = np.random.default_rng(seed).permutation(src) if len(src) else src
    for call in (
        lambda: ts.homography(src, dst),
        lambda: ts.homography(src, dst, normalize=False),
        lambda: ts.homographies(src[None], dst[None], on_error="nan"),
        lambda: ts.estimate_pose(src, K_REAL, object_points=dst),
        lambda: ts.estimate_pose(src[:4] if len(src) >= 4 else src, K_REAL, dist=DIST),
        lambda: ts.pose_from_homography(np.resize(src.ravel(), 9).reshape(3, 3) if src.size else np.eye(3), K_REAL),
        lambda: ts.project(np.resize(src.ravel(), (max(1, src.size // 3), 3)) if src.size else np.zeros((0, 3)), K_REAL, np.eye(3), [0, 0, 1], DIST),
    ):
        try:
            out = call()
        except ValueError:
            continue
        if isinstance(out, np.ndarray):
            assert out.dtype == np.float64
