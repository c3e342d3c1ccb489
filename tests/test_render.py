"""Drawing: template overlay, cube, axes, outlines (tagsight.render) — against analytic geometry and
OpenCV as an oracle."""

import types

import cv2
import numpy as np
import pytest

import tagsight
from tagsight import render


def rot(rx, ry, rz):
    R, _ = cv2.Rodrigues(np.array([rx, ry, rz], dtype=np.float64))
    return R


K = np.array([[800.0, 0, 319.5], [0, 800.0, 239.5], [0, 0, 1]])


def pose(R, t):
    return types.SimpleNamespace(R=np.asarray(R, float), t=np.asarray(t, float))


def H_of(R, t, side=1.0):
    H = K @ np.column_stack([R[:, 0] * side, R[:, 1] * side, t])
    return H / H[2, 2]


def project(P, X):
    X = np.asarray(X, float)
    q = P @ np.vstack([X.T, np.ones(len(X))])
    return (q[:2] / q[2]).T


def quad_mask(corners, shape, grow=0):
    """Pixels whose centres are inside the quad shrunk (grow<0) or grown (grow>0) by |grow| px."""
    m = np.zeros(shape[:2], np.uint8)
    c = np.asarray(corners, float)
    centre = c.mean(axis=0)
    d = c - centre
    c2 = centre + d * (1 + grow / np.linalg.norm(d, axis=1, keepdims=True))
    cv2.fillConvexPoly(m, np.round(c2 * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return m.astype(bool)


TILTED = (rot(0.5, -0.3, 0.4), np.array([-0.4, -0.3, 3.0]))


# ------------------------------------------------------------------------------------------- overlay


def test_overlay_constant_template_fills_the_quad_exactly():
    frame = np.zeros((480, 640, 3), np.uint8)
    H = H_of(*TILTED)
    tpl = np.empty((37, 53, 3), np.uint8)
    tpl[:] = (10, 120, 250)
    out = tagsight.overlay(frame, H, tpl)
    assert out is not frame and frame.max() == 0  # a copy by default
    corners = (H @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1.0]]))
    corners = (corners[:2] / corners[2]).T
    inside = quad_mask(corners, frame.shape, grow=-1.5)
    outside = ~quad_mask(corners, frame.shape, grow=1.5)
    assert np.all(out[inside] == (10, 120, 250))
    assert np.all(out[outside] == 0)
    # Boundary pixels are blended by coverage: strictly between, and the total equals the quad's area.
    band = ~inside & ~outside
    partial = (out[:, :, 2] > 0) & (out[:, :, 2] < 250)
    assert partial[band].mean() > 0.3
    area = 0.5 * abs(np.dot(corners[:, 0], np.roll(corners[:, 1], -1)) - np.dot(corners[:, 1], np.roll(corners[:, 0], -1)))
    assert abs(out[:, :, 2].sum() / 250.0 - area) < 0.002 * area


def test_overlay_matches_cv2_warpPerspective_inside():
    rng = np.random.default_rng(1)
    small = rng.integers(0, 256, (12, 16, 3), dtype=np.uint8)
    tpl = cv2.resize(small, (160, 120), interpolation=cv2.INTER_CUBIC)  # smooth, so both interpolate alike
    H = H_of(*TILTED)
    out = tagsight.overlay(np.zeros((480, 640, 3), np.uint8), H, tpl)
    # cv2 maps template pixel (i, j) to the image; our tag square u = (i + 0.5) / w.
    th, tw = tpl.shape[:2]
    S = np.array([[1 / tw, 0, 0.5 / tw], [0, 1 / th, 0.5 / th], [0, 0, 1]])
    ref = cv2.warpPerspective(tpl, H @ S, (640, 480), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    corners = tagsight_corners(H)
    inside = quad_mask(corners, out.shape, grow=-2.0)
    diff = np.abs(out.astype(int) - ref.astype(int))[inside]
    assert diff.mean() < 0.6 and diff.max() <= 4, (diff.mean(), diff.max())


def tagsight_corners(H):
    q = H @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1.0]])
    return (q[:2] / q[2]).T


def test_overlay_is_upright_for_any_tag_rotation():
    # Template: red top band, blue bottom band. Whatever way the tag is turned in the image, the red
    # band lies along the tag's TL→TR edge.
    tpl = np.zeros((100, 100, 3), np.uint8)
    tpl[:30] = (0, 0, 255)
    tpl[70:] = (255, 0, 0)
    for k in range(4):
        R = rot(0, 0, k * np.pi / 2 + 0.2) @ rot(0.3, 0.1, 0)
        t = np.array([0.0, 0.0, 3.0]) - R @ np.array([0.5, 0.5, 0])
        H = H_of(R, t)
        det = types.SimpleNamespace(homography=H)
        out = tagsight.overlay(np.zeros((480, 640, 3), np.uint8), det, tpl)
        p = H @ np.array([0.5, 0.12, 1])
        x, y = np.round(p[:2] / p[2]).astype(int)
        assert tuple(out[y, x]) == (0, 0, 255), k
        p = H @ np.array([0.5, 0.88, 1])
        x, y = np.round(p[:2] / p[2]).astype(int)
        assert tuple(out[y, x]) == (255, 0, 0), k


def test_overlay_alpha_gray_bgra_and_inplace():
    H = H_of(*TILTED)
    c = tagsight_corners(H)
    inside = quad_mask(c, (480, 640), grow=-1.5)
    # Half alpha over white.
    out = tagsight.overlay(np.full((480, 640, 3), 255, np.uint8), H, np.zeros((8, 8), np.uint8), alpha=0.5)
    assert np.all(np.abs(out[inside].astype(int) - 128) <= 1)
    # Gray frame, BGR template → BT.601 luma.
    tpl = np.empty((8, 8, 3), np.uint8)
    tpl[:] = (255, 0, 0)
    g = tagsight.overlay(np.zeros((480, 640), np.uint8), H, tpl)
    assert np.all(np.abs(g[inside].astype(int) - 29) <= 1)
    # BGRA template: its alpha is honoured.
    tpl4 = np.zeros((8, 8, 4), np.uint8)
    tpl4[..., 2] = 200
    tpl4[..., 3] = 64
    o4 = tagsight.overlay(np.zeros((480, 640, 3), np.uint8), H, tpl4)
    assert np.all(np.abs(o4[inside][:, 2].astype(int) - 50) <= 1)
    # In place, on a non-contiguous view (every other column of a bigger array).
    big = np.zeros((480, 1280, 3), np.uint8)
    view = big[:, ::2]
    r = tagsight.overlay(view, H, np.full((4, 4, 3), 99, np.uint8), inplace=True)
    assert r is view
    assert np.all(big[:, ::2][inside] == 99) and big[:, 1::2].max() == 0


def test_minified_template_does_not_alias_and_Template_pyramid_agrees():
    # A 1-texel checkerboard (512 px) on a ~60 px tag: plain bilinear sampling would give a moiré of
    # near-0/255 values; area-averaging gives ~the mean everywhere inside.
    tpl = ((np.indices((512, 512)).sum(axis=0) % 2) * 255).astype(np.uint8)
    R, t = TILTED[0], np.array([-0.5, -0.5, 12.0])
    H = H_of(R, t)
    c = tagsight_corners(H)
    inside = quad_mask(c, (480, 640), grow=-2.0)
    out = tagsight.overlay(np.zeros((480, 640), np.uint8), H, tpl)
    assert np.abs(out[inside].astype(int) - 128).max() <= 6
    T = tagsight.Template(tpl)
    assert len(T.levels) > 4 and T.levels[1].shape == (256, 256)
    out2 = tagsight.overlay(np.zeros((480, 640), np.uint8), H, T)
    assert np.abs(out2[inside].astype(int) - 128).max() <= 6
    # At full size (tag larger than the template) the pyramid uses level 0: identical to the array.
    H_big = H_of(R, np.array([-0.5, -0.5, 1.6]))
    assert T.level_for(H_big) is T.levels[0]
    img = np.random.default_rng(0).integers(0, 256, (64, 64, 3), dtype=np.uint8)
    T2 = tagsight.Template(img)
    assert np.array_equal(tagsight.overlay(np.zeros((480, 640, 3), np.uint8), H_big, T2),
                          tagsight.overlay(np.zeros((480, 640, 3), np.uint8), H_big, img))


def test_overlay_rejects_bad_input():
    f = np.zeros((50, 60, 3), np.uint8)
    tpl = np.zeros((4, 4, 3), np.uint8)
    H = np.array([[30.0, 0, 5], [0, 30, 5], [0, 0, 1]])
    with pytest.raises(TypeError, match="numpy uint8"):
        tagsight.overlay([[0]], H, tpl)
    with pytest.raises(TypeError, match="uint8"):
        tagsight.overlay(f.astype(np.float32), H, tpl)
    with pytest.raises(ValueError, match="shape"):
        tagsight.overlay(np.zeros((5, 5, 2), np.uint8), H, tpl)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        tagsight.overlay(f, np.eye(4), tpl)
    with pytest.raises(ValueError, match="non-finite"):
        tagsight.overlay(f, np.full((3, 3), np.nan), tpl)
    with pytest.raises(ValueError, match="alpha"):
        tagsight.overlay(f, H, tpl, alpha=1.5)
    with pytest.raises(ValueError, match="empty"):
        tagsight.overlay(f, H, np.zeros((0, 4, 3), np.uint8))
    with pytest.raises(tagsight.DegenerateError, match="singular"):
        tagsight.overlay(f, np.array([[1.0, 2, 3], [2, 4, 6], [0, 0, 1]]), tpl)
    with pytest.raises(tagsight.DegenerateError, match="zeros"):
        tagsight.overlay(f, np.zeros((3, 3)), tpl)
    with pytest.raises(tagsight.DegenerateError, match="infinity"):
        tagsight.overlay(f, np.array([[30.0, 0, 5], [0, 30, 5], [0, 1.5, -0.4]]), tpl)
    with pytest.raises(ValueError, match="template /nonexistent/template.png: no such file"):
        tagsight.overlay(f, H, "/nonexistent/template.png")
    ro = f.copy()
    ro.flags.writeable = False
    with pytest.raises(ValueError, match="read-only"):
        tagsight.overlay(ro, H, tpl, inplace=True)
    # Off-image and huge quads are fine.
    tagsight.overlay(f, np.array([[1e7, 0, -5e6], [0, 1e7, -5e6], [0, 0, 1]]), tpl)
    tagsight.overlay(f, np.array([[10.0, 0, 1e9], [0, 10, 0], [0, 0, 1]]), tpl)


# ---------------------------------------------------------------------------------------------- cube


def test_draw_cube_pose_and_P_agree_and_stay_in_the_hull():
    R, t = TILTED
    P = K @ np.column_stack([R, t])
    f = np.zeros((480, 640, 3), np.uint8)
    a = tagsight.draw_cube(f, pose(R, t), K, side=1.0)
    b = tagsight.draw_cube(f, P, side=1.0)
    assert np.array_equal(a, b) and f.max() == 0
    cube = np.array([[x, y, z] for z in (0, -1) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1))], float)
    pts = project(P, cube)
    hull = cv2.convexHull(pts.astype(np.float32)).reshape(-1, 2)
    m = np.zeros((480, 640), np.uint8)
    cv2.fillConvexPoly(m, np.round(hull * 16).astype(np.int32), 1, shift=4)
    grown = cv2.dilate(m, np.ones((7, 7), np.uint8)).astype(bool)
    eroded = cv2.erode(m, np.ones((9, 9), np.uint8)).astype(bool)
    drawn = a.any(axis=2)
    assert not drawn[~grown].any()  # nothing outside the cube's silhouette (+ edge width)
    assert drawn[eroded].all()  # the silhouette is filled


def test_cube_top_face_is_drawn_with_its_shade():
    # Seen from above and a bit to the side: the top face (z = -side) faces the camera; its colour is
    # ambient + (1 - ambient) * cos(angle between its normal -z and the direction to the camera).
    R = rot(0.35, 0, 0)
    t = np.array([-0.5, -0.5, 4.0])
    P = K @ np.column_stack([R, t])
    color, ambient = (200, 100, 50), 0.2
    out = tagsight.draw_cube(np.zeros((480, 640, 3), np.uint8), P, side=1.0, color=color, edges=False, ambient=ambient)
    cam = -R.T @ t
    centre = np.array([0.5, 0.5, -1.0])
    v = (cam - centre) / np.linalg.norm(cam - centre)
    shade = ambient + (1 - ambient) * float(np.dot([0, 0, -1], v))
    x, y = np.round(project(P, [centre])[0]).astype(int)
    assert np.all(np.abs(out[y, x].astype(float) - np.array(color) * shade) <= 1.0)
    # The bottom face is hidden: its centre's pixel shows a side or top face, never the bottom's shade.
    # Several distinct flat shades (top + at least one side face) cover large areas.
    vals, counts = np.unique(out.reshape(-1, 3), axis=0, return_counts=True)
    assert ((counts > 200) & (vals.sum(axis=1) > 0)).sum() >= 2


def test_cube_edges_antialiased_and_hidden_edges_hidden():
    R, t = TILTED[0], np.array([-0.5, -0.5, 5.0])
    P = K @ np.column_stack([R, t])
    out = tagsight.draw_cube(np.zeros((480, 640), np.uint8), P, faces=False, edge_color=(255, 255, 255), thickness=2)
    vals = np.unique(out)
    assert len(vals) > 20  # antialiased: many intermediate levels
    # Exactly the edges of the visible faces: at most 9 of 12 (a cube shows at most 3 faces).
    cube = np.array([[x, y, z] for z in (0, -1) for x, y in ((0, 0), (1, 0), (1, 1), (0, 1))], float)
    pts = project(P, cube)
    edges = [(0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7)]
    drawn = 0
    for a, b in edges:
        mid = np.round((pts[a] + pts[b]) / 2).astype(int)
        if out[mid[1], mid[0]] > 128:
            drawn += 1
    assert 3 <= drawn <= 9


def test_draw_axes_directions():
    R = np.eye(3)
    t = np.array([0.0, 0.0, 5.0])
    P = K @ np.column_stack([R, t])
    out = tagsight.draw_axes(np.zeros((480, 640, 3), np.uint8), P, length=1.0, thickness=3)
    o = project(P, [[0, 0, 0]])[0]
    x = np.round(project(P, [[0.6, 0, 0]])[0]).astype(int)
    y = np.round(project(P, [[0, 0.6, 0]])[0]).astype(int)
    assert tuple(out[x[1], x[0]]) == (0, 0, 255)  # x red, toward TR (image right)
    assert tuple(out[y[1], y[0]]) == (0, 255, 0)  # y green, toward BL (image down)
    assert x[0] > o[0] and y[1] > o[1]


def test_draw_outline_follows_corners():
    corners = np.array([[100.3, 80.7], [300.2, 95.1], [280.9, 260.4], [90.5, 240.0]])
    det = types.SimpleNamespace(corners=corners)
    out = tagsight.draw_outline(np.zeros((480, 640, 3), np.uint8), det, color=(0, 255, 0), thickness=3)
    g = out[:, :, 1]
    assert out[:, :, 0].max() == 0 and out[:, :, 2].max() == 0
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        for s in np.linspace(0.1, 0.9, 9):
            p = np.round(a + s * (b - a)).astype(int)
            assert g[p[1], p[0]] > 200
    # Nothing far from the outline.
    ys, xs = np.nonzero(g)
    pts = np.stack([xs, ys], axis=1).astype(float)
    dmin = np.full(len(pts), np.inf)
    for a, b in zip(corners, np.roll(corners, -1, axis=0)):
        ab = b - a
        s = np.clip(((pts - a) @ ab) / (ab @ ab), 0, 1)
        dmin = np.minimum(dmin, np.linalg.norm(pts - (a + s[:, None] * ab), axis=1))
    assert dmin.max() < 2.6
    assert len(np.unique(g)) > 10  # antialiased


def test_geometry_behind_camera_or_far_away_never_crashes():
    f = np.zeros((120, 160, 3), np.uint8)
    K2 = np.array([[100.0, 0, 80], [0, 100, 60], [0, 0, 1]])
    for t in ([-0.5, -0.5, 0.5], [-0.5, -0.5, 0.1], [0, 0, -5], [1e9, 0, 1], [0, 0, 1e-9], [0.3, 0.2, 1e-3]):
        for R in (np.eye(3), rot(1.2, 0.3, 0), rot(np.pi, 0, 0)):
            p = pose(R, t)
            tagsight.draw_cube(f, p, K2, inplace=True)
            tagsight.draw_axes(f, p, K2, inplace=True)
    tagsight.draw_outline(f, [[1e30, -1e30], [5, 5], [np.inf, 0]], inplace=True)


def test_cube_axes_outline_reject_bad_input():
    f = np.zeros((50, 60, 3), np.uint8)
    P = K @ np.column_stack([np.eye(3), [0, 0, 5.0]])
    with pytest.raises(ValueError, match="K is required"):
        tagsight.draw_cube(f, pose(np.eye(3), [0, 0, 5]))
    with pytest.raises(ValueError, match="K is only used"):
        tagsight.draw_cube(f, P, K)
    with pytest.raises(ValueError, match=r"\(3, 4\)"):
        tagsight.draw_cube(f, np.eye(3))
    with pytest.raises(TypeError, match="R"):
        tagsight.draw_cube(f, object(), K)
    with pytest.raises(ValueError, match="side"):
        tagsight.draw_cube(f, P, side=0)
    with pytest.raises(ValueError, match="0..255"):
        tagsight.draw_cube(f, P, color=(300, 0, 0))
    with pytest.raises(ValueError, match="triple"):
        tagsight.draw_cube(f, P, color=(1, 2))
    with pytest.raises(ValueError, match="thickness"):
        tagsight.draw_cube(f, P, thickness=0)
    with pytest.raises(tagsight.DegenerateError):
        tagsight.draw_cube(f, np.zeros((3, 4)))
    with pytest.raises(ValueError, match="length"):
        tagsight.draw_axes(f, P, length=np.nan)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        tagsight.draw_outline(f, np.zeros((4, 3)))
    with pytest.raises(ValueError, match="no pose"):
        tagsight.draw_cube(f, types.SimpleNamespace(pose=None, corners=np.zeros((4, 2))))


def test_detection_with_pose_draws():
    R, t = TILTED
    P = K @ np.column_stack([R, t])
    det = types.SimpleNamespace(pose=types.SimpleNamespace(R=R, t=t, P=P), homography=H_of(R, t))
    f = np.zeros((480, 640, 3), np.uint8)
    assert np.array_equal(tagsight.draw_cube(f, det), tagsight.draw_cube(f, P))
    assert np.array_equal(tagsight.draw_axes(f, det), tagsight.draw_axes(f, P))


# ------------------------------------------------------------------------------------------ filters


def test_gaussian_blur_matches_cv2():
    rng = np.random.default_rng(3)
    img = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    ours = render.gaussian_blur(img, 1.3)
    r = int(np.ceil(3 * 1.3))
    ref = cv2.GaussianBlur(img, (2 * r + 1, 2 * r + 1), 1.3, borderType=cv2.BORDER_REPLICATE)
    assert np.abs(ours.astype(int) - ref.astype(int)).max() <= 1
    assert np.array_equal(render.gaussian_blur(img, 0), img)


def test_motion_blur_matches_a_line_kernel():
    rng = np.random.default_rng(4)
    img = rng.integers(0, 256, (60, 80), dtype=np.uint8)
    ours = render.motion_blur(img, 6.0, 0.0)
    k = np.full((1, 7), 1 / 7.0)
    ref = cv2.filter2D(img.astype(np.float32), -1, k, borderType=cv2.BORDER_REPLICATE)
    assert np.abs(ours.astype(float) - ref).max() <= 1.0
    with pytest.raises(ValueError):
        render.motion_blur(img, -1)


# ------------------------------------------------------------------------------------------ fuzzing

from hypothesis import given, settings, strategies as st  # noqa: E402

_num = st.one_of(st.floats(-1e6, 1e6, allow_nan=False), st.sampled_from([0.0, 1e-300, -1e-300, 1e300, -1e300]))


@settings(max_examples=150, deadline=None)
@given(m=st.lists(_num, min_size=12, max_size=12), h=st.integers(1, 40), w=st.integers(1, 40), ch=st.sampled_from([1, 3, 4]))
def test_fuzz_drawing_never_panics(m, h, w, ch):
    frame = np.zeros((h, w, ch) if ch > 1 else (h, w), np.uint8)
    H = np.array(m[:9]).reshape(3, 3)
    P = np.array(m).reshape(3, 4)
    for call in (
        lambda: tagsight.overlay(frame, H, np.full((3, 5, 3), 200, np.uint8)),
        lambda: tagsight.draw_cube(frame, P),
        lambda: tagsight.draw_axes(frame, P),
        lambda: tagsight.draw_outline(frame, np.array(m[:8]).reshape(4, 2)),
        lambda: render.render_pattern(frame, H, np.eye(8, dtype=bool)),
    ):
        try:
            out = call()
        except tagsight.DegenerateError:
            continue
        except ValueError as e:  # only for non-finite input, which these values are not
            raise AssertionError(f"unexpected ValueError: {e}")
        assert out.shape == frame.shape and out.dtype == np.uint8


def test_empty_and_tiny_frames():
    H = np.array([[30.0, 0, 5], [0, 30, 5], [0, 0, 1]])
    P = K @ np.column_stack([np.eye(3), [0, 0, 5.0]])
    for shape in ((0, 0), (0, 5, 3), (1, 1), (1, 1, 3), (2, 1, 4), (3, 3, 1)):
        f = np.zeros(shape, np.uint8)
        assert tagsight.overlay(f, H, np.zeros((2, 2), np.uint8)).shape == shape
        assert tagsight.draw_cube(f, P).shape == shape
        assert tagsight.draw_axes(f, P).shape == shape
        assert tagsight.draw_outline(f, [[0, 0], [1, 1], [0, 1]]).shape == shape
