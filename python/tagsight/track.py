"""Frame-to-frame tracking: One-Euro smoothing, the bridging aligner, per-tag tracks.

The work is done in the Rust core (``tagsight::track``); these are thin typed wrappers.

* :class:`OneEuroFilter` — time-stamped One-Euro filter over an array of any shape (e.g. 4x2 corners,
  whose points share one cutoff from their mean speed).
* :func:`align_tag` — aligns the tag's appearance in the previous frame to the new frame
  (inverse-compositional Lucas–Kanade on a homography, coarse to fine) and returns an
  :class:`Alignment` with the new corners and a normalised-correlation ``score``.
* :class:`Tracker` — one track per tag ID: *detected → bridged (at most ``max_bridge`` frames) → lost*,
  constant-velocity prediction, corner smoothing, and :meth:`Tracker.choose_pose`, which picks among the
  planar-ambiguity solutions the one whose rotation is closest to the previous frame's.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from . import _core

__all__ = ["OneEuroFilter", "Alignment", "align_tag", "align_param_docs", "Tracker", "choose_pose", "smooth_poses",
           "smoother_param_docs"]


def _docs(rows) -> dict:
    return {name: (default, doc) for name, default, doc in rows}


class OneEuroFilter:
    """One-Euro filter (Casiez et al. 2012) over an array of fixed shape.

    Parameters (defaults from the Rust core; ``OneEuroFilter.param_docs()`` lists them): ``min_cutoff``
    (Hz) sets the smoothing at rest, ``beta`` how fast the cutoff rises with speed (per unit/s),
    ``d_cutoff`` (Hz) the smoothing of the speed estimate. When the array's last axis has length 2 or 3
    and ``link_points`` is true (default), the rows are points: the cutoff follows the mean point speed,
    so a quad moves as a whole.
    """

    def __init__(self, link_points: bool = True, **params):
        # Validate now rather than at the first sample; the Rust core holds the defaults.
        self.params = dict(_core.OneEuro(params, 1).params())
        self.min_cutoff = self.params["min_cutoff"]
        self.beta = self.params["beta"]
        self.d_cutoff = self.params["d_cutoff"]
        self.link_points = link_points
        self._f = None
        self._shape = None

    @staticmethod
    def param_docs() -> dict:
        """{name: (default, doc)} of every parameter."""
        return _docs(_core.OneEuro.param_docs())

    def __call__(self, t: float, x) -> np.ndarray:
        """Filters sample ``x`` taken at time ``t`` (seconds, non-decreasing); returns the filtered array."""
        a = np.asarray(x, dtype=np.float64)
        if self._f is None:
            if a.size == 0:
                raise ValueError("cannot filter an empty array")
            group = a.shape[-1] if (a.ndim >= 2 and a.shape[-1] in (2, 3) and self.link_points) else 1
            self._f = _core.OneEuro(self.params, a.size, group, group > 1)
            self._shape = a.shape
        elif a.shape != self._shape:
            raise ValueError(f"filter was started on shape {self._shape}, got {a.shape}")
        out = self._f.filter(float(t), a.ravel().tolist())
        return np.asarray(out, dtype=np.float64).reshape(self._shape)

    def reset(self) -> None:
        """Forgets the past (the next sample passes through)."""
        if self._f is not None:
            self._f.reset()


@dataclasses.dataclass
class Alignment:
    corners: np.ndarray
    """(4, 2) corners of the tag in the new frame, TL, TR, BR, BL."""
    homography: np.ndarray
    """(3, 3) unit tag square → new image."""
    score: float
    """Normalised cross-correlation of the aligned patches, in [-1, 1]; ~1 = the same appearance."""
    coverage: float
    """Fraction of the template that fell inside the new frame."""
    iterations: int
    converged: bool


def _quad_list(q, name: str) -> list:
    a = np.asarray(q, dtype=np.float64)
    if a.shape != (4, 2):
        raise ValueError(f"{name} must have shape (4, 2), got {a.shape}")
    return a.tolist()


def align_tag(prev, prev_corners, next, init_corners=None, **params) -> Alignment:
    """Aligns the tag at ``prev_corners`` in frame ``prev`` to frame ``next``.

    ``init_corners``: a guess in ``next`` (e.g. a constant-velocity prediction; default the previous
    corners). Images: uint8 gray (H, W) or BGR (H, W, 3); ``prev`` may be a crop around the tag.
    Parameters (defaults from the Rust core, see :func:`align_param_docs`): ``margin`` (the template
    includes this fraction of the tag side around it: the paper's white border), ``template_size``
    (samples per side of the canonical template, at most), ``levels`` (pyramid levels, 0 = automatic),
    ``max_iters``, ``eps``.
    Raises ``tagsight.DegenerateError`` when the tag region is degenerate, flat or off the frame.
    """
    pc = _quad_list(prev_corners, "prev_corners")
    ic = pc if init_corners is None else _quad_list(init_corners, "init_corners")
    c, h, score, cov, it, conv = _core.align(prev, pc, next, ic, params)
    return Alignment(np.asarray(c, dtype=np.float64), np.asarray(h, dtype=np.float64), float(score),
                     float(cov), int(it), bool(conv))


def align_param_docs() -> dict:
    """{name: (default, doc)} of :func:`align_tag`'s parameters."""
    return _docs(_core.align_param_docs())


def choose_pose(previous_R, rotations, errors, **params) -> int:
    """Index of the pose to keep: among ``rotations`` whose reprojection error is at most
    ``max(ambiguity_ratio * best, best + ambiguity_px)``, the one closest (geodesic angle) to
    ``previous_R``; the lowest error when ``previous_R`` is None. ``params``: the :class:`Tracker`'s
    (``ambiguity_ratio``, ``ambiguity_px``; defaults from the Rust core)."""
    prev = None if previous_R is None else np.asarray(previous_R, dtype=np.float64).tolist()
    rots = [np.asarray(r, dtype=np.float64).tolist() for r in rotations]
    return int(_core.choose_pose(prev, rots, [float(e) for e in errors], params))


_FILTER_ALIASES = {"min_cutoff": "filter_min_cutoff", "beta": "filter_beta", "d_cutoff": "filter_d_cutoff"}


class Tracker:
    """Tracks of tag IDs across frames (state machine, prediction, smoothing, pose choice).

    Per frame: for each detected tag call :meth:`detected` (returns smoothed corners); for each live track
    not detected, try :func:`align_tag` from its :meth:`raw` corners and call :meth:`bridged` with the
    result (returns smoothed corners, or None once bridged ``max_bridge`` frames in a row) or
    :meth:`missed`; finally :meth:`prune`. Parameters by name, defaults from the Rust core
    (:meth:`param_docs`): ``smooth=False`` passes corners through unfiltered; ``max_bridge``;
    ``jump``: a detection farther than this many tag sides from the prediction restarts the track;
    ``filter_min_cutoff`` etc. (or ``min_cutoff``, ``beta``, ``d_cutoff``): the One-Euro smoothing.
    A lost track not yet pruned continues when detected again near its prediction.
    :class:`tagsight.ARPipeline` and :class:`tagsight.VideoDetector` do all this in one Rust session.
    """

    def __init__(self, **params):
        p = {_FILTER_ALIASES.get(k, k): v for k, v in params.items()}
        self._t = _core.Tracker(p)
        self.params = dict(self._t.params())
        self.max_bridge = int(self.params["max_bridge"])

    @staticmethod
    def param_docs() -> dict:
        """{name: (default, doc)} of every parameter (``min_cutoff``, ``beta``, ``d_cutoff`` are accepted
        for ``filter_min_cutoff``, ... )."""
        return _docs(_core.Tracker.param_docs())

    def detected(self, tag_id: int, t: float, corners) -> np.ndarray:
        return np.asarray(self._t.detected(int(tag_id), float(t), _quad_list(corners, "corners")))

    def bridged(self, tag_id: int, t: float, corners) -> np.ndarray | None:
        r = self._t.bridged(int(tag_id), float(t), _quad_list(corners, "corners"))
        return None if r is None else np.asarray(r)

    def missed(self, tag_id: int) -> None:
        self._t.missed(int(tag_id))

    def prune(self) -> None:
        """Drops lost tracks."""
        self._t.prune()

    def reset(self) -> None:
        self._t.reset()

    def ids(self) -> list[int]:
        """IDs of the live (detected or bridged) tracks."""
        return list(self._t.ids())

    def __contains__(self, tag_id: int) -> bool:
        return self._t.has(int(tag_id))

    def state(self, tag_id: int) -> str:
        """"detected", "bridged" or "lost"."""
        return self._t.state(int(tag_id))

    def predict(self, tag_id: int, t: float) -> np.ndarray:
        """Constant-velocity prediction of the raw corners at time ``t``."""
        return np.asarray(self._t.predict(int(tag_id), float(t)))

    def raw(self, tag_id: int) -> np.ndarray:
        """Last measured (unsmoothed) corners."""
        return np.asarray(self._t.raw(int(tag_id)))

    def corners(self, tag_id: int) -> np.ndarray:
        """Last output (smoothed) corners."""
        return np.asarray(self._t.corners(int(tag_id)))

    def time(self, tag_id: int) -> float:
        return self._t.time(int(tag_id))

    def bridged_count(self, tag_id: int) -> int:
        return self._t.bridged_count(int(tag_id))

    def rotation(self, tag_id: int) -> np.ndarray | None:
        r = self._t.rotation(int(tag_id))
        return None if r is None else np.asarray(r)

    def choose_pose(self, tag_id: int, rotations, errors) -> int:
        """Index of the pose to keep for this track (see :func:`choose_pose`); remembered for the next frame."""
        rots = [np.asarray(r, dtype=np.float64).tolist() for r in rotations]
        return int(self._t.choose_pose(int(tag_id), rots, [float(e) for e in errors]))


def smoother_param_docs() -> dict:
    """{name: (default, doc)} of :func:`smooth_poses`'s parameters."""
    return _docs(_core.smoother_param_docs())


def _samples(recs) -> dict:
    """{(family, id): (record index, candidates for smooth_track)} of one frame's records
    with a pose (IDs seen twice in the frame are left out)."""
    keys = [(r.get("family", "course"), r["id"]) for r in recs]
    out = {}
    for j, (r, k) in enumerate(zip(recs, keys)):
        p = r.get("_pose")
        if p is None or keys.count(k) != 1:
            continue
        c = [(p.R.tolist(), p.t.tolist(), 0.0)]
        if p.alternative is not None:
            llr = p.log_likelihood_ratio
            if llr is None:  # no corner noise (bridged): from the RMS errors at 0.3 px
                e0, e1 = p.reprojection_error or 0.0, p.alternative.reprojection_error or 0.0
                llr = 4 * (e1 ** 2 - e0 ** 2) / (2 * 0.3 ** 2)
            c.append((p.alternative.R.tolist(), p.alternative.t.tolist(), -float(np.clip(llr, -20, 20))))
        out[k] = (j, c)
    return out


def smooth_poses(frames, K, tag_size: float = 1.0, dist=None, max_gap: int = 10, only=None, samples=None,
                 **params) -> list:
    """The offline smoother (``tagsight::track::smooth_track``) over the records of a whole video.

    ``frames``: ``[(time, records)]`` as :meth:`tagsight.ARPipeline.process` returns them frame by frame
    (records with ``family``, ``id``, ``corners`` and ``_pose``). Each tag's frames form a track (split
    where it is missing more than ``max_gap`` frames; frames where two tags share one ID are left as they
    are). Per track: the branch of the planar ambiguity is chosen over the whole track (a Viterbi pass over
    each frame's two solutions, weighed by the corners' log-likelihood ratio against the rotation change
    between frames), then the poses are smoothed forward and backward (Kalman + RTS, no lag), outliers
    dropped. Frames inside a gap get a pose from both sides: a record with ``state="interpolated"`` and
    the tag's corners projected from it. Returns a new list of the same form; smoothed records have
    ``smoothed=True``. ``only``: the frame indices whose records are wanted (the others are returned as
    given; a fixed-lag user wants one); ``samples``: the frames' ``_samples`` when already computed.
    Parameters by name (:func:`smoother_param_docs`)."""
    from .ar import make_record, pose_record
    from .geometry import Pose, _dist, project, tag_object_points

    K = np.asarray(K, dtype=np.float64)
    dist = _dist(dist)
    want = range(len(frames)) if only is None else only
    out = [(float(t), [dict(r) for r in recs] if i in want else recs) for i, (t, recs) in enumerate(frames)]
    per_frame = samples if samples is not None else [_samples(recs) for _, recs in frames]
    tracks: dict = {}
    for i, smp in enumerate(per_frame):
        for k in smp:
            tracks.setdefault(k, []).append(i)
    obj = np.asarray(tag_object_points(tag_size), dtype=np.float64)  # (4, 3), z = 0
    for key, items in tracks.items():
        segs, cur = [], [items[0]]
        for a, b in zip(items, items[1:]):
            if b - a > max_gap + 1:
                segs.append(cur)
                cur = []
            cur.append(b)
        segs.append(cur)
        for seg in segs:
            if len(seg) < 3 or not any(seg[0] <= i <= seg[-1] for i in want):
                continue
            frames_i = list(range(seg[0], seg[-1] + 1))
            times = [out[i][0] for i in frames_i]
            cands = [per_frame[i][key][1] if key in per_frame[i] else [] for i in frames_i]
            sm = _core.smooth_track(times, cands, [None] * len(times), K, dist, float(tag_size), params)
            for i, (R, t) in zip(frames_i, sm):
                if i not in want:
                    continue
                pose = Pose(np.asarray(R), np.asarray(t), K=K)
                smp = per_frame[i].get(key)
                if smp is not None:
                    out[i][1][smp[0]].update(_pose=pose, pose=pose_record(pose), smoothed=True)
                else:
                    corners = project(obj, K, pose.R, pose.t, dist)
                    out[i][1].append(make_record(key[0], key[1], corners, None, pose, True, "interpolated",
                                                 smoothed=True))
    return out
