"""Marker families: the course tag, AprilTag 3's families and OpenCV's ArUco dictionaries.

A family is data (the Rust core's ``tagsight::family``): a layout of cells (black, white, data bits,
cells outside the marker's shape), the square the detector finds in it, and a codebook, one code per ID.
The built-in families come from their published definitions (see docs/families.md and
``tools/gen_families.py``); :func:`load_dictionary` reads a user's dictionary in the YAML format
``cv2.aruco.Dictionary.writeDictionary`` writes.

    >>> import tagsight.family as tf
    >>> tf.families()[:3]
    ['course', 'tag36h11', 'tag25h9']
    >>> tf.family("DICT_APRILTAG_36h11").name
    'tag36h11'
    >>> tf.pattern("tag36h11", 0).shape        # cells 0/255 incl. the white quiet zone
    (10, 10)

Conventions: cells ``[row, col]`` of the upright marker, row 0 at the top; a rotation is a number of
quarter turns clockwise, as the image of the marker rotates; white = 1 (255 in patterns).

:class:`Family` attributes: ``name``, ``aliases``, ``size`` (cells per side of the layout),
``quad_offset`` and ``quad_cells`` (the detected square in cells: its outer edge is the marker's corners,
its side the ``tag_size`` of a pose), ``reversed`` (the detected square is light on a dark surround),
``nbits``, ``ncodes``, ``codes`` (uint64), ``min_hamming``, ``symmetric`` (IDs equal to one of their own
rotations), ``max_correction``, ``source``, ``licence``, ``quiet_zone``, ``layout`` (int8: 0 black,
1 white, 2 data bit, -1 outside the shape), ``bit_cells``; methods ``cells(id, rotation=0)`` (int8: 1
white, 0 black, -1 outside), ``pattern(id, rotation=0)`` and ``rotated_code(code, rotation)``.
"""

from __future__ import annotations

import operator
import os
import re

import numpy as np

from . import _core
from ._core import Family

__all__ = ["Family", "families", "family", "pattern", "load_dictionary"]


def families() -> list[str]:
    """The canonical names of the built-in families: the course tag, AprilTag 3's, OpenCV's ArUco."""
    return list(_core.family_names())


def family(name) -> Family:
    """The built-in family called ``name`` (case-insensitive; OpenCV's names such as ``"DICT_4X4_50"``
    or ``"DICT_APRILTAG_36h11"`` work too), or ``name`` itself when it is a :class:`Family`.

    An unknown name raises ``ValueError`` listing the known ones."""
    if not isinstance(name, (str, Family)):
        raise TypeError(f"family must be a name (str) or a tagsight Family, not {type(name).__name__}")
    return _core.family(name)


def _int(value, what: str) -> int:
    if isinstance(value, bool):
        raise TypeError(f"{what} must be an integer, not bool")
    try:
        return operator.index(value)
    except TypeError:
        raise TypeError(f"{what} must be an integer, not {type(value).__name__}") from None


def pattern(family_, id, rotation: int = 0) -> np.ndarray:  # noqa: A002 - `id` is the domain's word
    """The printable pattern of marker ``id`` of ``family_`` (a name or a :class:`Family`) turned
    ``rotation`` quarter turns clockwise: uint8 (n, n) cells, 0 black, 255 white, including the white
    quiet zone a printed marker needs (cells outside the marker's shape are white).

    Scale it up with ``np.kron(p, np.ones((k, k), np.uint8))`` for k pixels per cell."""
    fam = family(family_)
    return fam.pattern(_int(id, "id"), _int(rotation, "rotation"))


# ---------------------------------------------------------------------------------------------- YAML

_KEY = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s*:\s*(.*?)\s*$")
_MARKER = re.compile(r"^marker_(\d+)$")


def _unquote(v: str) -> str:
    if len(v) >= 2 and v[0] == v[-1] and v[0] in "\"'":
        return v[1:-1]
    return v


def load_dictionary(path, name: str | None = None, border_bits: int = 1) -> Family:
    """Reads a dictionary written by OpenCV's ``cv2.aruco.Dictionary.writeDictionary`` (YAML):

    .. code-block:: yaml

        %YAML:1.0
        nmarkers: 35
        markersize: 6
        maxCorrectionBits: 1        # optional
        marker_0: "101011111011111001001001101100000000"
        ...

    Each ``marker_i`` is ``markersize``² characters 0/1, row-major from the top-left cell, 1 = white (as
    OpenCV reads them). The markers get a black border ``border_bits`` cells wide (OpenCV's
    ``generateImageMarker`` default, 1). ``name`` defaults to the file's stem. Keys OpenCV does not read
    are ignored, as OpenCV does.

    Errors (``ValueError``) name the file and the line: a line that is not ``key: value``, a value out of
    range or malformed, a marker missing or given twice, two markers equal up to rotation."""
    path = os.fspath(path)
    with open(path, encoding="utf-8") as fh:
        text = fh.read()
    border_bits = _int(border_bits, "border_bits")
    where = {}  # key -> line
    values = {}
    markers = {}  # id -> (bits, line)
    for no, raw in enumerate(text.splitlines(), 1):
        line = re.sub(r"(^|\s)#.*$", "", raw).rstrip()  # a YAML comment
        s = line.strip()
        if not s or s.startswith("%") or s in ("---", "..."):
            continue
        if raw[:1].isspace():
            raise ValueError(f"{path}:{no}: unexpected indented line {s!r} (the dictionary format is flat "
                             f"'key: value' lines)")
        m = _KEY.match(s)
        if not m:
            raise ValueError(f"{path}:{no}: expected 'key: value', found {s!r}")
        key, val = m.group(1), _unquote(m.group(2))
        mm = _MARKER.match(key)
        if mm:
            i = int(mm.group(1))
            if i in markers:
                raise ValueError(f"{path}:{no}: marker_{i} given twice (first on line {markers[i][1]})")
            markers[i] = (val, no)
            continue
        if key in values:
            raise ValueError(f"{path}:{no}: {key} given twice (first on line {where[key]})")
        values[key], where[key] = val, no

    def number(key: str, lo: int, hi: int, required: bool = True):
        if key not in values:
            if required:
                raise ValueError(f"{path}: no '{key}:' line (an OpenCV dictionary has nmarkers, markersize "
                                 f"and marker_0, marker_1, ...)")
            return None
        v = values[key]
        if not re.fullmatch(r"[+]?\d+", v) or not lo <= int(v) <= hi:
            raise ValueError(f"{path}:{where[key]}: {key} must be an integer in {lo}..{hi}, found {v!r}")
        return int(v)

    nmarkers = number("nmarkers", 1, 1 << 20)
    msize = number("markersize", 1, 8)
    maxcorr = number("maxCorrectionBits", 0, msize * msize, required=False)
    nbits = msize * msize
    codes = []
    for i in range(nmarkers):
        if i not in markers:
            raise ValueError(f"{path}:{where['nmarkers']}: nmarkers is {nmarkers} but there is no marker_{i}")
        bits, no = markers[i]
        if len(bits) != nbits or set(bits) - {"0", "1"}:
            raise ValueError(f"{path}:{no}: marker_{i} must be {nbits} characters 0/1 (markersize {msize}), "
                             f"found {bits!r}")
        codes.append(int(bits, 2))
    extra = sorted(i for i in markers if i >= nmarkers)
    if extra:
        raise ValueError(f"{path}:{markers[extra[0]][1]}: marker_{extra[0]} but nmarkers is {nmarkers}")
    if name is None:
        name = re.sub(r"\s+", "_", os.path.splitext(os.path.basename(path))[0].strip().lower()) or "custom"
    try:
        return _core.family_custom(name, msize, border_bits, codes, maxcorr)
    except ValueError as e:
        msg = str(e)
        m = re.search(r"markers (\d+) and (\d+)", msg)
        if m:
            a, b = int(m.group(1)), int(m.group(2))
            raise ValueError(f"{path}:{markers[b][1]}: {msg} (marker_{a} on line {markers[a][1]})") from None
        raise ValueError(f"{path}: {msg}") from None
