"""Synthetic scenes with exact ground truth: course AR tags (any ID, several per frame) printed on white
paper, lying on real photos or procedural textures, seen by a pinhole camera K under a known pose,
rendered anti-aliased by supersampling (in the Rust core), then degraded as a camera would: Gaussian
blur, motion blur, sensor noise, uneven lighting across the sheet, JPEG.

Geometry (the package conventions): each tag lives in its own handout frame — origin at its top-left
corner, x toward its top-right corner, y toward its bottom-left corner, z into the tag — and occupies
[0, side]² at z = 0. A pose (R, t) maps tag to camera coordinates, X_c = R X + t, and the tag square
[0,1]² maps to the image by H = K [r1 r2 t] diag(side, side, 1). The ground-truth corners (TL, TR, BR,
BL) are H applied to the unit square's corners: exact, in the pixel-centre convention the renderer uses.

Entry points:

* :func:`render_scene` — one frame from explicit tags / poses / degradations;
* :func:`random_tag_pose` — a pose with a given projected size and tilt, fully inside the image;
* :data:`PRESETS`, :func:`make_dataset`, :func:`write_dataset` — the named sets of issue 3
  (``standard``, ``hard``, ``motion``, ``lighting``, ``multi``, ``decoys``), ``cut`` (tags cut by
  the image border) and ``occluded`` (a thumb or a coin over a corner or part of a side of each tag;
  :func:`random_occluder`);
* :func:`camera_path`, :func:`handheld_sequence` — a hand-held camera moving over a tag on a textured
  floor (the demo's input); :func:`make_template_image` — the demo's template;
* ``tagsight synth`` — the command line (:func:`register_cli`).

cv2 is only used (lazily) to produce AprilTag / ArUco bitmaps for decoys and benchmarks.
"""

from __future__ import annotations

import dataclasses
import functools
import io
import json
import math
import numbers
import os
import pathlib
import zlib
from typing import Callable, Iterator, Optional

import numpy as np

from . import _core
from . import render as _render
from .geometry import apply_homography, default_camera, projection_matrix, rodrigues

__all__ = [
    "tag_homography",
    "tag_corners",
    "random_tag_pose",
    "render_scene",
    "make_background",
    "decoy_pattern",
    "tag_pattern",
    "tag36h11_pattern",
    "aruco_pattern",
    "PRESETS",
    "MARKERS",
    "make_dataset",
    "write_dataset",
    "camera_path",
    "handheld_sequence",
    "handheld_clip",
    "make_template_image",
    "random_sheet",
    "random_occluder",
    "register_cli",
]

BACKGROUND_KINDS = ("photo", "noise", "checker", "stripes", "gradient", "glyphs", "plain")
DECOY_KINDS = ("blank_frame", "random_cells", "checker", "square", "text", "apriltag", "aruco")


# ------------------------------------------------------------------------------------------ geometry


def _mat(a, shape, name) -> np.ndarray:
    try:
        m = np.asarray(a, dtype=np.float64)
    except (TypeError, ValueError):
        raise TypeError(f"{name} must be an array of numbers with shape {shape}") from None
    if len(shape) == 1 and m.size == shape[0]:
        m = m.reshape(shape)  # a vector may come as (3, 1) or (1, 3)
    if m.shape != shape:
        raise ValueError(f"{name} must have shape {shape}, got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise ValueError(f"{name} has non-finite entries")
    return m


def _check_K(K) -> np.ndarray:
    K = _mat(K, (3, 3), "K")
    if K[2, 0] != 0 or K[2, 1] != 0 or K[1, 0] != 0 or K[2, 2] <= 0 or K[0, 0] <= 0 or K[1, 1] <= 0:
        raise ValueError("K must be upper triangular with positive focal lengths and K[2,2] > 0")
    return K / K[2, 2]


def _check_R(R) -> np.ndarray:
    R = _mat(R, (3, 3), "R")
    if np.abs(R @ R.T - np.eye(3)).max() > 1e-6 or np.linalg.det(R) < 0:
        raise ValueError("R must be a rotation matrix (orthonormal, det +1)")
    return R


def tag_homography(K, R, t, side: float = 1.0) -> np.ndarray:
    """H = K [r1 r2 t] diag(side, side, 1): the tag square [0,1]² → image, normalised to H[2,2] = 1
    when possible."""
    K, R = _check_K(K), _check_R(R)
    t = _mat(t, (3,), "t")
    # The columns of P = K [R | t] for x, y and the origin, x and y scaled to the tag's side.
    H = projection_matrix(K, R, t)[:, [0, 1, 3]] * np.array([side, side, 1.0])
    return H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H


def tag_corners(H) -> np.ndarray:
    """The images of the unit square's corners TL, TR, BR, BL under H, (4, 2)."""
    return apply_homography(H, _UNIT_SQUARE)


_UNIT_SQUARE = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])


def _rodrigues(w) -> np.ndarray:
    return rodrigues(np.asarray(w, dtype=np.float64))


def _rotation_between(a, b) -> np.ndarray:
    """The smallest rotation taking unit vector a to unit vector b."""
    a = a / np.linalg.norm(a)
    b = b / np.linalg.norm(b)
    v = np.cross(a, b)
    s, c = np.linalg.norm(v), float(a @ b)
    if s < 1e-12:
        if c > 0:
            return np.eye(3)
        axis = np.cross(a, [1.0, 0, 0] if abs(a[0]) < 0.9 else [0, 1.0, 0])
        return _rodrigues(axis / np.linalg.norm(axis) * math.pi)
    return _rodrigues(v / s * math.atan2(s, c))


def _quad_area(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def _tilt_deg(R, t, side) -> float:
    """Angle between the tag's normal and the viewing ray to its centre."""
    centre = R @ np.array([side / 2, side / 2, 0.0]) + t
    c = abs(float(R[:, 2] @ centre)) / float(np.linalg.norm(centre))
    return math.degrees(math.acos(min(1.0, c)))


def random_tag_pose(
    K, width: int, height: int, side_px_range=(40, 400), max_tilt_deg: float = 60.0, rng=None, *,
    side: float = 1.0, min_tilt_deg: float = 0.0, border: float = 2.0, max_tries: int = 2000, inside: bool = True,
):
    """A random pose (R, t) of a tag of side ``side`` whose image is fully inside the image (``border``
    pixels clear), with projected size sqrt(area of the image quad) in ``side_px_range`` (sampled
    log-uniformly) and tilt — the angle between the tag's normal and the viewing ray to its centre —
    uniform in [min_tilt_deg, max_tilt_deg]; tilt axis and in-plane rotation uniform.

    ``inside=False`` asks for the opposite: a tag cut by the image border (its centre inside the image,
    at least one corner outside), for testing that cut tags are not reported with wrong corners.

    Raises ValueError when no such pose exists (e.g. a 600 px tag in a 640x480 image)."""
    K = _check_K(K)
    rng = np.random.default_rng(rng)
    lo, hi = (float(v) for v in side_px_range)
    if not (0 < lo <= hi):
        raise ValueError(f"side_px_range must be 0 < lo <= hi, got {side_px_range!r}")
    if not (0 <= min_tilt_deg <= max_tilt_deg < 89):
        raise ValueError(f"tilt range must be 0 <= min <= max < 89 degrees, got [{min_tilt_deg}, {max_tilt_deg}]")
    if not (isinstance(width, numbers.Integral) and isinstance(height, numbers.Integral) and width > 0 and height > 0):
        raise ValueError(f"width and height must be positive integers, got {width!r}x{height!r}")
    if hi > 2 * max(width, height):
        raise ValueError(f"a {hi:g} px tag cannot fit in a {width}x{height} image")
    Kinv = np.linalg.inv(K)
    f = math.sqrt(K[0, 0] * K[1, 1])
    half = np.array([side / 2, side / 2, 0.0])
    for _ in range(max_tries):
        target = math.exp(rng.uniform(math.log(lo), math.log(hi)))
        tilt = math.radians(rng.uniform(min_tilt_deg, max_tilt_deg))
        phi, psi = rng.uniform(0, 2 * math.pi, size=2)
        r_px = target * 0.5 if inside else 0.0
        cx = rng.uniform(min(r_px, width / 2), max(width - 1 - r_px, width / 2))
        cy = rng.uniform(min(r_px, height / 2), max(height - 1 - r_px, height / 2))
        d = Kinv @ np.array([cx, cy, 1.0])
        d /= np.linalg.norm(d)
        R = (
            _rotation_between(np.array([0.0, 0.0, 1.0]), d)
            @ _rodrigues(np.array([math.cos(phi), math.sin(phi), 0.0]) * tilt)
            @ _rodrigues(np.array([0.0, 0.0, psi]))
        )
        dist = f * side / target
        for _it in range(6):
            t = d * dist - R @ half
            corners = tag_corners(tag_homography(K, R, t, side))
            s_px = math.sqrt(_quad_area(corners))
            if not np.isfinite(s_px) or s_px == 0:
                break
            dist *= s_px / target
        t = d * dist - R @ half
        cam = (R @ np.array([[0, side, side, 0], [0, 0, side, side], [0, 0, 0, 0.0]])).T + t
        if np.any(cam[:, 2] <= 1e-6):
            continue
        corners = tag_corners(tag_homography(K, R, t, side))
        s_px = math.sqrt(_quad_area(corners))
        if not (lo * 0.999 <= s_px <= hi * 1.001):
            continue
        fits = (corners[:, 0].min() >= border and corners[:, 1].min() >= border
                and corners[:, 0].max() <= width - 1 - border and corners[:, 1].max() <= height - 1 - border)
        if fits == bool(inside):
            return R, t
    raise ValueError(
        f"could not place a tag of {lo:g}-{hi:g} px with tilt <= {max_tilt_deg:g} deg in a {width}x{height} image"
    )


# ------------------------------------------------------------------------------------------- patterns


def tag_pattern(tag_id: int) -> np.ndarray:
    """The course tag's 8x8 cells (uint8, 0 black, 255 white), upright."""
    if not isinstance(tag_id, numbers.Integral) or isinstance(tag_id, bool) or not 0 <= tag_id <= 15:
        raise ValueError(f"tag id must be an integer 0..15, got {tag_id!r}")
    return _core.tag_pattern(int(tag_id)).astype(np.uint8) * 255


@functools.lru_cache(maxsize=None)
def _all_tag_rotations() -> frozenset:
    out = set()
    for i in range(16):
        p = tag_pattern(i) > 127
        for k in range(4):
            out.add(np.rot90(p, k).tobytes())
    return frozenset(out)


def _is_course_tag(cells: np.ndarray) -> bool:
    """Would these 8x8 cells (thresholded at 128) read as a course tag in any rotation?"""
    c = np.asarray(cells)
    if c.shape != (8, 8):
        return False
    return (c > 127).tobytes() in _all_tag_rotations()


@functools.lru_cache(maxsize=1024)
def _cv2_marker(dict_name: str, marker_id: int) -> np.ndarray:
    try:
        import cv2  # dev dependency only
    except ImportError:
        raise RuntimeError("AprilTag/ArUco bitmaps need OpenCV (pip install opencv-python-headless)") from None
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, dict_name))
    n = d.markerSize + 2
    if not 0 <= marker_id < d.bytesList.shape[0]:
        raise ValueError(f"{dict_name} has ids 0..{d.bytesList.shape[0] - 1}, not {marker_id}")
    img = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1)
    out = np.where(img > 127, 255, 0).astype(np.uint8)
    out.flags.writeable = False  # cached: shared between callers
    return out


def tag36h11_pattern(marker_id: int = 0) -> np.ndarray:
    """The 8x8 cells (black border included) of AprilTag 36h11 marker ``marker_id`` (needs cv2). The
    AprilTag white quiet zone is the paper margin, as for the course tag."""
    return _cv2_marker("DICT_APRILTAG_36h11", marker_id)


def aruco_pattern(marker_id: int = 0) -> np.ndarray:
    """The 8x8 cells of ArUco DICT_6X6_250 marker ``marker_id`` (needs cv2)."""
    return _cv2_marker("DICT_6X6_250", marker_id)


def _glyph_block(rng, size: int = 96, ink: int = 0, paper: int = 255) -> np.ndarray:
    from PIL import Image, ImageDraw, ImageFont

    im = Image.new("L", (size, size), paper)
    dr = ImageDraw.Draw(im)
    chars = "ABCDEFGHKLMNPRSTUVWXYZ0123456789#%&@"
    fs = int(rng.integers(size // 6, size // 3))
    try:
        font = ImageFont.load_default(size=fs)
    except TypeError:  # Pillow < 10.1
        font = ImageFont.load_default()
    y = int(rng.integers(0, fs // 2 + 1))
    while y < size:
        s = "".join(rng.choice(list(chars), size=int(rng.integers(2, 8))))
        dr.text((int(rng.integers(0, size // 4 + 1)), y), s, fill=ink, font=font)
        y += int(fs * rng.uniform(1.0, 1.5))
    return np.asarray(im, dtype=np.uint8)


def decoy_pattern(kind: str, rng=None) -> np.ndarray:
    """Cells of a decoy — something a tag detector must NOT report:

    ``blank_frame`` (black border, blank white inside), ``random_cells`` (black border, random inner
    cells, or a real tag with structural cells flipped, verified not to read as a course tag in any
    rotation), ``checker`` (a checkerboard), ``square`` (a solid black square), ``text`` (glyphs),
    ``apriltag`` (tag36h11) and ``aruco`` (DICT_6X6_250) markers (need cv2)."""
    rng = np.random.default_rng(rng)
    if kind == "blank_frame":
        b = int(rng.integers(1, 3))
        n = 8 if b == 2 else int(rng.integers(5, 9))
        c = np.zeros((n, n), np.uint8)
        c[b:-b, b:-b] = 255
        return c
    if kind == "random_cells":
        for _ in range(1000):
            if rng.random() < 0.5:
                c = tag_pattern(int(rng.integers(0, 16))).copy()
                # Flip one or two structural cells (ring, orientation, inner border): invalid by design.
                structural = [(r, k) for r in range(1, 7) for k in range(1, 7) if not (3 <= r <= 4 and 3 <= k <= 4)]
                for j in rng.choice(len(structural), size=int(rng.integers(1, 3)), replace=False):
                    r, k = structural[j]
                    c[r, k] = 255 - c[r, k]
            else:
                c = np.zeros((8, 8), np.uint8)
                c[2:6, 2:6] = (rng.random((4, 4)) < 0.5) * 255
            if not _is_course_tag(c):
                return c
        raise RuntimeError("could not draw a non-tag pattern")  # pragma: no cover
    if kind == "checker":
        n = int(rng.integers(3, 10))
        return (((np.arange(n)[:, None] + np.arange(n)[None, :]) % 2) * 255).astype(np.uint8)
    if kind == "square":
        return np.zeros((1, 1), np.uint8)
    if kind == "text":
        return _glyph_block(rng)
    if kind == "apriltag":
        return tag36h11_pattern(int(rng.integers(0, 587)))
    if kind == "aruco":
        return aruco_pattern(int(rng.integers(0, 250)))
    raise ValueError(f"unknown decoy kind {kind!r}; expected one of {', '.join(DECOY_KINDS)}")


# ----------------------------------------------------------------------------------------- backgrounds


def _data_dir() -> Optional[pathlib.Path]:
    cands = []
    if os.environ.get("TAGSIGHT_DATA"):
        cands.append(pathlib.Path(os.environ["TAGSIGHT_DATA"]))
    root = pathlib.Path(__file__).resolve().parents[2]
    cands += [root.parent / "shared" / "data", pathlib.Path.cwd().parent / "shared" / "data"]
    for c in cands:
        if (c / "apriltag_test").is_dir() or (c / "aruco_photos").is_dir():
            return c
    return None


@functools.lru_cache(maxsize=None)
def _photo_paths() -> tuple:
    d = _data_dir()
    if d is None:
        return ()
    out = sorted((d / "apriltag_test").glob("*.jpg")) + sorted((d / "aruco_photos").glob("*.jpg"))
    return tuple(out)


@functools.lru_cache(maxsize=16)
def _load_photo(path: str) -> np.ndarray:
    from PIL import Image

    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _resize(rgb: np.ndarray, width: int, height: int, rng) -> np.ndarray:
    """A random crop (zoom 1..1.6, random flip) resized to cover width x height."""
    from PIL import Image

    H, W = rgb.shape[:2]
    s = max(width / W, height / H) * rng.uniform(1.0, 1.6)
    cw, ch = min(W, width / s), min(H, height / s)
    x0, y0 = rng.uniform(0, W - cw), rng.uniform(0, H - ch)
    im = Image.fromarray(rgb).resize((width, height), Image.BICUBIC, box=(x0, y0, x0 + cw, y0 + ch))
    a = np.asarray(im)
    if rng.random() < 0.5:
        a = a[:, ::-1]
    return a


def _value_noise(rng, width, height, octaves=5, base=8):
    from PIL import Image

    acc = np.zeros((height, width), np.float32)
    amp, tot = 1.0, 0.0
    for o in range(octaves):
        n = base * 2**o
        g = (rng.random((max(2, n * height // max(width, 1) + 2), n + 2)) * 255).astype(np.uint8)
        up = np.asarray(Image.fromarray(g).resize((width, height), Image.BICUBIC), dtype=np.float32)
        acc += amp * up
        tot += amp
        amp *= 0.55
    return acc / tot


def make_background(width: int, height: int, kind: Optional[str] = None, rng=None) -> np.ndarray:
    """A BGR uint8 background: ``photo`` (a random crop of the real photos in ../shared/data — full of
    AprilTag/ArUco markers; falls back to a texture when the data is not there), ``noise`` (multi-octave
    value noise), ``checker`` (rotated checkerboard), ``stripes``, ``gradient``, ``glyphs`` (text-like
    blocks), ``plain``; ``None`` picks one at random."""
    if not (isinstance(width, numbers.Integral) and isinstance(height, numbers.Integral)) or not (
        1 <= width <= 16384 and 1 <= height <= 16384
    ):
        raise ValueError(f"background size must be positive integers up to 16384, got {width!r}x{height!r}")
    rng = np.random.default_rng(rng)
    if kind is None:
        kinds = list(BACKGROUND_KINDS) + (["photo"] * 3 if _photo_paths() else [])
        kind = str(rng.choice(kinds))
    if kind not in BACKGROUND_KINDS:
        raise ValueError(f"unknown background kind {kind!r}; expected one of {', '.join(BACKGROUND_KINDS)}")
    c1, c2 = rng.integers(0, 256, size=3), rng.integers(0, 256, size=3)
    if kind in ("checker", "stripes", "gradient"):
        yy, xx = np.ogrid[0:height, 0:width]
        yy, xx = yy.astype(np.float32), xx.astype(np.float32)
    if kind == "photo":
        paths = _photo_paths()
        if not paths:
            kind = "noise"
        else:
            rgb = _load_photo(str(paths[int(rng.integers(0, len(paths)))]))
            return np.ascontiguousarray(_resize(rgb, width, height, rng)[:, :, ::-1])
    if kind == "noise":
        chans = [_value_noise(rng, width, height) for _ in range(3)]
        img = np.stack(chans, axis=2)
        lo, hi = img.min(), img.max()
        img = (img - lo) / max(hi - lo, 1e-6) * rng.uniform(120, 255) + rng.uniform(0, 60)
    elif kind == "checker":
        s = rng.uniform(6, 90)
        a = rng.uniform(0, math.pi)
        u = (xx * math.cos(a) + yy * math.sin(a)) / s
        v = (-xx * math.sin(a) + yy * math.cos(a)) / s
        m = ((np.floor(u) + np.floor(v)) % 2)[:, :, None]
        img = c1 * m + c2 * (1 - m)
    elif kind == "stripes":
        s = rng.uniform(4, 60)
        a = rng.uniform(0, math.pi)
        w = 0.5 + 0.5 * np.sin((xx * math.cos(a) + yy * math.sin(a)) * 2 * math.pi / s)
        if rng.random() < 0.5:
            w = (w > 0.5).astype(np.float32)
        img = c1 * w[:, :, None] + c2 * (1 - w[:, :, None])
    elif kind == "gradient":
        a = rng.uniform(0, 2 * math.pi)
        w = xx * math.cos(a) + yy * math.sin(a)
        w = ((w - w.min()) / max(float(w.max() - w.min()), 1e-6))[:, :, None]
        img = c1 * w + c2 * (1 - w)
    elif kind == "glyphs":
        from PIL import Image

        bs = 96
        tiles = []
        for _ in range(4):
            ink, paper = (0, int(rng.integers(180, 256))) if rng.random() < 0.7 else (int(rng.integers(180, 256)), 0)
            tiles.append(_glyph_block(rng, bs, ink, paper))
        ny, nx = height // bs + 1, width // bs + 1
        rows = [np.hstack([tiles[int(rng.integers(0, 4))] for _ in range(nx)]) for _ in range(ny)]
        g = np.vstack(rows)[:height, :width]
        scale = rng.uniform(0.6, 2.0)
        g = np.asarray(Image.fromarray(g).resize((max(1, int(width * scale)), max(1, int(height * scale))), Image.BILINEAR))
        g = np.pad(g, ((0, max(0, height - g.shape[0])), (0, max(0, width - g.shape[1]))), mode="wrap")[:height, :width]
        img = np.repeat(g[:, :, None].astype(np.float32), 3, axis=2)
    else:  # plain
        img = np.broadcast_to(c1.astype(np.float32), (height, width, 3)) + rng.normal(0, 2, (height, width, 1))
    return np.clip(img, 0, 255).astype(np.uint8)


def _prepare_background(background, width, height, rng) -> np.ndarray:
    if background is None or isinstance(background, str):
        return make_background(width, height, background, rng)
    if isinstance(background, (int, float)) and not isinstance(background, bool):
        if not 0 <= background <= 255:
            raise ValueError(f"a constant background must be 0..255, got {background}")
        return np.full((height, width, 3), int(round(background)), np.uint8)
    if not isinstance(background, np.ndarray):
        raise TypeError("background must be None, a kind name, a gray level or a uint8 image array")
    b = background
    if b.dtype != np.uint8:
        raise TypeError(f"background image must be uint8, got {b.dtype}")
    if b.ndim == 2:
        b = np.repeat(b[:, :, None], 3, axis=2)
    if b.ndim != 3 or b.shape[2] not in (3, 4) or b.shape[0] == 0 or b.shape[1] == 0:
        raise ValueError(f"background image must be (H, W), (H, W, 3) or (H, W, 4), got {background.shape}")
    b = b[:, :, :3]
    if b.shape[:2] != (height, width):
        b = _resize(np.ascontiguousarray(b[:, :, ::-1]), width, height, rng)[:, :, ::-1]
    return np.array(b, dtype=np.uint8, order="C", copy=True)


# ----------------------------------------------------------------------------------------- the scene


def _sheet_gain(lighting, margin, rng):
    """(g0, gu, gv): gain from lighting[0] to lighting[1] linearly across the sheet in a random direction."""
    lo, hi = (float(v) for v in lighting)
    if not (0 <= lo <= 4 and 0 <= hi <= 4):
        raise ValueError(f"lighting gains must be in [0, 4], got {lighting!r}")
    a = rng.uniform(0, 2 * math.pi)
    cu, cv = math.cos(a), math.sin(a)
    corners = [(-margin, -margin), (1 + margin, -margin), (1 + margin, 1 + margin), (-margin, 1 + margin)]
    s = [cu * u + cv * v for u, v in corners]
    smin, smax = min(s), max(s)
    k = (hi - lo) / (smax - smin)
    return (lo - k * smin, k * cu, k * cv)


def _tag_spec(tag, i) -> dict:
    if not isinstance(tag, dict):
        raise TypeError(f"tags[{i}] must be a dict with 'id' or 'pattern', 'R', 't' (and optional 'side', 'margin')")
    if ("id" in tag) == ("pattern" in tag) and not ("id" in tag and "pattern" in tag):
        raise ValueError(f"tags[{i}] needs exactly one of 'id' (0..15) or 'pattern' (an NxN cell array)")
    for k in ("R", "t"):
        if k not in tag:
            raise ValueError(f"tags[{i}] has no {k!r}")
    cells = np.asarray(tag["pattern"]) if "pattern" in tag else tag_pattern(tag["id"])
    if "id" in tag and "pattern" in tag and (not isinstance(tag["id"], numbers.Integral) or isinstance(tag["id"], bool)):
        raise ValueError(f"tags[{i}]['id'] must be an integer, got {tag['id']!r}")
    if cells.dtype == bool:
        cells = cells.astype(np.uint8) * 255
    if cells.ndim != 2 or cells.size == 0:
        raise ValueError(f"tags[{i}]['pattern'] must be a 2-D cell array, got shape {cells.shape}")
    side = float(tag.get("side", 1.0))
    margin = float(tag.get("margin", 0.25))
    if not (side > 0 and math.isfinite(side)):
        raise ValueError(f"tags[{i}]['side'] must be positive, got {tag.get('side')!r}")
    if not (0 <= margin <= 100):
        raise ValueError(f"tags[{i}]['margin'] must be in [0, 100] tag sides, got {tag.get('margin')!r}")
    black, white = float(tag.get("black", 20.0)), float(tag.get("white", 235.0))
    if not (0 <= black <= 255 and 0 <= white <= 255):
        raise ValueError(f"tags[{i}] black/white levels must be in 0..255")
    return dict(
        id=tag.get("id"), cells=np.ascontiguousarray(cells.astype(np.uint8)), R=_check_R(tag["R"]),
        t=_mat(tag["t"], (3,), f"tags[{i}]['t']"), side=side, margin=margin, black=black, white=white,
        gain=tag.get("gain"), kind=tag.get("kind"), occluder=_check_occluder(tag.get("occluder"), i),
    )


def _jpeg(img_bgr: np.ndarray, quality: int) -> np.ndarray:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.ascontiguousarray(img_bgr[:, :, ::-1])).save(buf, format="JPEG", quality=int(quality))
    buf.seek(0)
    with Image.open(buf) as im:
        return np.ascontiguousarray(np.asarray(im.convert("RGB"))[:, :, ::-1])


def render_scene(
    width: int, height: int, K, tags, background=None, *, supersample: int = 4, gaussian_blur: float = 0,
    motion_blur=None, noise_sigma: float = 0, jpeg_quality: Optional[int] = None, lighting=None, decoys=(),
    seed=None, exposure: float = 1.0,
):
    """Renders one frame. Returns ``(image, truth)``: a (height, width, 3) BGR uint8 image and a dict.

    ``tags``: list of dicts with ``id`` (0..15) or ``pattern`` (NxN cells, 0..255 or bool; with both,
    the pattern is drawn and the id only recorded), ``R``
    (3x3), ``t`` (3,), optional ``side`` (1.0), ``margin`` (white paper around the black square, in
    tag sides; 0.25), ``black``/``white`` (ink and paper levels; 20/235), ``gain`` ((g0, gu, gv):
    lighting over the sheet in tag coordinates), ``occluder`` (drawn over the tag right after it, in tag
    coordinates: ``shape`` "disc" or "thumb", ``centre`` (u, v), ``radius``, for a thumb ``length`` and
    ``angle`` (radians) of its body, ``color`` BGR, ``texture`` a seed; see :func:`random_occluder`). ``decoys``: more patterns drawn the same way, that are
    not course tags: dicts like tags (with ``pattern`` and an optional ``kind``), or kind names (see
    :func:`decoy_pattern`) placed at random poses. Sheets are drawn in order (decoys first), later
    ones over earlier ones; the caller keeps them apart if it needs to.
    ``background``: None (a random texture or photo), a kind name (see :func:`make_background`), a gray
    level, or an image (resized/cropped to fit). ``motion_blur``: (length_px, angle_deg) or None.
    ``lighting``: (gain_lo, gain_hi) — each sheet gets a linear gain gradient from lo to hi in a random
    direction (unless the tag dict gives its own ``gain``). ``exposure``: a gain applied after the
    blurs and clipped at 255, as an over-exposed sensor does (>1 makes the white paper saturate, and
    blurred white then grows into black). Degradations apply in the order blur, motion blur,
    exposure, noise, JPEG.

    ``truth``: ``width``, ``height``, ``K``; ``tags``: per tag ``id``, ``corners`` (4x2, TL, TR, BR, BL,
    exact), ``homography`` (unit square → image), ``R``, ``t``, ``side``, ``margin``, ``side_px``
    (sqrt of the quad's area), ``min_edge_px`` (its shortest edge), ``inside`` (all four corners in the
    image), ``tilt_deg``, ``gain``, ``occluded`` (4 bools: which corners TL, TR, BR, BL lie under the
    tag's occluder) and, with an occluder, ``occluder`` (``shape``, ``color``, ``colour_kind``,
    ``polygon``: its outline in the image); ``decoys``: ``kind`` and ``corners``; and the
    degradation parameters. Numbers are numpy arrays; :func:`truth_to_json` makes it JSON-ready."""
    if not (isinstance(width, numbers.Integral) and isinstance(height, numbers.Integral)) or isinstance(width, bool):
        raise TypeError(f"width and height must be integers, got {width!r}, {height!r}")
    if not (8 <= width <= 16384 and 8 <= height <= 16384):
        raise ValueError(f"image size must be 8..16384 pixels per side, got {width}x{height}")
    K = _check_K(K)
    if not isinstance(supersample, numbers.Integral) or not 1 <= supersample <= 16:
        raise ValueError(f"supersample must be an integer 1..16, got {supersample!r}")
    if not isinstance(gaussian_blur, numbers.Real) or not 0 <= gaussian_blur <= 50:
        raise ValueError(f"gaussian_blur must be a sigma in [0, 50] pixels, got {gaussian_blur!r}")
    if isinstance(exposure, bool) or not isinstance(exposure, numbers.Real) or not 0.1 <= exposure <= 16:
        raise ValueError(f"exposure must be a gain in [0.1, 16], got {exposure!r}")
    if not isinstance(noise_sigma, numbers.Real) or not 0 <= noise_sigma <= 128:
        raise ValueError(f"noise_sigma must be in [0, 128], got {noise_sigma!r}")
    if jpeg_quality is not None and (not isinstance(jpeg_quality, numbers.Integral) or not 1 <= jpeg_quality <= 100):
        raise ValueError(f"jpeg_quality must be an integer 1..100 or None, got {jpeg_quality!r}")
    if motion_blur is not None:
        try:
            mb_len, mb_ang = (float(v) for v in motion_blur)
        except (TypeError, ValueError):
            raise ValueError(f"motion_blur must be (length_px, angle_deg) or None, got {motion_blur!r}") from None
        if not (0 <= mb_len <= 200 and math.isfinite(mb_ang)):
            raise ValueError(f"motion blur length must be in [0, 200] px, got {mb_len}")
    if lighting is not None:
        try:
            lighting = tuple(float(v) for v in lighting)
        except (TypeError, ValueError):
            raise ValueError(f"lighting must be (gain_lo, gain_hi), got {lighting!r}") from None
        if len(lighting) != 2:
            raise ValueError(f"lighting must be (gain_lo, gain_hi), got {lighting!r}")
    if isinstance(tags, dict):
        raise TypeError("tags must be a list of dicts (wrap a single tag in a list)")
    specs = [_tag_spec(t, i) for i, t in enumerate(tags)]
    rng = np.random.default_rng(seed)
    if isinstance(decoys, (str, dict)):
        decoys = [decoys]
    decoys = [random_sheet(rng, K, width, height, (min(30, width // 4), min(300, width // 2, height // 2)), 60,
                     pattern=decoy_pattern(d, rng), kind=d) if isinstance(d, str) else d for d in decoys]
    dspecs = [_tag_spec(d, i) for i, d in enumerate(decoys)]
    img = _prepare_background(background, width, height, rng)

    truth_tags, truth_decoys = [], []
    for is_decoy, group in ((True, dspecs), (False, specs)):
        for s in group:
            H = tag_homography(K, s["R"], s["t"], s["side"])
            if s["gain"] is not None:
                gain = tuple(float(v) for v in s["gain"])
            elif lighting is not None:
                gain = _sheet_gain(lighting, s["margin"], rng)
            else:
                gain = (1.0, 0.0, 0.0)
            _render.render_pattern(img, H, s["cells"], margin=s["margin"], supersample=int(supersample),
                                   black=s["black"], white=s["white"], gain=gain, inplace=True)
            corners = tag_corners(H)
            occ = None
            if s["occluder"] is not None:
                occ = _draw_occluder(img, H, s["occluder"], rng)
            if is_decoy:
                truth_decoys.append(dict(kind=s["kind"], corners=corners, homography=H))
            else:
                truth_tags.append(dict(
                    id=None if s["id"] is None else int(s["id"]), corners=corners, homography=H, R=s["R"], t=s["t"],
                    side=s["side"], margin=s["margin"], side_px=math.sqrt(_quad_area(corners)),
                    min_edge_px=float(np.linalg.norm(corners - np.roll(corners, -1, axis=0), axis=1).min()),
                    inside=bool(corners.min() >= 0 and corners[:, 0].max() <= width - 1 and corners[:, 1].max() <= height - 1),
                    tilt_deg=_tilt_deg(s["R"], s["t"], s["side"]), gain=gain,
                    occluded=[False] * 4 if occ is None else occ["occluded"],
                ))
                if occ is not None:
                    truth_tags[-1]["occluder"] = {k: occ[k] for k in ("shape", "color", "colour_kind", "polygon")}
    if gaussian_blur > 0:
        _render.gaussian_blur(img, float(gaussian_blur), inplace=True)
    if motion_blur is not None and mb_len >= 1:
        _render.motion_blur(img, mb_len, mb_ang, inplace=True)
    if exposure != 1.0:
        img[...] = np.clip(img.astype(np.float32) * np.float32(exposure), 0, 255).astype(np.uint8)
    if noise_sigma > 0:
        _render.add_noise(img, float(noise_sigma), int(rng.integers(0, 2**63)), inplace=True)
    if jpeg_quality is not None:
        img = _jpeg(img, jpeg_quality)
    truth = dict(
        width=int(width), height=int(height), K=K, tags=truth_tags, decoys=truth_decoys,
        gaussian_blur=float(gaussian_blur), motion_blur=None if motion_blur is None else (mb_len, mb_ang),
        noise_sigma=float(noise_sigma), jpeg_quality=None if jpeg_quality is None else int(jpeg_quality),
        lighting=lighting, supersample=int(supersample), exposure=float(exposure),
    )
    return img, truth


def truth_to_json(truth):
    """A deep copy of a truth dict with numpy arrays turned into lists (JSON-serialisable)."""
    if isinstance(truth, dict):
        return {k: truth_to_json(v) for k, v in truth.items()}
    if isinstance(truth, (list, tuple)):
        return [truth_to_json(v) for v in truth]
    if isinstance(truth, np.ndarray):
        return truth.tolist()
    if isinstance(truth, np.generic):
        return truth.item()
    return truth


__all__.append("truth_to_json")


# ----------------------------------------------------------------------------------------- occluders

OCCLUDER_SHAPES = ("disc", "thumb")
OCCLUDER_COLOURS = ("skin", "grey", "bright", "dark")


def _check_occluder(occ, i):
    """Validates a tag's ``occluder`` dict (see :func:`render_scene`); None passes through."""
    if occ is None:
        return None
    if not isinstance(occ, dict):
        raise TypeError(f"tags[{i}]['occluder'] must be a dict with 'shape', 'centre', 'radius', 'color'")
    shape = occ.get("shape", "disc")
    if shape not in OCCLUDER_SHAPES:
        raise ValueError(f"tags[{i}]['occluder'] shape must be one of {', '.join(OCCLUDER_SHAPES)}, got {shape!r}")
    try:
        cu, cv = (float(v) for v in occ["centre"])
        r = float(occ["radius"])
        color = tuple(int(v) for v in occ.get("color", (128, 128, 128)))
    except (KeyError, TypeError, ValueError):
        raise ValueError(f"tags[{i}]['occluder'] needs 'centre' (u, v), 'radius' (tag sides) and a BGR 'color'") from None
    if not (math.isfinite(cu) and math.isfinite(cv) and 0 < r <= 2 and len(color) == 3
            and all(0 <= c <= 255 for c in color)):
        raise ValueError(f"tags[{i}]['occluder'] has a bad centre, radius (0, 2] or color")
    length = float(occ.get("length", 0.0))
    angle = float(occ.get("angle", 0.0))
    if not (0 <= length <= 4 and math.isfinite(angle)):
        raise ValueError(f"tags[{i}]['occluder'] length must be in [0, 4] tag sides")
    return dict(shape=shape, centre=(cu, cv), radius=r, length=length, angle=angle, color=color,
                texture=int(occ.get("texture", 0)), colour_kind=occ.get("colour_kind"))


def _occluder_polygon(o, n: int = 48) -> np.ndarray:
    """The occluder's outline in tag coordinates (N, 2), convex: a disc, or a thumb — a capsule whose
    rounded tip is the disc at ``centre`` and whose body runs ``length`` tag sides in direction ``angle``."""
    cu, cv = o["centre"]
    r = o["radius"]
    if o["shape"] == "disc" or o["length"] <= 0:
        a = np.linspace(0, 2 * math.pi, n, endpoint=False)
        return np.stack([cu + r * np.cos(a), cv + r * np.sin(a)], axis=1)
    ax = np.array([math.cos(o["angle"]), math.sin(o["angle"])])
    nrm = np.array([-ax[1], ax[0]])
    # The tip: the half circle facing away from the body; the body: straight sides, a flatter far end.
    a = np.linspace(math.pi / 2, 3 * math.pi / 2, n // 2)
    tip = np.array([cu, cv]) + r * (np.cos(a)[:, None] * ax + np.sin(a)[:, None] * nrm)
    far = np.array([cu, cv]) + o["length"] * ax
    b = np.linspace(-math.pi / 2, math.pi / 2, n // 4)
    end = far + 1.1 * r * (0.35 * np.cos(b)[:, None] * ax + np.sin(b)[:, None] * nrm)
    return np.concatenate([tip, end])


def _clip_unit_square(poly: np.ndarray) -> np.ndarray:
    """The part of a convex polygon inside the unit square (Sutherland-Hodgman); may be empty."""
    pts = [tuple(p) for p in poly]
    for axis, keep_low, bound in ((0, False, 0.0), (0, True, 1.0), (1, False, 0.0), (1, True, 1.0)):
        out = []
        inside = (lambda p: p[axis] <= bound) if keep_low else (lambda p: p[axis] >= bound)
        for j in range(len(pts)):
            a, b = pts[j - 1], pts[j]
            ia, ib = inside(a), inside(b)
            if ia != ib:
                t = (bound - a[axis]) / (b[axis] - a[axis])
                out.append((a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])))
            if ib:
                out.append(b)
        pts = out
        if not pts:
            break
    return np.asarray(pts, dtype=np.float64).reshape(-1, 2)


def _inside_convex(poly: np.ndarray, p) -> bool:
    d = np.roll(poly, -1, axis=0) - poly
    c = d[:, 0] * (p[1] - poly[:, 1]) - d[:, 1] * (p[0] - poly[:, 0])
    return bool(np.all(c >= 0) or np.all(c <= 0))


def _draw_occluder(img, H, o, rng) -> dict:
    """Draws occluder ``o`` (tag coordinates) through H, shaded and textured; returns its truth: the
    outline in the image and which of the corners TL, TR, BR, BL it covers."""
    poly = _occluder_polygon(o)
    img_poly = apply_homography(H, poly)
    base = np.array(o["color"], dtype=np.float64)
    _render.fill_polygon(img, img_poly, tuple(int(v) for v in base), inplace=True)
    trng = np.random.default_rng([o["texture"], 7])
    # Shading: the body lighter towards the middle (a rounded object lit from above).
    cen = poly.mean(axis=0)
    for k, f in enumerate((0.75, 0.5)):
        shade = np.clip(base * (1.0 + 0.08 * (k + 1)) + 6, 0, 255)
        _render.fill_polygon(img, apply_homography(H, cen + f * (poly - cen)), tuple(int(v) for v in shade),
                             alpha=0.5, inplace=True)
    # Texture: small blotches of darker and lighter tone inside the outline.
    r = o["radius"]
    for _ in range(int(trng.integers(8, 16))):
        a = trng.uniform(0, 2 * math.pi)
        rad = r * trng.uniform(0.08, 0.22)
        centre = cen + (0.85 * trng.uniform(0, 1)) * (poly[int(trng.integers(0, len(poly)))] - cen)
        ang = np.linspace(0, 2 * math.pi, 12, endpoint=False)
        blob = centre + rad * np.stack([np.cos(ang + a), 0.6 * np.sin(ang + a)], axis=1)
        tone = np.clip(base * trng.uniform(0.8, 1.2) + trng.uniform(-20, 20), 0, 255)
        _render.fill_polygon(img, apply_homography(H, blob), tuple(int(v) for v in tone),
                             alpha=float(trng.uniform(0.3, 0.7)), inplace=True)
    occluded = [_inside_convex(poly, c) for c in _UNIT_SQUARE]
    return dict(shape=o["shape"], color=list(o["color"]), colour_kind=o["colour_kind"], polygon=img_poly,
                occluded=occluded)


def _corner_frame(k: int, p):
    """Tag coordinates of a point given in corner k's frame (corner k at the origin, u along the side
    leaving it clockwise, v along the other side, both inwards): the unit square turned k quarter turns."""
    u, v = p
    return [(u, v), (1 - v, u), (1 - u, 1 - v), (v, 1 - u)][k]


def _occluder_colour(rng) -> tuple:
    kind = str(rng.choice(OCCLUDER_COLOURS, p=[0.4, 0.2, 0.2, 0.2]))
    if kind == "skin":
        r = rng.uniform(170, 240)
        return kind, (int(r * rng.uniform(0.5, 0.7)), int(r * rng.uniform(0.7, 0.85)), int(r))
    lo, hi = {"grey": (80, 170), "bright": (215, 255), "dark": (10, 60)}[kind]
    g = rng.uniform(lo, hi)
    return kind, tuple(int(np.clip(g + rng.uniform(-8, 8), 0, 255)) for _ in range(3))


def random_occluder(rng, max_depth_cells: float = 1.5, max_side_fraction: float = 1 / 3, max_tries: int = 500):
    """A random occluder for a tag (an ``occluder`` dict for :func:`render_scene`): a disc (a coin) or a
    thumb (a capsule coming in from outside), skin, grey, bright or dark, textured. It covers, in tag
    coordinates, either one corner — the covered part of the tag within ``max_depth_cells`` cells of both
    sides meeting there — or a stretch of one side up to ``max_side_fraction`` of its length, at most
    ``max_depth_cells`` deep (the stretch may include a corner). At least 0.4 cell deep either way."""
    c = 1.0 / 8
    dmax = max_depth_cells * c
    for tries in range(max_tries):
        # The depth aimed at, uniform in [0.6 cell, max]: without it most covers would be shallow.
        target = rng.uniform(min(0.6 * c, dmax), dmax) if tries < max_tries - 50 else dmax
        k = int(rng.integers(0, 4))
        side_mode = rng.random() < 0.4
        shape = "thumb" if rng.random() < 0.5 else "disc"
        radius = float(rng.uniform(0.7, 1.5) * c if shape == "thumb" else rng.uniform(0.8, 2.2) * c)
        if side_mode:
            # Local frame: the side is v = 0, u in [0, 1]; the centre outside it (v < ~0).
            u0 = rng.uniform(-0.05, 1.05)
            local = (u0, float(rng.uniform(-radius, 0.3 * radius)))
            out_dir = math.pi * 1.5 + rng.uniform(-0.5, 0.5)  # away from the tag (-v)
        else:
            local = tuple(float(v) for v in rng.uniform(-radius, 0.35 * radius, size=2))
            out_dir = math.pi * 1.25 + rng.uniform(-0.6, 0.6)  # away along the diagonal
        cu, cv = _corner_frame(k, local)
        # Directions turn with the frame: local u axis of corner k is tag (1,0) turned k quarter turns.
        angle = out_dir + k * math.pi / 2
        kind, colour = _occluder_colour(rng)
        o = dict(shape=shape, centre=(cu, cv), radius=radius, length=float(rng.uniform(2, 6) * c) if shape == "thumb" else 0.0,
                 angle=float(angle), color=colour, texture=int(rng.integers(0, 2**31)))
        clipped = _clip_unit_square(_occluder_polygon(_check_occluder(o, 0)))
        if len(clipped) < 3:
            continue
        loc = np.array([_corner_frame((4 - k) % 4, p) for p in clipped])  # back to the local frame
        umin, umax = loc[:, 0].min(), loc[:, 0].max()
        vmax = loc[:, 1].max()
        if side_mode:
            ok = target - 0.25 * c <= vmax <= target and umax - umin <= max_side_fraction and umax - umin >= c
        else:
            ok = (umin <= 1e-9 and loc[:, 1].min() <= 1e-9 and min(umax, vmax) >= 0.4 * c
                  and target - 0.25 * c <= max(umax, vmax) <= target
                  and _inside_convex(_occluder_polygon(_check_occluder(o, 0)), _UNIT_SQUARE[k]))
        if ok:
            o["colour_kind"] = kind
            return o
    raise RuntimeError("could not draw an occluder")  # pragma: no cover


# ------------------------------------------------------------------------------------------- presets


@dataclasses.dataclass(frozen=True)
class Preset:
    """A named family of scenes: ``make(rng, width, height)`` returns render_scene keyword arguments."""

    name: str
    description: str
    size: tuple
    make: Callable


def random_sheet(rng, K, w, h, side_px, tilt, tag_id=None, pattern=None, kind=None, margin=None, inside=True):
    """A random tag on a sheet of paper for `render_scene`: a pose (`random_tag_pose` with sides in `side_px`
    (lo, hi) and tilt up to `tilt` degrees), a paper margin, ink and paper levels, and the tag's ID
    (random unless `tag_id`) or a `pattern` (a decoy of `kind`)."""
    R, t = random_tag_pose(K, w, h, side_px, tilt, rng, inside=inside)
    d = dict(R=R, t=t, side=1.0, margin=float(rng.uniform(0.12, 0.5) if margin is None else margin),
             black=float(rng.uniform(5, 50)), white=float(rng.uniform(190, 250)))
    if pattern is not None:
        d["pattern"] = pattern
        d["kind"] = kind
    else:
        d["id"] = int(rng.integers(0, 16)) if tag_id is None else tag_id
    return d


def _paper_box(K, d):
    H = tag_homography(K, d["R"], d["t"], d.get("side", 1.0))
    m = d.get("margin", 0.0)
    q = H @ np.array([[-m, 1 + m, 1 + m, -m], [-m, -m, 1 + m, 1 + m], [1, 1, 1, 1.0]])
    c = (q[:2] / q[2]).T
    return c.min(axis=0), c.max(axis=0)


def _disjoint(K, sheets, new) -> bool:
    a0, a1 = _paper_box(K, new)
    for s in sheets:
        b0, b1 = _paper_box(K, s)
        if np.all(a0 <= b1 + 4) and np.all(b0 <= a1 + 4):
            return False
    return True


def _place_many(rng, K, w, h, n, side_px, tilt, make_one, max_tries=300):
    out = []
    for _ in range(max_tries):
        if len(out) == n:
            break
        d = make_one(rng, K, w, h, side_px, tilt)
        if _disjoint(K, out, d):
            out.append(d)
    if len(out) < n:
        raise ValueError(f"could not place {n} non-overlapping sheets in a {w}x{h} image")
    return out


def _base(rng, w, h, tags, **kw):
    K = default_camera(w, h)
    out = dict(width=w, height=h, K=K, tags=tags, background=None, supersample=4,
               gaussian_blur=float(rng.uniform(0, 0.6)), noise_sigma=float(rng.uniform(0, 3)))
    out.update(kw)
    return out


def _p_standard(rng, w, h):
    K = default_camera(w, h)
    return _base(rng, w, h, [random_sheet(rng, K, w, h, (40, 400), 60)], lighting=(float(rng.uniform(0.8, 1.0)), 1.0))


def _hard(max_tilt_deg):
    """The hard set (14-40 px tags, blur, noise, JPEG) with tilt up to `max_tilt_deg`."""

    def make(rng, w, h):
        K = default_camera(w, h)
        return _base(
            rng, w, h, [random_sheet(rng, K, w, h, (14, 40), max_tilt_deg)], supersample=8,
            gaussian_blur=float(rng.uniform(0, 1.5)), noise_sigma=float(rng.uniform(0, 8)),
            jpeg_quality=int(rng.integers(60, 96)), lighting=(float(rng.uniform(0.7, 1.0)), 1.0),
        )

    return make


_p_hard = _hard(40)
_p_hard_tilted = _hard(60)


def _p_motion(rng, w, h):
    K = default_camera(w, h)
    return _base(rng, w, h, [random_sheet(rng, K, w, h, (40, 400), 60)], gaussian_blur=float(rng.uniform(0, 0.4)),
                 motion_blur=(float(rng.uniform(0, 9)), float(rng.uniform(0, 180))))


def _p_overexposed(rng, w, h):
    # Any ID, so the black ID cells that blur and clipping can erase are exercised.
    K = default_camera(w, h)
    sheet = random_sheet(rng, K, w, h, (30, 200), 60)
    return _base(rng, w, h, [sheet], gaussian_blur=float(rng.uniform(0, 1.0)),
                 motion_blur=(float(rng.uniform(0, 30)), float(rng.uniform(0, 180))),
                 exposure=float(rng.uniform(1.2, 3.0)))


def _p_overexposed_motion(rng, w, h):
    # Hand-held course footage: the paper clipped at white, a short shake. Unlike `overexposed`, every tag
    # here is one a person reads at once, so recall and corner accuracy are targets (issue 10).
    K = default_camera(w, h)
    sheet = random_sheet(rng, K, w, h, (75, 210), 60)
    return _base(rng, w, h, [sheet], gaussian_blur=float(rng.uniform(0, 0.6)), noise_sigma=float(rng.uniform(0, 2)),
                 motion_blur=(float(rng.uniform(0, 12)), float(rng.uniform(0, 180))),
                 exposure=float(rng.uniform(1.3, 1.6)))


def _p_lighting(rng, w, h):
    K = default_camera(w, h)
    return _base(rng, w, h, [random_sheet(rng, K, w, h, (40, 400), 60)], lighting=(float(rng.uniform(0.45, 0.6)), 1.0))


def _p_multi(rng, w, h):
    K = default_camera(w, h)
    ids = [int(v) for v in rng.choice(16, size=3, replace=False)]
    tags = _place_many(rng, K, w, h, 3, (40, 300), 60, random_sheet)
    for d, tag_id in zip(tags, ids):
        d["id"] = tag_id
    return _base(rng, w, h, tags, lighting=(float(rng.uniform(0.7, 1.0)), 1.0))


def _p_cut(rng, w, h):
    K = default_camera(w, h)
    return _base(rng, w, h, [random_sheet(rng, K, w, h, (60, 400), 60, inside=False)])


def _p_occluded(rng, w, h):
    # One occluder per tag over a corner or part of a side (paper held by a thumb, a coin on it).
    K = default_camera(w, h)
    sheet = random_sheet(rng, K, w, h, (50, 300), 55)
    sheet["occluder"] = random_occluder(rng)
    return _base(rng, w, h, [sheet], lighting=(float(rng.uniform(0.8, 1.0)), 1.0))


def _decoy_sheet(rng, K, w, h, side_px, tilt):
    kinds = list(DECOY_KINDS)
    try:
        import cv2  # noqa: F401
    except ImportError:
        kinds = [k for k in kinds if k not in ("apriltag", "aruco")]
    kind = str(rng.choice(kinds))
    margin = 0.0 if kind in ("text", "checker") and rng.random() < 0.5 else None
    return random_sheet(rng, K, w, h, side_px, tilt, pattern=decoy_pattern(kind, rng), kind=kind, margin=margin)


def _p_decoys(rng, w, h):
    K = default_camera(w, h)
    n = int(rng.integers(2, 6))
    decoys = _place_many(rng, K, w, h, n, (30, 300), 60, _decoy_sheet)
    return _base(rng, w, h, [], decoys=decoys, gaussian_blur=float(rng.uniform(0, 1.0)),
                 noise_sigma=float(rng.uniform(0, 5)), lighting=(float(rng.uniform(0.5, 1.0)), 1.0))


PRESETS = {
    p.name: p
    for p in [
        Preset("standard", "1 tag, 40-400 px, tilt <= 60 deg, light blur (sigma <= 0.6) and noise (sigma <= 3)",
               (1280, 720), _p_standard),
        Preset("hard", "1 tag, 14-40 px, tilt <= 40 deg, blur sigma <= 1.5, noise sigma <= 8, JPEG quality 60-95",
               (1280, 720), _p_hard),
        Preset("hard_tilted", "as hard, with tilt up to 60 deg (the standard set's tilt on the hard set's sizes)",
               (1280, 720), _p_hard_tilted),
        Preset("motion", "1 tag, 40-400 px, tilt <= 60 deg, linear motion blur up to 9 px in any direction",
               (1280, 720), _p_motion),
        Preset("lighting", "1 tag, 40-400 px, tilt <= 60 deg, gain from 0.45-0.6 to 1 across the sheet",
               (1280, 720), _p_lighting),
        Preset("overexposed", "1 tag, 30-200 px, tilt <= 60 deg, motion blur up to 30 px, then exposure "
               "1.2-3x clipped at white (a stress set: zero wrong IDs is the target, not recall)",
               (1280, 720), _p_overexposed),
        Preset("overexposed_motion", "1 tag, 75-210 px, tilt <= 60 deg, motion blur up to 12 px in any direction, "
               "then exposure 1.3-1.6x clipped at white, light noise (hand-held course footage; recall is a target)",
               (1280, 720), _p_overexposed_motion),
        Preset("multi", "3 tags with distinct IDs, 40-300 px, tilt <= 60 deg, non-overlapping sheets",
               (1920, 1080), _p_multi),
        Preset("cut", "1 tag, 60-400 px, tilt <= 60 deg, cut by the image border (centre inside, a corner outside)",
               (1280, 720), _p_cut),
        Preset("occluded", "1 tag, 50-300 px, tilt <= 55 deg, light blur and noise, one textured occluder (a disc "
               "or a thumb; skin, grey, bright or dark) over a corner (<= 1.5 cells deep) or up to a third of a side",
               (1280, 720), _p_occluded),
        Preset("decoys", "no course tag: 2-5 decoys (blank frames, invalid cells, checkers, text, "
               "AprilTag/ArUco) on photos full of markers and textures", (1280, 720), _p_decoys),
    ]
}


def _check_preset(preset: str) -> Preset:
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; expected one of {', '.join(PRESETS)}")
    return PRESETS[preset]


def _check_n(n) -> int:
    if not isinstance(n, numbers.Integral) or isinstance(n, bool) or n < 0:
        raise ValueError(f"n must be a non-negative integer, got {n!r}")
    return int(n)


MARKERS = ("course", "tag36h11", "aruco")


def make_dataset(preset: str, n: int, seed: int = 0, size=None, marker: str = "course") -> Iterator:
    """Yields ``n`` frames ``(image, truth)`` of the named preset; frame ``i`` depends only on
    ``(seed, i)`` and the preset (so any frame can be regenerated alone). ``size``: (width, height) to
    override the preset's image size. ``truth`` also holds ``preset``, ``seed``, ``index``, ``marker``.

    ``marker="tag36h11"`` or ``"aruco"`` renders exactly the same frames (poses, backgrounds, paper,
    lighting, degradations) with AprilTag 36h11 / ArUco 6x6 marker number ``id`` in place of each course
    tag — the same scenes for benchmarking peer detectors side by side (needs cv2)."""
    if marker not in MARKERS:
        raise ValueError(f"unknown marker {marker!r}; expected one of {', '.join(MARKERS)}")
    p = _check_preset(preset)
    n = _check_n(n)
    if not isinstance(seed, numbers.Integral) or seed < 0:
        raise ValueError(f"seed must be a non-negative integer, got {seed!r}")
    w, h = p.size if size is None else _check_size(size)
    for i in range(n):
        rng = np.random.default_rng([int(seed), i, zlib.crc32(preset.encode())])
        kw = p.make(rng, w, h)
        if marker != "course":
            make = tag36h11_pattern if marker == "tag36h11" else aruco_pattern
            kw["tags"] = [dict(d, pattern=make(d["id"])) for d in kw["tags"]]
        img, truth = render_scene(seed=rng, **kw)
        truth.update(preset=preset, seed=int(seed), index=i, marker=marker)
        yield img, truth


def _check_size(size):
    try:
        w, h = (int(v) for v in size)
    except (TypeError, ValueError):
        raise ValueError(f"size must be (width, height), got {size!r}") from None
    if not (64 <= w <= 8192 and 64 <= h <= 8192):
        raise ValueError(f"size must be 64..8192 pixels per side, got {w}x{h}")
    return w, h


class _VideoWriter:
    """H.264 mp4 through PyAV, BGR frames in."""

    def __init__(self, path, width, height, fps=30, crf=18):
        import av

        self.container = av.open(str(path), mode="w")
        self.stream = self.container.add_stream("libx264", rate=int(fps), options={"crf": str(crf), "preset": "fast"})
        self.stream.width, self.stream.height = width - width % 2, height - height % 2
        self.stream.pix_fmt = "yuv420p"

    def write(self, bgr: np.ndarray):
        import av

        h, w = self.stream.height, self.stream.width
        frame = av.VideoFrame.from_ndarray(np.ascontiguousarray(bgr[:h, :w]), format="bgr24")
        for pkt in self.stream.encode(frame):
            self.container.mux(pkt)

    def close(self):
        for pkt in self.stream.encode():
            self.container.mux(pkt)
        self.container.close()


def _write_image(path: pathlib.Path, bgr: np.ndarray):
    from PIL import Image

    im = Image.fromarray(np.ascontiguousarray(bgr[:, :, ::-1]))
    if path.suffix.lower() in (".jpg", ".jpeg"):
        im.save(path, quality=95)
    else:
        im.save(path, compress_level=1)


def _frames_for(preset, n, seed, size, fps):
    if preset == "handheld":
        w, h = (1280, 720) if size is None else _check_size(size)
        return handheld_sequence(n, w, h, fps=fps, seed=seed)
    return make_dataset(preset, n, seed, size)


def write_dataset(out_dir, preset: str, n: int, seed: int = 0, video: bool = False, *, size=None,
                  image_format: str = "png", fps: int = 30) -> pathlib.Path:
    """Writes ``n`` frames of ``preset`` (or ``"handheld"``: :func:`handheld_sequence`) to ``out_dir``.

    Images: ``000000.png`` ... (``image_format="jpg"`` for JPEG at quality 95; the preset's own JPEG
    degradation is already in the pixels) and ``truth.json`` = {preset, seed, n, width, height, K,
    frames: [{file, tags, decoys, ...}]}. ``video=True``: ``video.mp4`` (H.264 through PyAV, ``fps``)
    and ``truth.jsonl``, one JSON object per frame with ``frame`` (its index), written as it goes.
    Returns the path of the truth file."""
    if preset != "handheld":
        _check_preset(preset)
    n = _check_n(n)
    if image_format not in ("png", "jpg"):
        raise ValueError(f"image_format must be 'png' or 'jpg', got {image_format!r}")
    out = pathlib.Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if video:
        writer, tpath = None, out / "truth.jsonl"
        with open(tpath, "w") as tf:
            try:
                for i, (img, truth) in enumerate(_frames_for(preset, n, seed, size, fps)):
                    if writer is None:
                        writer = _VideoWriter(out / "video.mp4", img.shape[1], img.shape[0], fps)
                    writer.write(img)
                    rec = truth_to_json(truth)
                    rec["frame"] = i
                    tf.write(json.dumps(rec) + "\n")
                    tf.flush()
            finally:
                if writer is not None:
                    writer.close()
        return tpath
    frames, meta = [], None
    for i, (img, truth) in enumerate(_frames_for(preset, n, seed, size, fps)):
        name = f"{i:06d}.{image_format}"
        _write_image(out / name, img)
        rec = truth_to_json(truth)
        if meta is None:
            meta = dict(preset=preset, seed=int(seed), n=n, width=rec["width"], height=rec["height"], K=rec["K"])
        rec["file"] = name
        frames.append(rec)
    tpath = out / "truth.json"
    with open(tpath, "w") as f:
        json.dump(dict(meta or dict(preset=preset, seed=int(seed), n=0), frames=frames), f)
    return tpath


# ------------------------------------------------------------------------------- hand-held sequences


def _smooth(rng, n, fps, amp, freqs):
    """A smooth random signal: a sum of sinusoids with random phases, frequencies in ``freqs`` Hz."""
    t = np.arange(n) / fps
    out = np.zeros(n)
    for f in freqs:
        out += np.sin(2 * math.pi * f * rng.uniform(0.7, 1.3) * t + rng.uniform(0, 2 * math.pi))
    return amp * out / max(len(freqs), 1) ** 0.5


def camera_path(n_frames: int, fps: float = 30.0, seed: int = 0, *, distance=(3.5, 6.0), max_view_deg: float = 40.0,
                roll_span_deg: float = 120.0, shake: float = 1.0):
    """Poses (R, t) of a tag of side 1 seen by a hand-held camera, one per frame: the camera drifts
    around the tag at ``distance`` tag sides (slow sinusoids), views it up to ``max_view_deg`` off its
    normal, rolls through ``roll_span_deg`` over the clip, and shakes (small 2-5 Hz tremor scaled by
    ``shake``). World frame = the tag's handout frame; the camera stays on the tag's front (z < 0)."""
    if not isinstance(n_frames, numbers.Integral) or n_frames < 1:
        raise ValueError(f"n_frames must be a positive integer, got {n_frames!r}")
    if not (fps > 0):
        raise ValueError(f"fps must be positive, got {fps!r}")
    d0, d1 = (float(v) for v in distance)
    if not 0.5 <= d0 <= d1:
        raise ValueError(f"distance must be 0.5 <= near <= far tag sides, got {distance!r}")
    if not 0 <= max_view_deg < 80:
        raise ValueError(f"max_view_deg must be in [0, 80), got {max_view_deg!r}")
    rng = np.random.default_rng(seed)
    n = int(n_frames)
    tt = np.arange(n) / fps
    dur = max(tt[-1], 1e-9)
    centre = np.array([0.5, 0.5, 0.0])
    rho = (d0 + d1) / 2 + (d1 - d0) / 2 * np.clip(_smooth(rng, n, fps, 1.2, [0.11, 0.23]), -1, 1)
    theta = np.radians(max_view_deg) * (0.55 + 0.45 * np.clip(_smooth(rng, n, fps, 1.2, [0.07, 0.19]), -1, 1))
    phi = rng.uniform(0, 2 * math.pi) + 2 * math.pi * 0.12 * tt + _smooth(rng, n, fps, 0.4, [0.05])
    roll = np.radians(rng.uniform(-30, 30) + roll_span_deg * (tt / dur - 0.5) + shake * _smooth(rng, n, fps, 1.5, [2.3, 3.7]))
    look = np.stack([_smooth(rng, n, fps, 0.15, [0.13, 0.29]) + shake * _smooth(rng, n, fps, 0.01, [2.9, 4.1])
                     for _ in range(2)], axis=1)
    poses = []
    for i in range(n):
        st, ct = math.sin(theta[i]), math.cos(theta[i])
        C = centre + rho[i] * np.array([st * math.cos(phi[i]), st * math.sin(phi[i]), -ct])
        target = centre + np.array([look[i, 0], look[i, 1], 0.0])
        z = target - C
        z /= np.linalg.norm(z)
        ref = np.array([-math.sin(roll[i]), math.cos(roll[i]), 0.0])  # world +y rotated by the roll
        y = ref - (ref @ z) * z
        y /= np.linalg.norm(y)
        x = np.cross(y, z)
        R = np.stack([x, y, z])
        poses.append((R, -R @ C))
    return poses


@functools.lru_cache(maxsize=4)
def _floor_texture(seed: int, size: int = 1024) -> np.ndarray:
    """A gray diamond-plate-like floor: value noise plus a raised diamond pattern."""
    rng = np.random.default_rng([seed, 77])
    base = _value_noise(rng, size, size, octaves=6, base=6)
    yy, xx = np.mgrid[0:size, 0:size].astype(np.float32)
    p = size / 48.0
    a = np.abs(((xx + yy) / p) % 2 - 1)
    b = np.abs(((xx - yy) / p) % 2 - 1)
    bumps = ((a < 0.18) & ((b // 0.5) % 2 == 0)) | ((b < 0.18) & ((a // 0.5) % 2 == 1))
    tex = 0.55 * base + 60 + 45 * bumps
    return np.clip(tex, 0, 255).astype(np.uint8)


def handheld_sequence(n_frames: int = 120, width: int = 1280, height: int = 720, *, fps: float = 30.0, seed: int = 0,
                      tag_id: int = 15, K=None, noise_sigma: float = 2.0, blur_sigma: float = 0.5,
                      exposure: float = 0.5, floor_extent: float = 6.0, margin: float = 0.5, **path_kw):
    """Yields ``(frame, truth)`` for a hand-held camera moving over tag ``tag_id`` printed on paper
    (``margin`` tag sides) lying on a textured floor (``floor_extent`` tag sides around it): the camera
    follows :func:`camera_path`; each frame gets motion blur along the tag centre's image motion during
    the ``exposure`` (fraction of a frame), Gaussian blur and noise. ``truth`` is render_scene's plus
    ``frame`` and ``time``."""
    K = default_camera(width, height) if K is None else _check_K(K)
    poses = camera_path(n_frames, fps, seed, **path_kw)
    floor = _floor_texture(int(seed))
    rng = np.random.default_rng([int(seed), 1])
    centre = np.array([0.5, 0.5, 0.0])

    def proj(R, t):
        p = K @ (R @ centre + t)
        return p[:2] / p[2]

    lo, hi = -floor_extent, 1 + floor_extent
    S = np.array([[hi - lo, 0, lo], [0, hi - lo, lo], [0, 0, 1.0]])  # floor square → tag units
    for i, (R, t) in enumerate(poses):
        img = np.full((height, width, 3), 90, np.uint8)
        Hf = tag_homography(K, R, t, 1.0) @ S
        try:  # bilinear floor (fast) when the whole floor square is in front of the camera
            _render.overlay(img, Hf, floor, inplace=True)
        except ValueError:  # DegenerateError: part of it is behind; the supersampled path clips per sample
            _render.render_pattern(img, Hf, floor, supersample=2, inplace=True)
        a, b = proj(*poses[max(i - 1, 0)]), proj(*poses[min(i + 1, len(poses) - 1)])
        v = (b - a) / (2 if 0 < i < len(poses) - 1 else 1)
        length = float(min(np.linalg.norm(v) * exposure, 40.0))
        angle = math.degrees(math.atan2(v[1], v[0]))
        gain = _sheet_gain((0.85, 1.0), margin, rng)
        frame, truth = render_scene(
            width, height, K, [dict(id=tag_id, R=R, t=t, margin=margin, black=25, white=230, gain=gain)],
            background=img, supersample=4, gaussian_blur=blur_sigma, motion_blur=(length, angle),
            noise_sigma=noise_sigma, seed=rng,
        )
        truth.update(frame=i, time=i / fps)
        yield frame, truth


def handheld_clip(n_frames: int = 300, width: int = 1920, height: int = 1080, *, fps: float = 30.0, seed: int = 0,
                  tags: int = 1, K=None, subframes: int = 3, shutter: float = 0.5, over_exposure=(1.3, 1.6),
                  noise_sigma: float = 2.0, distance=(8.0, 28.0), max_view_deg: float = 55.0, shake: float = 1.5,
                  max_substep: float = 1.0):
    """Yields ``(frame, truth)`` of a hard hand-held clip like real course footage (issue 7's test clips):
    a camera with smooth drift and a 2-5 Hz tremor (``shake``) over one or two course tags (IDs 15 and
    7, 2.6 tag sides apart) printed on paper on a textured floor; tags of about 50-210 px at 1080p
    (``distance`` in tag sides, views up to ``max_view_deg`` off the normal); **motion blur from the real
    motion by temporal supersampling**: each frame is the mean of renders at poses spread evenly over the
    ``shutter`` (fraction of the frame interval), at least ``subframes`` of them and as many more as keep
    every tag corner's step between two renders within ``max_substep`` px (at most 17 at the default shutter), each smeared
    over its share of the motion, so that every tag's streak is continuous (with a fixed number of
    renders, a tag whose corners move faster than the one the smear follows showed as separate copies
    of its edges: a staircase no real exposure makes); the
    paper **over-exposed** by a gain drifting through ``over_exposure`` (clipped at 255, after the blur,
    as a sensor does); Gaussian noise. Encode it (e.g. ``tagsight.video.open_sink``) for H.264 artefacts.

    ``truth`` is render_scene's for the pose at the middle of the exposure, plus ``frame``, ``time``,
    ``exposure_gain`` and ``renders`` (how many were averaged); a tag is in view when ``inside`` (all four
    corners in the frame)."""
    if tags not in (1, 2):
        raise ValueError(f"tags must be 1 or 2, got {tags!r}")
    if not isinstance(subframes, numbers.Integral) or not 1 <= subframes <= 16:
        raise ValueError(f"subframes must be an integer 1..16, got {subframes!r}")
    if not 0 < shutter <= 1:
        raise ValueError(f"shutter must be in (0, 1], got {shutter!r}")
    lo, hi = (float(v) for v in over_exposure)
    if not 0.1 <= lo <= hi <= 16:
        raise ValueError(f"over_exposure must be (low, high) gains with 0.1 <= low <= high <= 16, got {over_exposure!r}")
    if not max_substep > 0:
        raise ValueError(f"max_substep must be positive px, got {max_substep!r}")
    K = default_camera(width, height) if K is None else _check_K(K)
    # The path is sampled densely: the shutter spans `span` + 1 samples (an odd number, so that one render
    # sits at its middle, where the truth is), and each frame's renders are spread evenly over them.
    span = 2 * max(int(round(16 * shutter)), (subframes + 1) // 2, 1)  # 16 at the default shutter 0.5: 17 renders at most
    m = max(int(math.ceil(span / shutter)), span + 1)  # path samples per frame interval
    poses = camera_path(n_frames * m, fps * m, seed, distance=distance, max_view_deg=max_view_deg, shake=shake)
    floor = (_floor_texture(int(seed)) * 0.45).astype(np.uint8)  # a dark floor, as in the course videos
    rng = np.random.default_rng([int(seed), 2])
    gains = lo + (hi - lo) * 0.5 * (1 + np.clip(_smooth(rng, n_frames, fps, 1.0, [0.07, 0.17]), -1, 1))
    extent = 20.0
    S = np.array([[2 * extent + 1, 0, -extent], [0, 2 * extent + 1, -extent], [0, 0, 1.0]])  # floor square → tag units
    offsets = [np.zeros(3)] if tags == 1 else [np.zeros(3), np.array([2.6, 0.4, 0.0])]
    ids = [15, 7][:tags]
    centre = np.array([0.5, 0.5, 0.0])

    def proj(R, t):
        p = K @ (R @ centre + t)
        return p[:2] / p[2]

    square = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)

    def tag_corners(k):
        R, t = poses[k]
        p = (K @ (R @ (square[None] + np.array(offsets)[:, None]).reshape(-1, 3).T + t[:, None])).T
        return p[:, :2] / p[:, 2:]

    sheet_gain = [_sheet_gain((0.9, 1.0), 0.6, rng) for _ in ids]
    for i in range(n_frames):
        acc = np.zeros((height, width, 3), np.float64)
        truth = None
        # How far any tag corner travels over the shutter (at most: its largest step on the path times the
        # number of steps): as many renders as keep each step within max_substep (odd, so the middle one
        # is the truth's), `gap` path samples apart, centred on the shutter's middle.
        pts = [tag_corners(i * m + j) for j in range(0, span + 1, 2)]
        travel = max(float(np.linalg.norm(b - a, axis=1).max()) for a, b in zip(pts, pts[1:])) * (len(pts) - 1)
        n_sub = min(max(subframes, int(math.ceil(travel / max_substep)) + 1), span + 1)
        n_sub += 1 - n_sub % 2
        gap = span / max(n_sub - 1, 1)
        at = [i * m + int(round(span / 2 + (j - n_sub // 2) * gap)) for j in range(n_sub)]
        for j, k in enumerate(at):
            R, t = poses[k]
            img = np.full((height, width, 3), 40, np.uint8)
            try:
                _render.overlay(img, tag_homography(K, R, t, 1.0) @ S, floor, inplace=True)
            except ValueError:
                _render.render_pattern(img, tag_homography(K, R, t, 1.0) @ S, floor, supersample=2, inplace=True)
            # Each sub-render smeared over its share of the motion, so the sum is a continuous streak.
            a, b = proj(*poses[max(k - 1, 0)]), proj(*poses[min(k + 1, len(poses) - 1)])
            v = (b - a) / 2 * gap
            length = float(min(np.linalg.norm(v), 40.0))
            angle = math.degrees(math.atan2(v[1], v[0]))
            specs = [dict(id=tid, R=R, t=t + R @ off, margin=0.6, black=25, white=225, gain=g)
                     for tid, off, g in zip(ids, offsets, sheet_gain)]
            frame, tr = render_scene(width, height, K, specs, background=img, supersample=2,
                                     motion_blur=(length, angle) if length >= 1 else None, seed=rng)
            acc += frame
            if j == n_sub // 2:
                truth = tr
        out = acc / n_sub * gains[i] + rng.normal(0, noise_sigma, acc.shape)
        frame = np.clip(np.rint(out), 0, 255).astype(np.uint8)
        truth.update(frame=i, time=i / fps, exposure_gain=float(gains[i]), renders=n_sub)
        yield frame, truth


def make_template_image(size: int = 512) -> np.ndarray:
    """A colourful square template with an unmistakable "up": a diagonal gradient, concentric rings, a
    big arrow pointing to the top edge, "TOP" along the top and "tagsight" along the bottom; BGR uint8
    (size, size, 3)."""
    from PIL import Image, ImageDraw, ImageFont

    if not isinstance(size, numbers.Integral) or not 32 <= size <= 8192:
        raise ValueError(f"template size must be an integer 32..8192, got {size!r}")
    s = int(size)
    yy, xx = np.mgrid[0:s, 0:s].astype(np.float32) / s
    rgb = np.stack([255 * (0.9 - 0.6 * yy), 255 * (0.3 + 0.5 * xx * (1 - yy)), 255 * (0.4 + 0.6 * yy)], axis=2)
    r = np.hypot(xx - 0.5, yy - 0.55)
    rings = (np.sin(r * 40) > 0.6)[:, :, None]
    rgb = np.where(rings, rgb * 0.8 + 40, rgb)
    im = Image.fromarray(np.clip(rgb, 0, 255).astype(np.uint8))
    dr = ImageDraw.Draw(im)

    def font(px):
        try:
            return ImageFont.load_default(size=px)
        except TypeError:  # Pillow < 10.1
            return ImageFont.load_default()

    w = s / 512.0
    arrow = [(256, 92), (396, 256), (310, 256), (310, 420), (202, 420), (202, 256), (116, 256)]
    dr.polygon([(x * w, y * w) for x, y in arrow], fill=(255, 255, 255), outline=(20, 20, 60), width=max(1, int(6 * w)))
    dr.rectangle([0, 0, s - 1, s - 1], outline=(255, 255, 255), width=max(2, int(10 * w)))
    for text, y, px in (("TOP", 14, 54), ("tagsight", 440, 50)):
        f = font(max(8, int(px * w)))
        box = dr.textbbox((0, 0), text, font=f)
        dr.text(((s - (box[2] - box[0])) / 2 - box[0], y * w), text, fill=(20, 20, 60), font=f)
    return np.ascontiguousarray(np.asarray(im)[:, :, ::-1])


# ----------------------------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> None:
    import argparse

    p = subparsers.add_parser(
        "synth", help="render synthetic tag images or video with exact ground truth",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Render a synthetic data set with exact ground truth (corners, ID, R, t) as JSON.\n\npresets:\n"
        + "\n".join(f"  {k:<9} {v.description} ({v.size[0]}x{v.size[1]})" for k, v in PRESETS.items())
        + "\n  handheld  a hand-held camera moving over tag 15 on a textured floor (1280x720; use --video)",
    )
    from .cli import number

    p.add_argument("-o", "--output", required=True, help="output folder")
    p.add_argument("--preset", default="standard", help="preset name (default: standard)")
    p.add_argument("-n", type=number(1, 1_000_000, integer=True), default=100, help="number of frames (default: 100)")
    p.add_argument("--seed", type=number(0, 2**63 - 1, integer=True), default=0, help="random seed (default: 0)")
    p.add_argument("--video", action="store_true", help="write video.mp4 (H.264) + truth.jsonl instead of images")
    p.add_argument("--size", help="image size WxH (default: the preset's)")
    p.add_argument("--format", default="png", choices=["png", "jpg"], help="image file format (default: png)")
    p.add_argument("--fps", type=number(1, 240, integer=True), default=30, help="frame rate of --video (default: 30)")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from .cli import EXIT_FAILURE, CliError
    from .files import WriteError, check_output, describe_error

    names = list(PRESETS) + ["handheld"]
    if args.preset not in names:
        raise CliError(f"unknown preset {args.preset!r}; choose one of {', '.join(names)}")
    size = None
    if args.size:
        try:
            w, h = (int(v) for v in args.size.lower().split("x"))
            size = _check_size((w, h))
        except ValueError:
            raise CliError(f"--size must be WxH with 64..8192 pixels per side, got {args.size!r}") from None
    out = pathlib.Path(args.output)
    try:
        check_output(out, "output folder", folder=True)
    except ValueError as e:
        raise CliError(str(e)) from None
    try:
        path = write_dataset(out, args.preset, args.n, args.seed, video=args.video, size=size,
                             image_format=args.format, fps=args.fps)
    except WriteError as e:
        raise CliError(describe_error(e), code=EXIT_FAILURE) from None
    except OSError as e:
        raise CliError(f"{out}: cannot write the data set ({describe_error(e)})", code=EXIT_FAILURE) from None
    except ValueError as e:
        raise CliError(str(e)) from None
    print(f"wrote {args.n} frame(s) of '{args.preset}' to {out}/ (ground truth: {path})")
    return 0
