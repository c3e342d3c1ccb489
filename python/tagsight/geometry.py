"""Geometry of the handout: homography (DLT + Levenberg–Marquardt), camera pose from a planar tag,
projection P = K[R|t], lens distortion (OpenCV's k1, k2, p1, p2, k3) and Rodrigues vectors.

The work is done in the Rust core (``tagsight._core``); this module checks and converts arguments and
builds `Pose` objects.

Frames: world = the handout's (origin at the tag's top-left corner, x towards its top-right corner, y
towards its bottom-left corner, z into the tag); camera: x right, y down, z forward; ``Xc = R Xw + t``.
Pixels: origin at the centre of the top-left pixel (OpenCV's convention).
"""

from __future__ import annotations

import json
import math
import os
import re
from dataclasses import dataclass, field
from typing import Optional

import numpy as np

from . import _core
from ._core import DegenerateError

__all__ = [
    "Pose",
    "homography",
    "homographies",
    "dlt_matrix",
    "hartley_normalize",
    "pose_from_homography",
    "estimate_pose",
    "project",
    "projection_matrix",
    "undistort_points",
    "rodrigues",
    "rvec_from_matrix",
    "tag_object_points",
    "camera_matrix",
    "default_camera",
    "load_camera",
    "parse_camera",
    "rotation_angle",
    "square_homography",
    "apply_homography",
    "refine_pose",
]


# --------------------------------------------------------------------------------------------------
# argument helpers


def _shape(a: np.ndarray) -> str:
    return "(" + ", ".join(str(d) for d in a.shape) + ("," if a.ndim == 1 else "") + ")"


def _array(x, name: str) -> np.ndarray:
    """x as a float64 array; DegenerateError if it is not numeric."""
    try:
        a = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as e:
        raise DegenerateError(f"{name} must be an array of numbers ({e})") from None
    return a


def _points(x, name: str, cols: int = 2) -> np.ndarray:
    a = _array(x, name)
    if a.ndim != 2 or a.shape[1] != cols:
        raise DegenerateError(f"{name} must have shape (N, {cols}), got {_shape(a)}")
    return a


def _mat3(x, name: str) -> np.ndarray:
    a = _array(x, name)
    if a.shape != (3, 3):
        raise DegenerateError(f"{name} must have shape (3, 3), got {_shape(a)}")
    return a


def _vec3(x, name: str) -> np.ndarray:
    a = _array(x, name)
    if a.size == 3 and a.ndim <= 2:
        a = a.reshape(3)
    if a.shape != (3,):
        raise DegenerateError(f"{name} must have 3 elements, got shape {_shape(a)}")
    return a


def _as_f64(x, shape: tuple, name: str) -> np.ndarray:
    """A private float64 copy of x with the given shape (fast path for arrays that already fit)."""
    if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == shape:
        return x.copy()
    a = _mat3(x, name) if shape == (3, 3) else _vec3(x, name)
    return a.copy()


def _rotation(R, name: str = "R") -> np.ndarray:
    """R as a 3x3 matrix; a 3-vector is taken as a Rodrigues vector."""
    a = _array(R, name)
    if a.size == 3 and a.ndim <= 2 and a.shape != (3, 3):
        return _core.rodrigues(a.reshape(3))
    return _mat3(a, name)


def _dist(dist) -> Optional[list]:
    """OpenCV distortion coefficients → [k1, k2, p1, p2, k3] or None (None / all zero); validated in Rust
    (the one check: 4 or 5 coefficients, or more with zeros past the fifth; finite). Every message starts
    with "dist"."""
    if dist is None:
        return None
    a = _array(dist, "dist").reshape(-1)
    d = _core.check_distortion([float(v) for v in a])
    return None if d is None else list(d)


# --------------------------------------------------------------------------------------------------
# Pose


@dataclass(frozen=True, eq=False)
class Pose:
    """A camera pose with respect to the tag: ``Xc = R Xw + t`` (handout frame, units of the tag side).

    Attributes:
        R: (3, 3) rotation, world → camera.
        t: (3,) translation: the world origin (the tag's top-left corner) in camera coordinates.
        rvec: (3,) Rodrigues vector of R (as ``cv2.Rodrigues``).
        P: (3, 4) projection matrix K [R | t], or None when K is unknown.
        K: (3, 3) intrinsics or None.
        reprojection_error: RMS pixel error sqrt(mean ‖observed − projected‖²) when computed from
            points, else None.
        alternative: the other solution of the planar pose ambiguity (a Pose, with its own error), or None.
        log_likelihood_ratio: when the corners' noise is known (detections carry it: ``corner_sigma``),
            how much better the best solution explains the corners than the alternative,
            Σ (‖r_alt‖² − ‖r_best‖²) / (2σ²) over the corners; else None.
        ambiguous: True when that ratio is below ``tagsight.AMBIGUITY_LLR`` (10: the corners, at their
            measured noise, do not rule the alternative out at odds of e^10): the two poses are hard to
            tell apart (small, far or noisy tags); a video prior settles it over time.
    """

    R: np.ndarray
    t: np.ndarray
    K: Optional[np.ndarray] = None
    reprojection_error: Optional[float] = None
    alternative: Optional["Pose"] = None
    log_likelihood_ratio: Optional[float] = None
    rvec: np.ndarray = field(init=False, repr=False)
    P: Optional[np.ndarray] = field(init=False, repr=False)

    def __post_init__(self):
        R = _as_f64(self.R, (3, 3), "R")
        t = _as_f64(self.t, (3,), "t")
        if not math.isfinite(float(R.sum()) + float(t.sum())) and not (np.isfinite(R).all() and np.isfinite(t).all()):
            raise DegenerateError("pose R and t must be finite")
        K = None if self.K is None else _as_f64(self.K, (3, 3), "K")
        rvec = _core.rvec_from_matrix(R)
        P = None if K is None else _core.projection_matrix(K, R, t)
        for a in (R, t, K, rvec, P):
            if a is not None:
                a.flags.writeable = False
        err = self.reprojection_error
        if err is not None:
            err = float(err)
        if self.alternative is not None and not isinstance(self.alternative, Pose):
            raise TypeError("alternative must be a Pose or None")
        object.__setattr__(self, "R", R)
        object.__setattr__(self, "t", t)
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "rvec", rvec)
        object.__setattr__(self, "P", P)
        object.__setattr__(self, "reprojection_error", err)

    @classmethod
    def _from_core(cls, raw, K, alternative=None, llr=None) -> "Pose":
        """Builds a Pose from the core's checked (R, t, err, rvec, P) without re-validating."""
        self = object.__new__(cls)
        R, t, err, rvec, P = raw
        for a in (R, t, rvec, P):
            a.flags.writeable = False
        for name, v in (("R", R), ("t", t), ("K", K), ("reprojection_error", err), ("alternative", alternative),
                        ("log_likelihood_ratio", llr), ("rvec", rvec), ("P", P)):
            object.__setattr__(self, name, v)
        return self

    @classmethod
    def _from_core_estimate(cls, estimate, K) -> "Pose":
        """The Pose of the core's (best, alternative | None, llr | None), the alternative attached."""
        best, alt, llr = estimate
        return cls._from_core(best, K, None if alt is None else cls._from_core(alt, K), llr)

    @property
    def ambiguous(self) -> bool:
        """The corners' noise explains the difference between this pose and its alternative (see the class
        doc); False when unknown (no ``corner_sigma``)."""
        return self.log_likelihood_ratio is not None and self.log_likelihood_ratio < _core.AMBIGUITY_LLR

    @property
    def camera_center(self) -> np.ndarray:
        """The camera's position in the world (tag) frame: −Rᵀ t."""
        return -self.R.T @ self.t

    def project(self, points3d, dist=None) -> np.ndarray:
        """Projects world points (N, 3) with this pose and its K (see `project`)."""
        if self.K is None:
            raise ValueError("this Pose has no camera matrix K; use tagsight.project(points, K, R, t)")
        return project(points3d, self.K, self.R, self.t, dist)

    def to_dict(self) -> dict:
        """A JSON-friendly dict: {"R": 3x3 list, "t": list, "rvec": list, "reprojection_error": float|None},
        plus "ambiguous" and "log_likelihood_ratio" when known and "alternative" (R, t, reprojection_error)."""
        d = {
            "R": self.R.tolist(),
            "t": self.t.tolist(),
            "rvec": self.rvec.tolist(),
            "reprojection_error": self.reprojection_error,
        }
        if self.log_likelihood_ratio is not None:
            d["ambiguous"] = self.ambiguous
            d["log_likelihood_ratio"] = round(float(self.log_likelihood_ratio), 3)
        if self.alternative is not None:
            a = self.alternative
            d["alternative"] = {"R": a.R.tolist(), "t": a.t.tolist(), "reprojection_error": a.reprojection_error}
        return d

    def __repr__(self) -> str:
        err = "None" if self.reprojection_error is None else f"{self.reprojection_error:.4g}"
        alt = "" if self.alternative is None else f", alternative=<Pose err={self.alternative.reprojection_error}>"
        return (
            f"Pose(rvec={np.array2string(self.rvec, precision=5)}, t={np.array2string(self.t, precision=5)}, "
            f"reprojection_error={err}{alt})"
        )


# --------------------------------------------------------------------------------------------------
# homography


def homography(src, dst, normalize: bool = True, refine: bool = True) -> np.ndarray:
    """The homography H (3, 3) float64 with H[2,2] = 1 mapping ``src`` to ``dst`` (H [x, y, 1]ᵀ ∝ [u, v, 1]ᵀ).

    Args:
        src, dst: (N, 2) array-likes of corresponding points, N >= 4, any float dtype.
        normalize: Hartley-normalise both point sets (default). False is the handout literally: the
            DLT on raw coordinates (badly conditioned in pixel units).
        refine: for N > 4, Levenberg–Marquardt on the reprojection error Σ‖dst − H(src)‖² from the DLT
            start (never worse than ``cv2.findHomography(src, dst, 0)``). 4 points give the exact solution.
    Raises:
        DegenerateError: fewer than 4 points, mismatched or wrong shapes, non-finite values, coincident
            points, 3 of 4 collinear or all collinear points.
    If h33 ≈ 0 (src's origin maps to infinity) H is scaled to unit norm instead of H[2,2] = 1.
    """
    s = _points(src, "src")
    d = _points(dst, "dst")
    if s.shape[0] != d.shape[0]:
        raise DegenerateError(f"src has {s.shape[0]} points but dst has {d.shape[0]}")
    return _core.homography(s, d, bool(normalize), bool(refine))


def homographies(src, dst, normalize: bool = True, refine: bool = True, on_error: str = "raise",
                 threads: int = 0) -> np.ndarray:
    """Many homographies at once, in parallel in Rust with the GIL released: (B, N, 2) → (B, 3, 3).

    float32 input is accepted as is (computation in float64). ``on_error="raise"`` raises
    DegenerateError naming the first degenerate item; ``"nan"`` fills its H with NaN instead.
    ``threads``: 0 (default) uses all cores (rayon's pool, sized by ``RAYON_NUM_THREADS`` if set);
    n > 0 runs on a pool of n threads, started on first use and kept.
    """
    if isinstance(threads, bool) or not isinstance(threads, (int, np.integer)) or threads < 0:
        raise ValueError(f"threads must be an integer >= 0, not {threads!r}")
    if on_error not in ("raise", "nan"):
        raise ValueError(f"on_error must be 'raise' or 'nan', not {on_error!r}")

    def arr(x, name):
        a = np.asarray(x)
        if a.dtype not in (np.float32, np.float64):
            a = _array(a, name)
        if a.ndim != 3 or a.shape[2] != 2:
            raise DegenerateError(f"{name} must have shape (B, N, 2), got {_shape(a)}")
        return a

    s = arr(src, "src")
    d = arr(dst, "dst")
    if s.shape != d.shape:
        raise DegenerateError(f"src and dst shapes differ: {_shape(s)} vs {_shape(d)}")
    if s.dtype != d.dtype:
        s, d = s.astype(np.float64), d.astype(np.float64)
    return _core.homographies(s, d, bool(normalize), bool(refine), None, on_error == "nan", min(int(threads), 1 << 32))


# --------------------------------------------------------------------------------------------------
# rotations, projection


def rodrigues(rvec) -> np.ndarray:
    """Rotation matrix (3, 3) of a Rodrigues vector (axis · angle), as ``cv2.Rodrigues``."""
    return _core.rodrigues(_vec3(rvec, "rvec"))


def rvec_from_matrix(R) -> np.ndarray:
    """Rodrigues vector (3,) of a rotation matrix, as ``cv2.Rodrigues`` (angle in [0, π])."""
    return _core.rvec_from_matrix(_mat3(R, "R"))


def tag_object_points(side: float = 1.0) -> np.ndarray:
    """The tag's corners TL, TR, BR, BL in the handout's world frame, (4, 3) with z = 0."""
    s = float(side)
    return np.array([[0, 0, 0], [s, 0, 0], [s, s, 0], [0, s, 0]], dtype=np.float64)


def project(points3d, K, R, t, dist=None) -> np.ndarray:
    """Projects world points into pixels: K · distort((R X + t) / z) (handout eq. 10–12 with OpenCV's
    distortion model). points3d: (N, 3) → (N, 2), or (3,) → (2,). R may be a Rodrigues vector (3,).
    Points at or behind the camera plane (z <= 0) project to NaN."""
    p = _array(points3d, "points3d")
    single = p.shape == (3,)
    if single:
        p = p[None, :]
    if p.ndim != 2 or p.shape[1] != 3:
        raise DegenerateError(f"points3d must have shape (N, 3), got {_shape(p)}")
    out = _core.project(p, _k_array(K), _rotation(R), _vec3(t, "t"), _dist(dist))
    return out[0] if single else out


def projection_matrix(K, R, t) -> np.ndarray:
    """P = K [R | t], (3, 4). R may be a Rodrigues vector (3,)."""
    return _core.projection_matrix(_k_array(K), _rotation(R), _vec3(t, "t"))


def undistort_points(points, K, dist) -> np.ndarray:
    """Observed (distorted) pixels (N, 2) → ideal pixels of the undistorted camera with the same K."""
    return _core.undistort_points(_points(points, "points"), _k_array(K), _dist(dist))


# --------------------------------------------------------------------------------------------------
# pose


def pose_from_homography(H, K, method: str = "fixed") -> Pose:
    """The camera pose from the homography H of the tag plane (tag (x, y) → pixels) and intrinsics K.

    ``method="fixed"`` (default): B = ±λ K⁻¹H with λ as the handout's eq. 16, the sign putting the
    tag in front of the camera (t_z > 0), and [r1 r2 r1×r2] projected onto the nearest rotation.
    ``method="handout"``: the handout literally (det(B) sign rule, r3 = r1×r2, no orthogonalisation; R
    is then only approximately a rotation).
    """
    if method not in ("fixed", "handout"):
        raise ValueError(f"method must be 'fixed' or 'handout', not {method!r}")
    Km = camera_matrix(K)
    R, t = _core.pose_from_homography(_mat3(H, "H"), Km, method == "handout")
    return Pose(R, t, K=Km)


def positive_size(v, name: str = "side") -> float:
    """``v`` as a float when it is a finite number > 0 (a tag's side, in any unit), else DegenerateError
    (a ValueError) naming ``name``. The one check of tag sizes in the package."""
    ok = not isinstance(v, bool) and isinstance(v, (int, float, np.integer, np.floating))
    if not (ok and math.isfinite(v) and v > 0):
        raise DegenerateError(f"{name} must be a positive number, not {v!r}")
    return float(v)


def _object_points(img: np.ndarray, side, object_points) -> np.ndarray:
    """The (N, 2) planar object points for image points `img`: the tag's corners of side `side`, or the
    caller's (N, 2) or (N, 3) with z = 0."""
    if object_points is None:
        if img.shape[0] != 4:
            raise DegenerateError(
                f"image_points must be the tag's 4 corners, shape (4, 2), got {_shape(img)} "
                "(pass object_points for other point sets)"
            )
        return tag_object_points(positive_size(side))[:, :2]
    obj = _array(object_points, "object_points")
    if obj.ndim != 2 or obj.shape[1] not in (2, 3):
        raise DegenerateError(f"object_points must have shape (N, 2) or (N, 3), got {_shape(obj)}")
    if obj.shape[1] == 3:
        if np.any(obj[:, 2] != 0):
            raise DegenerateError("object_points must be planar with z = 0")
        obj = obj[:, :2]
    if obj.shape[0] != img.shape[0]:
        raise DegenerateError(f"image_points has {img.shape[0]} points but object_points has {obj.shape[0]}")
    return obj


def estimate_pose(image_points, K, side: float = 1.0, dist=None, refine: bool = True, object_points=None,
                  corner_sigma=None) -> Pose:
    """The camera pose from the tag's 4 image corners (TL, TR, BR, BL, pixels as observed).

    Undistort → homography → pose → the second solution of the planar ambiguity (IPPE) →
    Levenberg–Marquardt refinement of both on the pixel reprojection error (through the distortion
    model). Returns the solution with the lower RMS error; ``.alternative`` holds the other.

    Args:
        image_points: (4, 2) corners, or (N, 2) with ``object_points``.
        K: intrinsics (anything `camera_matrix` accepts).
        side: the tag side (t comes out in this unit).
        dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) or None.
        refine: run the LM refinement (default True).
        object_points: optional (N, 2) or (N, 3) (z = 0) planar points instead of the tag corners.
        corner_sigma: the image points' noise (px per coordinate; one number or one per point, e.g. a
            Detection's ``corner_sigma``): with it the pose says whether it is ``ambiguous``.
    """
    img = _points(image_points, "image_points")
    obj = _object_points(img, side, object_points)
    Km = camera_matrix(K)
    Km.flags.writeable = False
    sigma = None
    if corner_sigma is not None:
        sigma = np.broadcast_to(np.asarray(corner_sigma, dtype=np.float64), (len(img),)).tolist()
    return Pose._from_core_estimate(_core.estimate_pose(img, obj, Km, _dist(dist), bool(refine), None, sigma), Km)


def rotation_angle(A, B) -> float:
    """The angle (radians) of the rotation taking A to B: the geodesic distance between two rotations."""
    return _core.rotation_angle(_rotation(A, "A"), _rotation(B, "B"))


def square_homography(corners) -> np.ndarray:
    """The homography (3, 3), H[2,2] = 1, mapping the unit tag square (TL (0,0), TR (1,0), BR (1,1), BL (0,1))
    onto `corners` (4, 2) in the same order (closed form). DegenerateError if three corners are collinear."""
    return _core.square_to_quad(_points(corners, "corners"))


def apply_homography(H, points) -> np.ndarray:
    """Maps points (N, 2) (or one point (2,)) through H; NaN for points mapped to infinity."""
    p = np.asarray(points, dtype=np.float64)
    one = p.shape == (2,)
    out = _core.apply_homography(_mat3(H, "H"), _points(p.reshape(1, 2) if one else p, "points"))
    return out[0] if one else out


def dlt_matrix(src, dst) -> np.ndarray:
    """The handout's DLT matrix A (eq. 7), 2N x 9, for correspondences src (N, 2) -> dst (N, 2): the
    homography h (row-major) is its null vector. For teaching and for studying its conditioning."""
    return _core.dlt_matrix(_points(src, "src"), _points(dst, "dst"))


def hartley_normalize(points):
    """Hartley's isotropic normalisation: (the points moved to centroid 0 and scaled to mean distance √2,
    the 3x3 T that does it). :func:`homography` applies it before the DLT unless ``normalize=False``."""
    return _core.hartley_normalize(_points(points, "points"))


def refine_pose(image_points, K, start, side: float = 1.0, dist=None, object_points=None,
                max_iterations: int | None = None) -> "Pose":
    """Levenberg–Marquardt refinement of a tag's pose from a given start (a `Pose`, e.g. the previous
    frame's), through the distortion model: the local minimum of the reprojection error nearest the start.
    ``max_iterations``: None for the core's default (50)."""
    if not isinstance(start, Pose):
        raise TypeError(f"start must be a tagsight.Pose, not {type(start).__name__}")
    img = _points(image_points, "image_points")
    obj = _object_points(img, side, object_points)
    Km = camera_matrix(K)
    raw = _core.refine_pose_from(img, obj, Km, start.R, start.t, _dist(dist),
                                 None if max_iterations is None else int(max_iterations))
    return Pose._from_core(raw, Km)


# --------------------------------------------------------------------------------------------------
# camera specs


def _k_array(K) -> np.ndarray:
    return _mat3(K, "K") if isinstance(K, np.ndarray) and K.shape == (3, 3) else camera_matrix(K)


def camera_matrix(spec) -> np.ndarray:
    """An intrinsic matrix K (3, 3) float64 from a 3x3 array-like, a (fx, fy, cx, cy) or
    (fx, fy, cx, cy, skew) sequence, or a string "fx,fy,cx,cy" (commas or spaces; parsed in Rust, the
    one parser of camera specs).

    Raises ValueError (DegenerateError for an unusable K: not finite, not upper triangular, fx or
    fy <= 0)."""
    if isinstance(spec, (str, bytes)):
        return _core.parse_camera_spec(spec.decode() if isinstance(spec, bytes) else spec)
    try:
        a = np.asarray(spec, dtype=np.float64)
    except (TypeError, ValueError):
        raise ValueError(f"camera matrix must be a 3x3 array or (fx, fy, cx, cy), not {spec!r}") from None
    if a.shape in ((4,), (5,)):
        return _core.parse_camera_spec(",".join(repr(float(v)) for v in a))
    if a.shape != (3, 3):
        raise ValueError(f"camera matrix must be a 3x3 array or (fx, fy, cx, cy), got shape {_shape(a)}")
    return _core.check_camera(np.ascontiguousarray(a))


def default_camera(width: int, height: int) -> np.ndarray:
    """A guess of K for an unknown camera: f = 0.9 * max(width, height) px (about a 58° horizontal field of
    view for a landscape frame, typical of phones and webcams), principal point at the image centre."""
    for name, v in (("width", width), ("height", height)):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v <= 0:
            raise ValueError(f"{name} must be a positive number of pixels, not {v!r}")
    return _core.default_camera(int(width), int(height))


_CV_MATRIX = re.compile(
    r"^(\w+):\s*!!opencv-matrix\s*rows:\s*(\d+)\s*cols:\s*(\d+)\s*dt:\s*\w+\s*data:\s*\[([^\]]*)\]",
    re.MULTILINE,
)


def _opencv_yaml(text: str, p: str) -> dict:
    """The matrices of an OpenCV FileStorage YAML file (cv2 calibration output) as {name: nested list}."""
    out = {}
    for m in _CV_MATRIX.finditer(text):
        name, rows, cols, data = m.group(1), int(m.group(2)), int(m.group(3)), m.group(4)
        try:
            vals = [float(v) for v in data.replace("\n", " ").split(",") if v.strip()]
        except ValueError:
            raise ValueError(f"camera file {p!r}: {name}: non-numeric data") from None
        if len(vals) != rows * cols:
            raise ValueError(f"camera file {p!r}: {name}: {len(vals)} values for a {rows}x{cols} matrix")
        out[name] = np.reshape(vals, (rows, cols)).tolist()
    return out


def load_camera(path) -> tuple:
    """Reads a camera file. JSON: ``{"K": 3x3, "dist": [k1, k2, p1, p2, k3]}`` ("dist" optional or null;
    OpenCV's names "camera_matrix" and "distortion_coefficients" / "dist_coeffs" are accepted too).
    ``.yml`` / ``.yaml``: OpenCV's calibration output (FileStorage, ``camera_matrix`` and
    ``distortion_coefficients``). Returns (K (3,3) float64, dist list of 5 floats or None). Raises
    ValueError with the file name and the problem."""
    from .files import open_regular

    p = os.fspath(path)
    # A regular file only (a FIFO or device would block or never end), and small: a camera file is a few
    # hundred bytes.
    try:
        with open_regular(p, max_bytes=1 << 20) as f:
            text = f.read().decode("utf-8")
    except FileNotFoundError:
        raise ValueError(f"camera file {p!r}: cannot read it (no such file)") from None
    except UnicodeDecodeError:
        raise ValueError(f"camera file {p!r}: not a text file") from None
    except ValueError as e:
        msg = str(e)
        msg = msg[len(p) + 2:] if msg.startswith(f"{p}: ") else msg
        raise ValueError(f"camera file {p!r}: {msg}") from None
    except OSError as e:
        raise ValueError(f"camera file {p!r}: cannot read it ({e.strerror or e})") from None
    if text.lstrip().startswith("%YAML") or p.lower().endswith((".yml", ".yaml")):
        data = _opencv_yaml(text, p)
        if "camera_matrix" not in data:
            raise ValueError(f"camera file {p!r}: no camera_matrix !!opencv-matrix entry (OpenCV calibration YAML expected)")
    else:
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            raise ValueError(f"camera file {p!r}: not valid JSON ({e})") from None
        except RecursionError:
            raise ValueError(f"camera file {p!r}: JSON nested too deeply to be a camera file") from None
    if isinstance(data, dict) and "K" not in data and "camera_matrix" in data:
        data = dict(data, K=data["camera_matrix"])
    if not isinstance(data, dict) or "K" not in data:
        raise ValueError(
            f'camera file {p!r}: expected a JSON object with a "K" entry (3x3), e.g. '
            '{"K": [[fx,0,cx],[0,fy,cy],[0,0,1]], "dist": [k1,k2,p1,p2,k3]}'
        )
    try:
        K = camera_matrix(data["K"])
    except ValueError as e:
        raise ValueError(f"camera file {p!r}: K: {e}") from None
    dist = next((data[k] for k in ("dist", "distortion_coefficients", "dist_coeffs") if k in data), None)
    if dist is not None:
        try:
            dist = _dist(dist)
        except ValueError as e:
            raise ValueError(f"camera file {p!r}: {e}") from None  # the message starts with "dist"
        if dist is not None and len(dist) == 4:
            dist = dist + [0.0]
    return K, dist


def parse_camera(spec) -> tuple:
    """(K, dist) from a command-line style camera spec: a path to a camera file (JSON or OpenCV YAML,
    see `load_camera`; anything that exists is read as a file, so a FIFO or folder is refused as such),
    "fx,fy,cx,cy", a (fx, fy, cx, cy) sequence or a 3x3 array (dist None)."""
    if isinstance(spec, os.PathLike) or (
        isinstance(spec, str) and (spec.lower().endswith((".json", ".yml", ".yaml")) or os.path.exists(spec))
    ):
        return load_camera(spec)
    return camera_matrix(spec), None
