"""Marker detection: `detect(image, family=...)` and the tunable `Detector`.

The course AR tag by default; any built-in family (``tagsight.family.families()``: AprilTag's
tag36h11 ..., OpenCV's ArUco dictionaries) or a user's dictionary with ``family=``, several at once as a
list.

The pipeline runs in the Rust core (one module per stage: threshold, segment, quad, refine, decode;
see ``crates/tagsight/src/lib.rs``); this module is the Python face of it, plus the ``tagsight detect``
command.
"""

from __future__ import annotations

import dataclasses
import json
import math
import sys
from typing import Any, Optional

import numpy as np

from . import _core

__all__ = ["Detection", "Detector", "VideoDetector", "detect"]


@dataclasses.dataclass(frozen=True, eq=False)
class Detection:
    """One detected tag.

    Attributes:
        id: the tag's ID (0..15 for the course tag).
        corners: (4, 2) float64, the outer corners of the black border, TL, TR, BR, BL of the upright
            tag, in pixels (origin at the centre of the top-left pixel).
        homography: (3, 3) float64 mapping the unit tag square ((0,0) = TL, (1,0) = TR, (1,1) = BR,
            (0,1) = BL) to the image, H[2,2] = 1.
        margin: decoding confidence in 0..1: the weakest cell's distance from the black/white midpoint
            relative to the tag's own contrast (1 = every cell as black or white as the tag's border/ring).
        pose: the camera pose (`tagsight.Pose`, R and t in units of ``tag_size``, handout world frame:
            origin at the TL corner, x to TR, y to BL, z into the tag) when a camera was given, else None.
            ``pose.alternative`` is the second solution of the planar ambiguity.
        bridged: True for a tag not detected in this frame but followed by the AR pipeline's tracker
            (``tagsight detect --bridge``): corners from aligning its last detected appearance.
        id_from_track: True when the quad was found and read in this image, but its reading was too
            degraded to rule out other IDs on its own and its ID comes from the tag seen there in the
            previous frames (`VideoDetector`; `Detector.detect` with ``expect_id``).
        id_certain: False when the reading cannot tell the ID from others: blur and clipping could have
            hidden black ID cells, no prior settles it, and several IDs in use fit. The tag, its corners
            and pose are still as good as any; ``id`` is then the reading as read (the most likely).
        id_candidates: when not certain, the IDs the tag could be, most likely first (else None).
        corner_sigma: (4,) per-corner standard deviation of each coordinate (px) from the scatter of the
            edge points about the fitted edges, or, where the pattern fit placed the corners
            (``refine_pattern_fit``), from that fit's covariance; ``pose.ambiguous`` is judged against it.
        family: the marker family's canonical name ("course", "tag36h11", "aruco_4x4_50", ...).
        hamming: bits of the reading that disagree with the decoded code (always 0 for the course tag).
        decision_margin: AprilTag's decision margin, in gray levels: the smaller of the mean distance of
            the white-read data cells above the local threshold and of the black-read ones below it
            (course tag: margin x 255).
        llr_margin: log-likelihood ratio (nats) of the decoded code and rotation to the next most likely
            one (a lower bound). Course tag: of the ID to the next under the tone-free test (docs/detect.md,
            step 10) where it ran, or under the likelihood reading where the checks could not read the
            tag; infinite where the checks read it and the test did not run (no blur at the corners, no
            ID in use with more black cells, or too little of the tag in the image).
        occluded: True when part of the black border was covered (a thumb or a coin on a corner or a
            side): the tag was found from the lines fitted to the visible parts of its sides, a covered
            corner as the intersection of its two sides' lines, and the cells under the cover were read
            as unknown (course tag).
        occluded_corners: which corners (TL, TR, BR, BL, like ``corners``) were covered, 4 bools (all
            False for a tag seen whole, and when the cover reaches no corner).
    """

    id: int
    corners: np.ndarray
    homography: np.ndarray
    margin: float
    pose: Optional[Any] = None
    id_from_track: bool = False
    bridged: bool = False
    corner_sigma: Optional[np.ndarray] = None
    id_certain: bool = True
    id_candidates: Optional[list] = None
    family: str = "course"
    hamming: int = 0
    decision_margin: float = float("nan")
    llr_margin: float = float("inf")
    occluded: bool = False
    occluded_corners: tuple = (False, False, False, False)

    @property
    def center(self) -> np.ndarray:
        """The tag's centre: the image of the square's centre (not the corners' mean)."""
        from .geometry import apply_homography

        return apply_homography(self.homography, (0.5, 0.5))

    def to_dict(self) -> dict:
        d = {
            "id": int(self.id),
            "corners": [[float(x), float(y)] for x, y in self.corners],
            "margin": round(float(self.margin), 4),
        }
        d["id_certain"] = bool(self.id_certain)
        if not self.id_certain:
            d["id_candidates"] = [int(i) for i in self.id_candidates]
        if self.pose is not None:
            d["pose"] = self.pose.to_dict()
        if self.family != "course":
            d["family"] = self.family
            d["hamming"] = int(self.hamming)
            d["decision_margin"] = round(float(self.decision_margin), 2)
            d["llr_margin"] = round(float(self.llr_margin), 2)
        if self.id_from_track:
            d["id_from_track"] = True
        if self.bridged:
            d["bridged"] = True
        if self.occluded:
            d["occluded"] = True
            d["occluded_corners"] = [bool(v) for v in self.occluded_corners]
        return d

    def __repr__(self) -> str:
        c = np.array2string(self.corners, precision=2, separator=", ").replace("\n", "")
        pose = "" if self.pose is None else f", t={np.round(self.pose.t, 3).tolist()}"
        flags = "".join(f", {name}=True" for name in ("id_from_track", "bridged", "occluded") if getattr(self, name))
        fam = "" if self.family == "course" else f"family={self.family!r}, "
        extra = "" if self.family == "course" else f", hamming={self.hamming}, llr_margin={self.llr_margin:.1f}"
        if not self.id_certain:
            flags += f", id_certain=False, id_candidates={self.id_candidates}"
        return f"Detection({fam}id={self.id}, corners={c}, margin={self.margin:.2f}{extra}{pose}{flags})"


def _as_image(image) -> np.ndarray:
    if not isinstance(image, np.ndarray):
        raise TypeError(f"image must be a numpy array, not {type(image).__name__}")
    if image.dtype != np.uint8:
        raise TypeError(f"image must be uint8 (gray HxW or BGR HxWx3), not {image.dtype}")
    if image.ndim not in (2, 3):
        raise ValueError(f"image must be HxW (gray) or HxWxC (BGR), got shape {image.shape}")
    if image.ndim == 3 and not 1 <= image.shape[2] <= 4:
        raise ValueError(f"image must have 1 to 4 channels, got shape {image.shape}")
    return image


def parse_ids(ids, upper: int | None = None) -> list:
    """The IDs in use — an iterable of ints, or a string like "7,15" or "0-3,9" — as a sorted list without
    repeats. ``upper``: the largest ID allowed (None: any non-negative ID; a family's range is checked by
    the core). Raises ValueError on an empty, malformed or out-of-range set."""
    rng = "0..15" if upper == 15 else "an integer >= 0" if upper is None else f"0..{upper}"
    if isinstance(ids, str):
        items = []
        for part in ids.split(","):
            part = part.strip()
            lo, sep, hi = part.partition("-")
            try:
                items += list(range(int(lo), int(hi) + 1)) if sep else [int(part)]
            except ValueError:
                raise ValueError(f"ids: {part!r} is not an ID ({rng}) or a range like 0-3") from None
            if sep and int(hi) < int(lo):
                raise ValueError(f"ids: the range {part!r} is empty")
            if len(items) > 1_000_000:
                raise ValueError("ids: more than a million IDs")
        ids = items
    try:
        ids = list(ids)
    except TypeError:
        raise ValueError(f"ids must be a list of IDs, not {type(ids).__name__}") from None
    if not ids:
        raise ValueError("ids: the set of IDs in use is empty")
    for i in ids:
        if isinstance(i, bool) or not isinstance(i, (int, np.integer)) or int(i) < 0 or (
                upper is not None and int(i) > upper) or int(i) >= 1 << 32:
            what = "a course tag ID (an integer 0..15)" if upper == 15 else f"an ID ({rng})"
            raise ValueError(f"ids: {i!r} is not {what}")
    return sorted({int(i) for i in ids})


def ids_mask(ids) -> int:
    """The course tag's IDs in use (an iterable of ints 0..15, or a string like "7,15" or "0-3,9") as the
    core's bit mask. Raises ValueError on an empty, malformed or out-of-range set."""
    mask = 0
    for i in parse_ids(ids, upper=15):
        mask |= 1 << i
    return mask


def _candidates(mask: int, best: int) -> list:
    """The candidate IDs of a mask, most likely first: the reading as read (``best``), then by how few of
    its white cells must have been black ones lost to blur (most white cells first), then by ID."""
    ids = _ids_list(mask)
    return sorted(ids, key=lambda i: (i != best, -bin(i).count("1"), i))


def _ids_list(mask: int) -> list:
    return [i for i in range(16) if mask >> i & 1]


class Detector:
    """A configured detector. The defaults need no tuning.

    ``Detector(family=None, **params)``: ``family`` the marker families to read — a name (see
    ``tagsight.family.families()``; OpenCV's names such as ``"DICT_4X4_50"`` work too), a
    ``tagsight.family.Family`` (e.g. from ``load_dictionary``) or a list of them; None = the course tag.
    An unknown name raises ValueError listing the known ones. ``Detector().families`` lists them.

    ``params`` are every parameter of the Rust core by name (the defaults are written
    only there); ``Detector().params`` shows them all with their values, ``Detector.param_docs()`` what
    each does. The ones a user may want:

        decimate: the search stages (threshold, components, quads) run on the image shrunk by this
            integer factor; corners and cells are always measured at full resolution. 2 (default) finds
            tags from about 14 px; 1 for tinier tags, 3-4 for speed on large frames with big tags.
        min_tag_size: smallest tag reported, in pixels: the square root of its area in the image (its side
            when seen square-on; a slanted tag's shortest side may be down to half of it).
        refine_edges: subpixel edge refinement (on by default; off gives the coarse quad corners).
        threads: worker threads for one frame (0 = all cores, 1 = the calling thread only).
        ids: the IDs in use (an iterable of IDs or a string like "0-3,9"; default all): only these are
            hypotheses, as choosing an ArUco dictionary. For the course tag 0..15; with ``family``, each
            family reads those of its IDs (an error when a family has none). A clean reading of another ID is dropped; a quad too degraded to read on
            its own (blur and clipping can hide a black ID cell) is reported as the one ID in use its
            reading is compatible with, when exactly one is — so with one ID in use, every compatible
            reading is that ID.

    and per stage ``threshold_*``, ``quad_*``, ``refine_*``, ``decode_*`` (course tag), ``family_*`` (the
    other families: ``family_max_hamming``, ``family_min_llr_margin``, ...; see `param_docs`). An unknown
    name or a value out of range raises ValueError naming it.
    """

    def __init__(self, family=None, **params):
        fams = _family_list(family)
        family_ids = None
        if "ids" in params:
            if fams:  # other families: a list, each family reads those that are its IDs (checked in Rust)
                family_ids = parse_ids(params.pop("ids"))
            else:
                params["ids"] = ids_mask(params["ids"])
        self._core = _core.Detector(params, fams, family_ids)

    @property
    def families(self) -> list[str]:
        """The canonical names of the families it reads."""
        return list(self._core.families())

    @property
    def params(self) -> dict:
        """Every parameter and its value (defaults from the Rust core unless given); ``ids`` as a list."""
        p = dict(self._core.params())
        p["ids"] = _ids_list(p["ids"])
        return p

    @staticmethod
    def param_docs() -> list:
        """[(name, default, what it does)] for every parameter."""
        return [(n, _ids_list(v) if n == "ids" else v, doc) for n, v, doc in _core.Detector.param_docs()]

    def __repr__(self) -> str:
        defaults = {name: value for name, value, _ in self.param_docs()}
        changed = {k: v for k, v in self.params.items() if defaults.get(k) != v}
        fams = self.families
        head = [] if fams == ["course"] else [f"family={fams[0] if len(fams) == 1 else fams!r}"]
        return "Detector(" + ", ".join(head + [f"{k}={v!r}" for k, v in changed.items()]) + ")"

    def detect(self, image: np.ndarray, camera=None, tag_size: float = 1.0, dist=None,
               expect_id: Optional[int] = None) -> list[Detection]:
        """Finds every marker of the detector's families in `image`.

        Args:
            image: 2-D uint8 (gray) or HxWx3 uint8 (BGR, as OpenCV and tagsight's video reader give
                it); HxWx4 (BGRA) is accepted too. Any size, any strides.
            camera: None, a 3x3 intrinsic matrix K, or (fx, fy, cx, cy): when given, each detection
                carries its pose.
            tag_size: side of the tag's black square, in the units you want t in.
            dist: OpenCV distortion coefficients (k1, k2, p1, p2[, k3]) for the pose, optional.
            expect_id: a course-tag ID known to be in the image, e.g. from tracking (the AR pipeline passes it
                when it searches near a track's prediction). Over-exposure plus blur can make a black
                ID cell vanish, so such quads are normally rejected rather than risk a wrong ID; with
                `expect_id` they are accepted as that ID when their reading does not contradict it.
                Clean quads are read as usual, whatever their ID.
        Returns:
            detections sorted by family, then id, then x.
        """
        image = _as_image(image)
        expect_id = _expect(expect_id)
        pose_args = _pose_args(camera, tag_size, dist)
        return self._wrap(self._core.detect(image, expect_id), pose_args)

    def detect_near(self, image: np.ndarray, quad, expect_id: Optional[int] = None, grow: float = 0.4,
                    camera=None, tag_size: float = 1.0, dist=None) -> list[Detection]:
        """Detects in the part of `image` around `quad` (a (4, 2) array of pixel corners, e.g. a tag's
        predicted position) grown by `grow` times its size each way, plus 16 px; corners and
        homographies are in `image` coordinates. `expect_id` as in `detect`. A tag touching the edge of
        that window (not the image's) may be cut by it, and is not reported. Cheaper than a full search
        when the window is small. With `expect_id`, `quad` is also the prior on the tag's orientation: give
        its corners TL, TR, BR, BL of the upright tag (a track's prediction); a quad of its shape that the
        cells cannot orient alone (bloomed orientation corners) takes that orientation (docs/detect.md,
        "The track's prior on the orientation"), and where no quad of the search is that tag, the
        prediction itself seeds the quad: a border cut into pieces by a bright band (bloom, glare, a light
        bar across the tag) is found by the edges of its sides, each at least half seen, the rest hidden
        (``occluded``; docs/detect.md, "The track's quad")."""
        image = _as_image(image)
        try:
            q = np.asarray(quad, dtype=np.float64)
        except (TypeError, ValueError):
            raise ValueError(f"quad must be a (4, 2) array of corners, not {type(quad).__name__}") from None
        if q.shape != (4, 2) or not np.isfinite(q).all():
            raise ValueError(f"quad must be a finite (4, 2) array of corners, not shape {q.shape}")
        if not (isinstance(grow, (int, float, np.floating, np.integer)) and math.isfinite(grow) and grow >= 0):
            raise ValueError(f"grow must be a non-negative number, not {grow!r}")
        pose_args = _pose_args(camera, tag_size, dist)
        return self._wrap(self._core.detect_near(image, q, float(grow), _expect(expect_id)), pose_args)

    def debug(self, image: np.ndarray) -> list:
        """Every candidate quad the search stages found and what became of it: a list of
        ``(corners (4, 2) coarse, full resolution; outcome)`` where outcome is the detected ID (int) or the
        reason it was rejected (str, e.g. "blur could hide a black ID cell ..."). Blobs that touch the
        image border never become candidates (a tag needs white paper around it)."""
        image = _as_image(image)
        _, cands = self._core.debug(image)
        return [(np.asarray(c, dtype=np.float64), o) for c, o in cands]

    def debug_image(self, image: np.ndarray) -> np.ndarray:
        """An annotated BGR copy of `image` for diagnosis (``tagsight detect --debug``): each candidate quad
        drawn green with its ID when detected, red with the reason it was rejected otherwise."""
        from PIL import Image, ImageDraw

        image = _as_image(image)
        base = image if image.ndim == 3 and image.shape[2] == 3 else None
        if base is None:
            g = image if image.ndim == 2 else image[:, :, 0]
            base = np.repeat(g[:, :, None], 3, axis=2)
        pil = Image.fromarray(np.ascontiguousarray(base[:, :, ::-1]))
        draw = ImageDraw.Draw(pil)
        h, w = image.shape[:2]
        cands = self.debug(image)
        for corners, outcome in cands:
            ok = isinstance(outcome, int)
            colour = (40, 220, 40) if ok else (235, 40, 40)
            pts = [tuple(map(float, p)) for p in corners]
            draw.line(pts + [pts[0]], fill=colour, width=2)
            label = f"id {outcome}" if ok else str(outcome)
            x, y = float(corners[:, 0].min()), float(corners[:, 1].max()) + 3
            x, y = min(max(x, 0), max(w - 8 * len(label), 0)), min(y, h - 12)
            draw.rectangle([x - 1, y - 1, x + 6 * len(label) + 1, y + 11], fill=(0, 0, 0))
            draw.text((x, y), label, fill=colour)
        n_ok = sum(isinstance(o, int) for _, o in cands)
        draw.rectangle([0, 0, 8 * 48, 14], fill=(0, 0, 0))
        draw.text((3, 2), f"{len(cands)} candidates, {n_ok} detected (blobs touching the image border are skipped)",
                  fill=(255, 255, 255))
        return np.asarray(pil)[:, :, ::-1].copy()

    @staticmethod
    def _wrap(raw, pose_args) -> list[Detection]:
        out = []
        for tag_id, corners, H, margin, from_track, family, hamming, decision, llr, sigma, cand, occ in raw:
            pose = None
            sigma = np.asarray(sigma, dtype=np.float64)
            if pose_args is not None:
                from .geometry import estimate_pose

                K, tag_size, dist = pose_args
                pose = estimate_pose(corners, K, side=tag_size, dist=dist, corner_sigma=sigma)
            cands = _candidates(cand, int(tag_id)) if cand else []
            out.append(Detection(int(tag_id), corners, H, float(margin), pose, bool(from_track), False,
                                 corner_sigma=sigma, id_certain=len(cands) <= 1,
                                 id_candidates=None if len(cands) <= 1 else cands, family=str(family),
                                 hamming=int(hamming), decision_margin=float(decision), llr_margin=float(llr),
                                 occluded=bool(occ[0]), occluded_corners=tuple(bool(v) for v in occ[1])))
        return out


def _family_list(family) -> list:
    """``family`` as a list of names / Family objects for the core (None: the course tag)."""
    from .family import Family

    if family is None:
        return []
    if isinstance(family, (str, Family)):
        family = [family]
    elif isinstance(family, (list, tuple)):
        family = list(family)
        if not family:
            raise ValueError("family: an empty list; give a family name, a Family or a list of them")
    else:
        raise TypeError(f"family must be a name, a tagsight Family or a list of them, not {type(family).__name__}")
    out = []
    for f in family:
        if isinstance(f, str) and "," in f:
            out.extend(x for x in f.split(",") if x.strip())
        else:
            out.append(f)
    for f in out:
        if not isinstance(f, (str, Family)):
            raise TypeError(f"family must be a name (str) or a tagsight Family, not {type(f).__name__}")
    return out


def _expect(expect_id) -> Optional[int]:
    if expect_id is None:
        return None
    if isinstance(expect_id, bool) or not isinstance(expect_id, (int, np.integer)) or not 0 <= expect_id < 16:
        raise ValueError(f"expect_id must be a tag ID 0..15 or None, not {expect_id!r}")
    return int(expect_id)


def _pose_args(camera, tag_size, dist):
    """(K, tag_size, dist) checked up front, or None without a camera."""
    if camera is None:
        return None
    from .geometry import _dist, camera_matrix, positive_size

    K = camera_matrix(camera)
    return K, positive_size(tag_size, "tag_size"), _dist(dist)


class VideoDetector:
    """Detection in the frames of one video, given in order.

    Each frame is searched whole, exactly as by `Detector.detect`. A tag seen in one of the last
    `memory` frames but not found again is then searched for near where it should be (its track's
    constant-velocity prediction), with its ID as the decoder's prior (``expect_id``). That finds tags
    whose reading is too degraded to rule out other IDs on its own (over-exposure plus blur can erase a
    black ID cell; see docs/detect.md): the quad is found and read in this frame, and its reading must
    not contradict the ID. A reading whose ID is unsure takes the ID of the track it sits on when that ID
    is among its candidates. Such detections carry ``id_from_track=True``. Nothing is interpolated or
    smoothed: every detection is a quad found in its frame. With a camera, poses keep to one branch of the
    planar ambiguity over the track.

    This is the Rust video session (``tagsight::track::Session``, as under :class:`tagsight.ARPipeline`)
    with a full search every frame, no bridging and no smoothing. Call `reset()` between videos, or after
    a cut.
    """

    def __init__(self, detector: Optional[Detector] = None, memory: int = 10):
        if isinstance(memory, bool) or not isinstance(memory, (int, np.integer)) or memory < 1:
            raise ValueError(f"memory must be a positive number of frames, not {memory!r}")
        self.detector = detector if detector is not None else Detector()
        if not isinstance(self.detector, Detector):
            raise TypeError(f"detector must be a tagsight.Detector, not {type(self.detector).__name__}")
        self.memory = int(memory)
        params = {"memory": self.memory, "full_every": 1, "track_max_bridge": 0, "track_smooth": False}
        self._session = _core.Session(self.detector._core, params)
        self._camera_key = None
        self._frame = 0

    def reset(self) -> None:
        """Forgets the tags seen so far."""
        self._session.reset()
        self._frame = 0

    def tracks(self) -> list:
        """The tags followed: ``[(family, id, corners predicted for the next frame (4, 2))]``, one per tag
        (two tags with one ID are two entries)."""
        return [(f, int(i), np.asarray(q)) for f, i, q in self._session.predictions(self._frame / 30.0)]

    def detect(self, image: np.ndarray, camera=None, tag_size: float = 1.0, dist=None) -> list[Detection]:
        """The next frame's detections, sorted by family, id, then x; arguments as for `Detector.detect`."""
        from .geometry import Pose

        image = _as_image(image)
        pose_args = _pose_args(camera, tag_size, dist)
        key = None if pose_args is None else (pose_args[0].tobytes(), pose_args[1], pose_args[2])
        if key != self._camera_key:
            if pose_args is None:
                self._session.set_camera(None)
            else:
                K, size, dk = pose_args
                self._session.set_camera(K, None if dk is None else list(dk), size)
            self._camera_key = key
        # The session's clock: frames at a nominal 30 fps (only the prediction uses it).
        recs = self._session.step(image, self._frame / 30.0)
        self._frame += 1
        found = []
        for _track, det, pose in recs:
            d = Detector._wrap([det], None)[0]
            if pose is not None:
                d = dataclasses.replace(d, pose=Pose._from_core_estimate(pose, pose_args[0]))
            found.append(d)
        found.sort(key=lambda d: (d.family, d.id, float(d.center[0])))
        return found


_defaults: dict = {}


def detect(image: np.ndarray, camera=None, tag_size: float = 1.0, dist=None, family=None,
           ids=None) -> list[Detection]:
    """Detects markers with a default `Detector` (see `Detector.detect`): the course tag, or ``family``
    (a name such as ``"tag36h11"`` or ``"DICT_4X4_50"``, a ``Family``, or a list of them); ``ids``: the
    course tag's IDs in use (see `Detector`), None for all."""
    from .family import Family

    names = _family_list(family)
    if ids is not None:
        names = list(names) + [("ids", tuple(parse_ids(ids)))]
    if any(isinstance(f, Family) for f in names):
        return Detector(family=family, **({} if ids is None else {"ids": ids})).detect(
            image, camera=camera, tag_size=tag_size, dist=dist)
    key = tuple(str(f).strip().lower() for f in names)
    det = _defaults.get(key)
    if det is None:
        det = Detector(family=_family_list(family) or None, **({} if ids is None else {"ids": ids}))
        if len(_defaults) < 32:
            _defaults[key] = det
    return det.detect(image, camera=camera, tag_size=tag_size, dist=dist)




# ------------------------------------------------------------------------------------------------ CLI


def no_tags_hint(image, detector) -> str:
    """What "no tags" adds for an image in which ``detector`` found none: when a tag touches the picture's
    edge (a tag that fills the picture, like the reference marker cropped at its border), the same image
    with light paper added around it (a white frame a tenth of its size) is searched, and a tag found
    there is named — the search skips dark blobs that touch the edge, because a tag needs paper around it
    on every side. "" otherwise."""
    a = np.asarray(image)
    if a.dtype != np.uint8 or a.ndim not in (2, 3) or min(a.shape[:2]) < 8:
        return ""
    pad = max(8, max(a.shape[:2]) // 10)
    framed = np.pad(a, ((pad, pad), (pad, pad)) + ((0, 0),) * (a.ndim - 2), constant_values=255)
    found = detector.detect(framed)
    if not found:
        return ""
    ids = ", ".join(str(d.id) for d in found)
    return (f" (a tag touches the picture's edge: with light paper around it, it reads as ID {ids}; a tag needs "
            "paper around it on every side)")


def _print_table(source: str, frame: Optional[int], dets: list, out, image=None, detector=None) -> None:
    where = source if frame is None else f"{source} frame {frame}"
    if not dets:
        hint = no_tags_hint(image, detector) if image is not None and detector is not None and frame is None else ""
        print(f"{where}: no tags{hint}", file=out)
        return
    note = "  (* ID from the track: the reading alone could not rule out other IDs)" if any(d.id_from_track for d in dets) else ""
    if any(d.bridged for d in dets):
        note += "  (~ bridged: not detected here, followed from its last detection)"
    if any(not d.id_certain for d in dets):
        note += "  (? ID unsure: blur or clipping leave other IDs possible; the candidates follow, the reading first)"
    if any(d.occluded for d in dets):
        note += "  (occluded: part of the border covered; a hidden corner is where its sides' lines meet)"
    print(f"{where}: {len(dets)} tag{'s' if len(dets) != 1 else ''}{note}", file=out)
    for d in dets:
        corners = "  ".join(f"({x:8.2f},{y:8.2f})" for x, y in d.corners)
        mark = "~" if d.bridged else "*" if d.id_from_track else "?" if not d.id_certain else " "
        fam = "" if d.family == "course" else f"{d.family} "
        line = f"  {fam}id {d.id:2d}{mark} margin {d.margin:4.2f}  corners TL,TR,BR,BL {corners}"
        if d.pose is not None:
            t = ", ".join(f"{v:.3f}" for v in d.pose.t)
            line += f"  t ({t})  reproj {d.pose.reprojection_error:.3f} px"
            if d.pose.ambiguous:
                line += "  (pose ambiguous)"
        if not d.id_certain:
            line += f"  candidates {','.join(map(str, d.id_candidates))}"
        if d.occluded:
            hidden = [n for n, o in zip(("TL", "TR", "BR", "BL"), d.occluded_corners) if o]
            line += f"  occluded ({' '.join(hidden)} hidden)" if hidden else "  occluded (a side)"
        print(line, file=out)


def add_detector_options(p) -> None:
    """The detector options shared by `tagsight detect` and `tagsight ar` (defaults: the Rust core's)."""
    from .cli import number

    p.add_argument("--decimate", type=number(1, 16, integer=True), default=None, metavar="N",
                   help="search at 1/N resolution, 1..16 (default 2; 1 finds the tiniest tags, slower)")
    p.add_argument("--ids", default=None, metavar="LIST",
                   help="the tag IDs in use, e.g. 7,15 or 0-3,9 (default all): other IDs are not reported; for the "
                   "course tag (0..15) a degraded tag compatible with exactly one of them is read as that one; "
                   "with --family, each family reads those of its IDs")
    p.add_argument("--no-pattern-fit", action="store_true",
                   help="keep the edges' own corners instead of fitting each read tag's whole pattern "
                   "(refine_pattern_fit=False): faster on frames of many small blurred tags (the fit costs "
                   "about 1 ms per such tag), 2-4x coarser corners on them")


def detector_options(args) -> dict:
    """The Detector parameters the detector options of `args` ask for (only those given). Raises
    ValueError with a one-line message on a bad value."""
    out = {}
    if getattr(args, "decimate", None) is not None:
        out["decimate"] = args.decimate
    if getattr(args, "no_pattern_fit", False):
        out["refine_pattern_fit"] = False
    if getattr(args, "ids", None) is not None:
        try:
            course = not getattr(args, "family", None)
            out["ids"] = parse_ids(args.ids, upper=15 if course else None)
        except ValueError as e:
            raise ValueError(f"--{e}") from None
    return out


def _cli_debug(args, detector) -> int:
    """``tagsight detect IMAGE --debug OUT.png``: the annotated candidates of one image."""
    from .cli import CliError
    from .files import check_distinct, check_output, describe_error
    from .video import read_image, write_image

    if len(args.inputs) != 1:
        raise CliError("--debug takes exactly one image input")
    if not args.debug.lower().endswith(".png"):
        raise CliError(f"--debug {args.debug}: must be a .png file")
    try:
        check_output(args.debug, "--debug")
        check_distinct([("INPUT", args.inputs[0])], [("--debug", args.debug)])
        img = read_image(args.inputs[0])
        cands = detector.debug(img)
        write_image(args.debug, detector.debug_image(img))
    except (OSError, ValueError) as e:
        raise CliError(describe_error(e)) from None
    for corners, outcome in cands:
        where = f"({corners[:, 0].mean():.0f}, {corners[:, 1].mean():.0f})"
        print(f"candidate at {where}: " + (f"id {outcome}" if isinstance(outcome, int) else f"rejected: {outcome}"))
    n_ok = sum(isinstance(o, int) for _, o in cands)
    print(f"{len(cands)} candidates" + ("" if n_ok else no_tags_hint(img, detector)) + f"; wrote {args.debug}")
    return 0


def _cli_detect(args) -> int:
    """``tagsight detect``: each input in turn; a bad input is reported on one line and the others are
    still processed (exit 2 if any was bad). SIGINT/SIGTERM stop after the current frame (exit 130/143)."""
    import os
    import signal

    from . import cli
    from .cli import CliError, camera_option, error
    from .files import describe_error
    from .video import IMAGE_EXTENSIONS, open_source

    K, dist = camera_option(args.camera)
    try:
        detector = Detector(family=family_option(args.family), **detector_options(args))
    except (ValueError, OSError) as e:
        raise CliError(describe_error(e)) from None
    if args.debug is not None:
        return _cli_debug(args, detector)
    out = sys.stdout
    bad = 0
    frames_done = 0
    with cli.graceful() as stop:
        for path in args.inputs:
            if stop():
                break
            try:
                if os.path.isdir(path):
                    raise ValueError(f"{path}: is a folder; pass the image files (e.g. {path}/*.png)")
                source = open_source(path)
            except (OSError, ValueError) as e:
                msg = describe_error(e)
                error(msg if path in msg else f"{path}: {msg}")
                bad += 1
                continue
            try:
                is_video = source.kind == "video" and os.path.splitext(path)[1].lower() not in IMAGE_EXTENSIONS
                # A video's frames are searched in order, each tag also near where it was (VideoDetector);
                # --independent-frames searches each frame on its own.
                per_frame = VideoDetector(detector) if is_video and not args.independent_frames else detector
                pipe = None
                if is_video and args.bridge:
                    from .ar import ARPipeline

                    # The AR pipeline's tracker without smoothing: detections as they are, plus frames bridged
                    # by aligning the tag's last detected appearance.
                    pipe = ARPipeline(camera=K, dist=dist, tag_size=args.tag_size, cube=False, outline=False,
                                      smooth=False, detector=detector)
                for frame in source:
                    if pipe is not None:
                        _, records = pipe.process(frame.image, time=frame.time, draw=False)
                        dets = [_bridged_detection(r, K is not None) for r in records]
                    else:
                        dets = per_frame.detect(frame.image, camera=K, tag_size=args.tag_size, dist=dist)
                    if args.json:
                        rec = {"image": path}
                        if is_video:
                            rec["frame"] = frame.index
                        rec["detections"] = [d.to_dict() for d in dets]
                        out.write(json.dumps(rec) + "\n")
                    else:
                        _print_table(path, frame.index if is_video else None, dets, out,
                                     None if is_video else frame.image, detector)
                    out.flush()
                    frames_done += 1
                    if stop():
                        break
            except BrokenPipeError:
                raise
            except (OSError, ValueError) as e:
                msg = describe_error(e)
                error(msg if path in msg else f"{path}: {msg}")
                bad += 1
            finally:
                source.close()
        if stop():
            name = signal.Signals(stop()).name
            print(f"tagsight detect: interrupted by {name} after {frames_done} frames", file=sys.stderr)
            return cli.exit_code_for(stop())
    return cli.EXIT_USAGE if bad else cli.EXIT_OK


def _bridged_detection(record: dict, with_pose: bool) -> "Detection":
    """An AR-pipeline record as a Detection; bridged frames (no detection, corners from aligning the
    tag's last detected appearance) have ``bridged=True`` and margin 0."""
    return Detection(record["id"], np.asarray(record["corners"], dtype=np.float64), record["_homography"],
                     0.0 if record["margin"] is None else float(record["margin"]),
                     record["_pose"] if with_pose else None, bool(record.get("id_from_track")),
                     record["state"] == "bridged")


def add_family_option(p) -> None:
    """The ``--family NAME[,NAME...]`` option of ``tagsight detect`` and ``tagsight ar``."""
    p.add_argument("--family", default=None, metavar="NAME[,NAME]",
                   help="marker families to detect, comma-separated: course (default), tag36h11, tag25h9, tag16h5, "
                   "tagCircle21h7, tagStandard41h12, tagStandard52h13, aruco_4x4_50 ... aruco_7x7_1000, "
                   "aruco_original, aruco_mip_36h12 (OpenCV's names such as DICT_4X4_50 work too), or a dictionary "
                   "file written by OpenCV's writeDictionary (.yml/.yaml)")


def family_option(value):
    """``--family``'s value as the ``family`` argument of `Detector`: names, and dictionary files
    (.yml/.yaml, read by `tagsight.family.load_dictionary`). None stays None (the course tag)."""
    if value is None:
        return None
    out = []
    for item in (x.strip() for x in str(value).split(",")):
        if not item:
            continue
        if item.lower().endswith((".yml", ".yaml")):
            from .family import load_dictionary

            out.append(load_dictionary(item))
        else:
            out.append(item)
    if not out:
        raise ValueError("--family: no family given")
    return out


def register_cli(sub) -> None:
    from .cli import EXIT_CODES_HELP

    p = sub.add_parser(
        "detect",
        help="detect course AR tags (or AprilTag / ArUco markers) in images or videos",
        description="Detect course AR tags, or the markers of --family, in image files or video files. Prints a "
        "table, or with --json one JSON object per image or video frame.",
        epilog=EXIT_CODES_HELP + " With several inputs, a bad one is reported and the others still processed.",
    )
    p.add_argument("inputs", nargs="+", metavar="INPUT", help="image files or video files")
    from .cli import add_camera_options

    add_camera_options(p, "with it, each tag's pose is reported")
    p.add_argument("--json", action="store_true", help="one JSON object per line, per image or video frame")
    add_family_option(p)
    add_detector_options(p)
    p.add_argument("--debug", metavar="OUT.png", default=None,
                   help="one image: write OUT.png with every candidate quad, green with its ID when detected, red with "
                   "the reason it was rejected, and list them (the first thing to look at for a missed tag)")
    video = p.add_mutually_exclusive_group()
    video.add_argument("--independent-frames", action="store_true",
                   help="search each video frame on its own; by default a tag seen in the last frames is also "
                   "searched for near where it was, with its ID as the decoder's prior (\"id_from_track\" in "
                   "--json), which finds it in over-exposed, blurred frames")
    video.add_argument("--bridge", action="store_true",
                   help="videos: also report a tracked tag in frames where it cannot be read, its corners found by "
                   "aligning its last detected appearance (\"bridged\": true in --json; at most 10 frames in a row)")
    p.set_defaults(func=_cli_detect)
