"""Drawing on frames: a template warped onto a tag, the cube standing on it, its axes, outlines.

All drawing is done by the Rust core (antialiased, only the pixels the drawing touches, GIL released).
Frames are numpy ``uint8`` arrays of shape (H, W) (gray) or (H, W, 3) (BGR, as OpenCV and the video
reader give them; (H, W, 4) BGRA also works, its alpha untouched). Every function returns the frame it
drew on: a copy of ``frame`` by default, ``frame`` itself with ``inplace=True``.

Geometry follows the package conventions: pixel centres at integer coordinates; the tag square [0,1]²
maps to the image by the homography H (u along TL→TR, v along TL→BL); the world frame is the handout's
(origin at the tag's TL corner, x toward TR, y toward BL, z into the tag), so the cube's top face is at
z = -side.

Lower-level helpers used by :mod:`tagsight.synth` (not re-exported at the package top level):
:func:`render_pattern`, :func:`fill_polygon`, :func:`gaussian_blur`, :func:`motion_blur`, :func:`add_noise`.
"""

from __future__ import annotations

import numbers
import os

import numpy as np

from . import _core

__all__ = ["overlay", "draw_cube", "draw_axes", "draw_outline", "Template"]

_DEFAULT_FACE = (60, 180, 255)  # BGR: warm orange
_DEFAULT_EDGE = (40, 40, 40)


# ---------------------------------------------------------------------------------------------- checks


def _frame(frame, name: str = "frame") -> np.ndarray:
    if not isinstance(frame, np.ndarray):
        raise TypeError(f"{name} must be a numpy uint8 array of shape (H, W) or (H, W, 3), got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise TypeError(f"{name} must have dtype uint8, got {frame.dtype}")
    if frame.ndim == 3 and frame.shape[2] not in (1, 3, 4) or frame.ndim not in (2, 3):
        raise ValueError(f"{name} must have shape (H, W), (H, W, 3) or (H, W, 4), got {frame.shape}")
    return frame


class _Target:
    """The array to draw on and how to hand the result back."""

    def __init__(self, frame, inplace: bool):
        frame = _frame(frame)
        self.orig = frame
        self.inplace = bool(inplace)
        if self.inplace and not frame.flags.writeable:
            raise ValueError("frame is read-only; pass inplace=False to draw on a copy")
        squeeze = frame.ndim == 3 and frame.shape[2] == 1
        work = frame[:, :, 0] if squeeze else frame
        if not self.inplace:
            work = np.array(work, copy=True, order="C")
        elif not _rows_contiguous(work):
            work = np.ascontiguousarray(work)
        self.work = work
        self.squeeze = squeeze

    def result(self) -> np.ndarray:
        if self.inplace:
            if self.work is not self.orig and not np.shares_memory(self.work, self.orig):
                if self.squeeze:
                    self.orig[:, :, 0] = self.work
                else:
                    self.orig[...] = self.work
            return self.orig
        return self.work[:, :, None] if self.squeeze else self.work


def _rows_contiguous(a: np.ndarray) -> bool:
    if a.ndim == 2:
        return a.strides[1] == 1 and a.strides[0] >= a.shape[1]
    return a.strides[2] == 1 and a.strides[1] == a.shape[2] and a.strides[0] >= a.shape[1] * a.shape[2]


def _matrix(m, shape, name: str) -> np.ndarray:
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"{name} must be a {shape[0]}x{shape[1]} array of numbers ({e})") from None
    if a.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} has non-finite entries")
    return np.ascontiguousarray(a)


def _color(c, name: str = "color") -> tuple:
    if isinstance(c, numbers.Real) and not isinstance(c, bool):
        c = (c, c, c)
    try:
        t = tuple(c)
    except TypeError:
        raise TypeError(f"{name} must be a BGR triple of integers 0..255, got {c!r}") from None
    if len(t) != 3 or not all(isinstance(v, numbers.Real) and not isinstance(v, bool) for v in t):
        raise ValueError(f"{name} must be a BGR triple of integers 0..255, got {c!r}")
    if not all(0 <= v <= 255 for v in t):
        raise ValueError(f"{name} components must be in 0..255, got {c!r}")
    return tuple(int(round(v)) for v in t)


def _positive(x, name: str, upper: float = 1000.0) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool):
        raise TypeError(f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not (0 < x <= upper):
        raise ValueError(f"{name} must be in (0, {upper:g}], got {x}")
    return x


def _unit(x, name: str) -> float:
    if not isinstance(x, numbers.Real) or isinstance(x, bool):
        raise TypeError(f"{name} must be a number, got {type(x).__name__}")
    x = float(x)
    if not (0.0 <= x <= 1.0):
        raise ValueError(f"{name} must be in [0, 1], got {x}")
    return x


def _homography(obj) -> np.ndarray:
    h = getattr(obj, "homography", None)
    if h is None and hasattr(obj, "H") and not isinstance(obj, np.ndarray):
        h = obj.H
    return _matrix(obj if h is None else h, (3, 3), "homography")


def _projection(pose_or_P, K) -> np.ndarray:
    """P (3x4) from a 3x4 array, or from an object with R and t (and K, or its own P)."""
    obj = pose_or_P
    if not isinstance(obj, (np.ndarray, list, tuple)) and getattr(obj, "R", None) is None:
        inner = getattr(obj, "pose", None)  # a Detection carrying its pose
        if inner is not None:
            obj = inner
        elif hasattr(obj, "pose"):
            raise ValueError("the detection has no pose (detect it with a camera to get one)")
    if isinstance(obj, (np.ndarray, list, tuple)):
        if K is not None:
            raise ValueError("K is only used with a pose (R, t); a 3x4 projection matrix already contains it")
        return _matrix(obj, (3, 4), "projection matrix P")
    R = getattr(obj, "R", None)
    t = getattr(obj, "t", None)
    if R is None or t is None:
        raise TypeError("pose must be a 3x4 projection matrix or an object with R (3x3) and t (3,)")
    R = _matrix(R, (3, 3), "pose.R")
    t = _matrix(np.asarray(t, dtype=np.float64).reshape(-1), (3,), "pose.t")
    if K is None:
        P = getattr(obj, "P", None)
        if P is None:
            raise ValueError("K is required to draw from a pose (R, t)")
        return _matrix(P, (3, 4), "pose.P")
    K = _matrix(K, (3, 3), "K")
    return np.ascontiguousarray(K @ np.column_stack([R, t]))


def _template(template) -> np.ndarray:
    if isinstance(template, (str, os.PathLike)):
        from .files import describe_error
        from .video import read_image

        try:  # regular files only, the pixel cap
            return read_image(template, keep_alpha=True, what="template")
        except FileNotFoundError as e:  # drawing functions raise ValueError for every bad argument
            raise ValueError(describe_error(e)) from None
    t = _frame(template, "template")
    if t.shape[0] == 0 or t.shape[1] == 0:
        raise ValueError(f"template is empty, shape {t.shape}")
    return t


def _call(fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except ValueError:
        raise
    except TypeError as e:  # argument conversion in the bindings
        raise TypeError(str(e)) from None


# ------------------------------------------------------------------------------------------- public API


class Template:
    """A template image prepared for repeated overlays (e.g. every frame of a video).

    Holds a pyramid of area-averaged levels, each half the size of the previous, so that
    :func:`overlay` samples the level with 1-2 texels per output pixel: no aliasing (shimmer) when the
    tag is small, and no per-frame resizing. ``image``: uint8 (h, w), (h, w, 3) BGR, (h, w, 4) BGRA, or an
    image file path. (A plain array works with :func:`overlay` too; it is then area-averaged per call
    when it is more than twice the tag's size.)
    """

    def __init__(self, image):
        img = _template(image)
        if img.ndim == 3 and img.shape[2] == 1:
            img = img[:, :, 0]
        levels = [np.ascontiguousarray(img)]
        while min(levels[-1].shape[:2]) >= 16:
            h, w = levels[-1].shape[:2]
            levels.append(_core.resize_area(levels[-1], (w + 1) // 2, (h + 1) // 2))
        self.levels = levels

    @property
    def image(self) -> np.ndarray:
        return self.levels[0]

    @property
    def shape(self) -> tuple:
        return self.levels[0].shape

    def level_for(self, H) -> np.ndarray:
        """The level to sample for the tag square's image under H (the finest one with < 2 texels/pixel)."""
        q = np.asarray(H, dtype=np.float64) @ np.array([[0, 1, 1, 0], [0, 0, 1, 1], [1, 1, 1, 1.0]])
        if not np.all(q[2] > 0) and not np.all(q[2] < 0):
            return self.levels[0]
        x, y = q[0] / q[2], q[1] / q[2]
        area = 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))
        h, w = self.levels[0].shape[:2]
        ratio = np.sqrt(w * h / max(area, 1.0))
        k = int(np.clip(np.floor(np.log2(max(ratio, 1.0))), 0, len(self.levels) - 1))
        return self.levels[k]

    def __repr__(self) -> str:
        return f"Template(shape={self.shape}, levels={len(self.levels)})"



def overlay(frame, detection_or_H, template, alpha: float = 1.0, *, inplace: bool = False) -> np.ndarray:
    """Warps ``template`` onto the tag: upright (its top edge along the tag's TL→TR edge), filling the
    tag square, bilinear, with antialiased edges.

    ``detection_or_H``: a detection (anything with ``.homography``) or a 3x3 homography mapping the tag
    square [0,1]² to the image. ``template``: uint8 (h, w), (h, w, 3) BGR or (h, w, 4) BGRA (its alpha
    is honoured), any size, an image file path, or a :class:`Template` (a prepared pyramid: best for
    video). A template more than twice the tag's size is area-averaged first, so small tags don't alias.
    ``alpha`` in [0, 1] blends the whole template.
    Raises ``DegenerateError`` for a singular H or one that maps part of the square to infinity.
    """
    H = _homography(detection_or_H)
    tpl = template.level_for(H) if isinstance(template, Template) else _template(template)
    alpha = _unit(alpha, "alpha")
    target = _Target(frame, inplace)
    if tpl.ndim == 3 and tpl.shape[2] == 1:
        tpl = tpl[:, :, 0]
    _call(_core.overlay, target.work, H, tpl, alpha)
    return target.result()


def draw_cube(
    frame,
    pose_or_P,
    K=None,
    side: float = 1.0,
    color=_DEFAULT_FACE,
    edges: bool = True,
    *,
    edge_color=_DEFAULT_EDGE,
    thickness: float = 2.0,
    alpha: float = 1.0,
    faces: bool = True,
    ambient: float = 0.35,
    inplace: bool = False,
) -> np.ndarray:
    """Draws the cube of side ``side`` standing on the tag (top face at z = -side): visible faces filled
    and flat-shaded by their angle to the camera, hidden faces culled, antialiased edges.

    ``pose_or_P``: a 3x4 projection matrix P = K[R|t]; or a pose (``.R``, ``.t``) with ``K`` (3x3) — or
    without K when the pose carries its own ``.P``; or a detection with a ``.pose``. ``side`` is in the
    pose's units (tag sides when the pose came from ``tag_size=1``). ``color``/``edge_color``: BGR.
    """
    P = _projection(pose_or_P, K)
    if not isinstance(side, numbers.Real) or isinstance(side, bool) or not np.isfinite(side) or side == 0:
        raise ValueError(f"side must be a finite non-zero number, got {side!r}")
    face = _color(color)
    edge = _color(edge_color, "edge_color")
    thickness = _positive(thickness, "thickness")
    alpha = _unit(alpha, "alpha")
    ambient = _unit(ambient, "ambient")
    target = _Target(frame, inplace)
    _call(
        _core.draw_cube, target.work, P, float(side), face, edge, thickness, bool(faces), bool(edges), alpha, ambient
    )
    return target.result()


def draw_axes(
    frame, pose_or_P, K=None, length: float = 1.0, *, thickness: float = 3.0, colors=None, inplace: bool = False
) -> np.ndarray:
    """Draws the tag's axes from its TL corner: x (toward TR) red, y (toward BL) green, z (into the tag,
    away from the camera) blue, each ``length`` long (pose units). Arguments as :func:`draw_cube`."""
    P = _projection(pose_or_P, K)
    if not isinstance(length, numbers.Real) or isinstance(length, bool) or not np.isfinite(length) or length == 0:
        raise ValueError(f"length must be a finite non-zero number, got {length!r}")
    thickness = _positive(thickness, "thickness")
    cols = ((0, 0, 255), (0, 255, 0), (255, 0, 0)) if colors is None else colors
    if len(cols) != 3:
        raise ValueError("colors must be three BGR triples (x, y, z)")
    cols = tuple(_color(c, "colors[i]") for c in cols)
    target = _Target(frame, inplace)
    _call(_core.draw_axes, target.work, P, float(length), thickness, cols)
    return target.result()


def draw_outline(
    frame, corners, color=(0, 255, 0), thickness: float = 2.0, *, closed: bool = True, alpha: float = 1.0,
    inplace: bool = False,
) -> np.ndarray:
    """Draws the antialiased polygon through ``corners`` ((N, 2) points, or an object with ``.corners``
    such as a detection), closed by default. ``thickness`` in pixels."""
    pts = getattr(corners, "corners", corners)
    try:
        pts = np.asarray(pts, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise TypeError(f"corners must be an (N, 2) array of numbers ({e})") from None
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"corners must have shape (N, 2), got {pts.shape}")
    color = _color(color)
    thickness = _positive(thickness, "thickness")
    alpha = _unit(alpha, "alpha")
    target = _Target(frame, inplace)
    _call(_core.draw_polyline, target.work, np.ascontiguousarray(pts), bool(closed), color, thickness, alpha)
    return target.result()


# ------------------------------------------------------------------------------ helpers for tagsight.synth


def render_pattern(
    frame, H, cells, *, margin: float = 0.0, supersample: int = 4, black: float = 0.0, white: float = 255.0,
    gain=(1.0, 0.0, 0.0), inplace: bool = False,
) -> np.ndarray:
    """Renders a grid of cell values (2-D uint8: 0 ink .. 255 white; or bool, True = white) through H
    (grid square [0,1]² → image) on white paper ``margin`` grid-sides wide, antialiased by
    ``supersample`` x ``supersample`` samples per pixel. ``gain = (g0, gu, gv)`` scales intensities by
    ``g0 + gu*u + gv*v`` over the sheet (uneven lighting)."""
    H = _matrix(H, (3, 3), "homography")
    c = np.asarray(cells)
    if c.dtype == bool:
        c = c.astype(np.uint8) * 255
    if c.ndim != 2 or c.size == 0:
        raise ValueError(f"cells must be a non-empty 2-D array, got shape {c.shape}")
    if c.dtype != np.uint8:
        if not np.issubdtype(c.dtype, np.number) or c.min() < 0 or c.max() > 255:
            raise ValueError("cells must hold values 0..255 (or booleans)")
        c = c.astype(np.uint8)
    if not isinstance(supersample, numbers.Integral) or not 1 <= supersample <= 16:
        raise ValueError(f"supersample must be an integer 1..16, got {supersample!r}")
    g = tuple(float(v) for v in gain)
    if len(g) != 3:
        raise ValueError("gain must be (g0, gu, gv)")
    target = _Target(frame, inplace)
    _call(_core.render_pattern, target.work, H, np.ascontiguousarray(c), float(margin), int(supersample),
          float(black), float(white), g)
    return target.result()


def fill_polygon(frame, points, color, *, alpha: float = 1.0, inplace: bool = False) -> np.ndarray:
    """Fills the convex polygon through ``points`` (N, 2), antialiased."""
    pts = np.ascontiguousarray(np.asarray(points, dtype=np.float64))
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points must have shape (N, 2), got {pts.shape}")
    target = _Target(frame, inplace)
    _call(_core.fill_convex_polygon, target.work, pts, _color(color), _unit(alpha, "alpha"))
    return target.result()


def gaussian_blur(frame, sigma: float, *, inplace: bool = False) -> np.ndarray:
    """Separable Gaussian blur of standard deviation ``sigma`` pixels (0 = none), borders replicated."""
    if not isinstance(sigma, numbers.Real) or not 0 <= sigma <= 200:
        raise ValueError(f"sigma must be in [0, 200] pixels, got {sigma!r}")
    target = _Target(frame, inplace)
    _call(_core.gaussian_blur, target.work, float(sigma))
    return target.result()


def motion_blur(frame, length: float, angle_deg: float = 0.0, *, inplace: bool = False) -> np.ndarray:
    """Linear motion blur: the mean along a ``length``-pixel segment at ``angle_deg`` (0 = +x, 90 = +y)."""
    if not isinstance(length, numbers.Real) or not 0 <= length <= 500:
        raise ValueError(f"motion blur length must be in [0, 500] pixels, got {length!r}")
    if not isinstance(angle_deg, numbers.Real) or not np.isfinite(angle_deg):
        raise ValueError(f"motion blur angle must be a finite number, got {angle_deg!r}")
    target = _Target(frame, inplace)
    _call(_core.motion_blur, target.work, float(length), float(angle_deg))
    return target.result()


def add_noise(frame, sigma: float, seed: int = 0, *, inplace: bool = False) -> np.ndarray:
    """Adds zero-mean sensor-like noise of standard deviation ``sigma`` (an Irwin-Hall approximation of
    a Gaussian: exact mean and variance, tails cut at 3.46 sigma), reproducibly from ``seed``."""
    if not isinstance(sigma, numbers.Real) or not 0 <= sigma <= 128:
        raise ValueError(f"noise sigma must be in [0, 128], got {sigma!r}")
    if not isinstance(seed, numbers.Integral) or not 0 <= seed < 2**64:
        raise ValueError(f"seed must be an integer in [0, 2**64), got {seed!r}")
    target = _Target(frame, inplace)
    _call(_core.add_noise, target.work, float(sigma), int(seed))
    return target.result()
