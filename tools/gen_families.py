#!/usr/bin/env python3
"""Writes tagsight's marker-family data files (crates/tagsight/data/families/*.txt) from the published
definitions, and checks every one of them.

Sources (data carried over, with attribution, into each file's header):

* ArUco dictionaries and OpenCV's AprilTag dictionaries: OpenCV itself
  (``cv2.aruco.getPredefinedDictionary(...).bytesList``; OpenCV's source is their published definition).
* AprilTag 3 families: the ``tag*.c`` files of github:AprilRobotics/apriltag (codes, bit_x/bit_y,
  width_at_border, total_width, reversed_border), plus the layout strings of
  github:AprilRobotics/apriltag-generation for the cells outside a circular tag's shape ('x').
* The course tag: the rules of crates/tagsight/src/tag.rs, re-implemented here.

Checks (the run fails on any):

* every ID of every family rendered from the data written equals ``cv2.aruco.generateImageMarker``
  bit for bit, where OpenCV has the family (OpenCV draws AprilTag's 16h5/25h9/36h11 rotated by 180°:
  the check compares with the 180° rotation of our upright pattern; see docs/families.md);
* the families OpenCV lacks (tagCircle21h7, tagStandard41h12, tagStandard52h13): rendered markers are
  detected by AprilTag 3 (pupil_apriltags) with the right ID, no bit corrected, and corners on our quad;
  every ID of the first two, ``--sample-52h13`` IDs of the third (all with ``--sample-52h13 0``);
* with ``--apriltag-imgs``: every ID of every AprilTag family equals AprilTag's published PNG
  (github:AprilRobotics/apriltag-imgs), transparent pixels being our 'x' cells;
* the minimum Hamming distance over all pairs of codes and all their rotations is recomputed and, for
  AprilTag families, is at least the family's published h;
* the files written parse back to the same family.

Usage (from the project root, with the dev venv):

    .venv/bin/python tools/gen_families.py --apriltag PATH --apriltag-generation PATH [--apriltag-imgs PATH]
    .venv/bin/python tools/gen_families.py --check          # check the committed files, write nothing

PATH is a clone or a bare git directory of the repository. See tools/README.md.
"""

from __future__ import annotations

import argparse
import pathlib
import re
import subprocess
import sys
import time
from dataclasses import dataclass, field

import numpy as np

ROOT = pathlib.Path(__file__).resolve().parents[1]
OUT_DIR = ROOT / "crates" / "tagsight" / "data" / "families"
FORMAT = "tagsight-family 1"

APRILTAG_LICENCE = ("BSD-2-Clause, Copyright (C) 2013-2016 The Regents of The University of Michigan "
                    "(AprilRobotics/apriltag LICENSE.md)")
OPENCV_LICENCE = "Apache-2.0 (OpenCV, opencv/opencv_contrib modules/aruco; moved to opencv/opencv objdetect)"

# tagsight name, OpenCV constant.
ARUCO = [(f"aruco_{n}x{n}_{k}", f"DICT_{n}X{n}_{k}") for n in (4, 5, 6, 7) for k in (50, 100, 250, 1000)]
ARUCO += [("aruco_original", "DICT_ARUCO_ORIGINAL"), ("aruco_mip_36h12", "DICT_ARUCO_MIP_36h12")]

# tagsight name, AprilTag C name, OpenCV constant or None, published h.
APRILTAG = [
    ("tag16h5", "tag16h5", "DICT_APRILTAG_16h5"),
    ("tag25h9", "tag25h9", "DICT_APRILTAG_25h9"),
    ("tag36h11", "tag36h11", "DICT_APRILTAG_36h11"),
    ("tagcircle21h7", "tagCircle21h7", None),
    ("tagstandard41h12", "tagStandard41h12", None),
    ("tagstandard52h13", "tagStandard52h13", None),
]
# The layout class apriltag-generation uses for the non-classic families (TagXxx.java's createFromString).
GENERATION_JAVA = {"tagCircle21h7": "TagCircle21h7", "tagStandard41h12": "TagStandard41h12",
                   "tagStandard52h13": "TagStandard52h13"}
# AprilTag 3's default number of corrected bits (apriltag.h, apriltag_detector_add_family).
APRILTAG_DEFAULT_BITS = 2


@dataclass
class Family:
    """A family as written to its data file. Layout: rows of b (black), w (white), d (data bit),
    x (outside the marker's shape); bits[i] = (row, col) of code bit i, bit 0 the most significant."""

    name: str
    layout: list[str]
    quad: tuple[int, int]
    reversed: bool
    bits: list[tuple[int, int]]
    codes: list[int]
    max_correction: int
    source: list[str]
    licence: str
    aliases: list[str] = field(default_factory=list)
    checks: list[str] = field(default_factory=list)
    min_hamming: int | None = None
    symmetric: list[int] = field(default_factory=list)

    @property
    def size(self) -> int:
        return len(self.layout)

    @property
    def nbits(self) -> int:
        return len(self.bits)


# ---------------------------------------------------------------------------------------------- render


def render_cells(fam: Family, idx: int, rotation: int = 0) -> np.ndarray:
    """The layout of code `idx` as a size x size int8 array: 1 white, 0 black, -1 'x'; rotated by
    `rotation` quarter turns clockwise (as the image of the tag rotates)."""
    n = fam.size
    g = np.zeros((n, n), np.int8)
    for r, row in enumerate(fam.layout):
        for c, ch in enumerate(row):
            g[r, c] = {"b": 0, "w": 1, "x": -1, "d": 0}[ch]
    code = fam.codes[idx]
    for i, (r, c) in enumerate(fam.bits):
        g[r, c] = (code >> (fam.nbits - 1 - i)) & 1
    return np.rot90(g, -rotation).copy()


def rotation_permutations(fam: Family) -> list[np.ndarray]:
    """perm[k][i] = the bit index whose cell bit i's cell moves to under k clockwise quarter turns."""
    n = fam.size
    where = {rc: i for i, rc in enumerate(fam.bits)}
    perms = []
    for k in range(4):
        p = np.empty(fam.nbits, np.int64)
        for i, (r, c) in enumerate(fam.bits):
            for _ in range(k):  # clockwise: (r, c) -> (c, n-1-r)
                r, c = c, n - 1 - r
            if (r, c) not in where:
                raise SystemExit(f"{fam.name}: the data cells are not symmetric under rotation")
            p[i] = where[(r, c)]
        perms.append(p)
    return perms


def rotated_codes(fam: Family, codes: np.ndarray, k: int) -> np.ndarray:
    """The codes read in upright bit order from the markers rotated k quarter turns clockwise."""
    perm = rotation_permutations(fam)[k]
    nb = fam.nbits
    out = np.zeros_like(codes)
    for i in range(nb):
        bit = (codes >> np.uint64(nb - 1 - i)) & np.uint64(1)
        out |= bit << np.uint64(nb - 1 - int(perm[i]))
    return out


def min_hamming(fam: Family) -> tuple[int, list[int]]:
    """Minimum distance over all pairs of codes under all rotations, and of each code to its own
    rotations (numpy; an independent implementation from the Rust one that the tests run).

    A code equal to one of its own rotations (ARUCO_ORIGINAL's ID 1023, symmetric under 180 degrees)
    would make it 0: such IDs are returned apart (their orientation cannot be read) and their distance
    to their own rotations is left out; their distances to the other codes count."""
    codes = np.array(fam.codes, np.uint64)
    rots = [rotated_codes(fam, codes, k) for k in range(4)]
    best = fam.nbits
    symmetric = sorted({int(i) for k in (1, 2, 3) for i in np.nonzero(codes == rots[k])[0]})
    asym = np.ones(len(codes), bool)
    asym[symmetric] = False
    for k in (1, 2, 3):
        if asym.any():
            best = min(best, int(np.bitwise_count(codes[asym] ^ rots[k][asym]).min()))
    n = len(codes)
    allrot = np.stack(rots)  # (4, n)
    for i in range(n - 1):
        d = int(np.bitwise_count(allrot[:, i + 1:] ^ codes[i]).min())
        if d < best:
            best = d
    return best, symmetric


# ---------------------------------------------------------------------------------------------- sources


def read_repo_file(repo: pathlib.Path, path: str) -> str:
    """A file of a clone (work tree) or of a bare git directory (HEAD)."""
    if (repo / path).is_file():
        return (repo / path).read_text()
    return subprocess.run(["git", "--git-dir", str(repo), "show", f"HEAD:{path}"], check=True,
                          capture_output=True, text=True).stdout


def repo_commit(repo: pathlib.Path) -> str:
    gd = repo / ".git" if (repo / ".git").exists() else repo
    return subprocess.run(["git", "--git-dir", str(gd), "rev-parse", "HEAD"], check=True, capture_output=True,
                          text=True).stdout.strip()


def course_family() -> Family:
    """The course tag (tag.rs): 8x8, a 2-cell black border; the inner 4x4 are the data bits (row-major,
    bit 0 = its top-left cell): orientation corners black except the bottom-right one, the 8 edge cells
    white, the 2x2 ID white = 1 read clockwise from the top-left cell (LSB) to the bottom-left (MSB)."""
    layout = ["b" * 8, "b" * 8] + ["bb" + "d" * 4 + "bb" for _ in range(4)] + ["b" * 8, "b" * 8]
    bits = [(r, c) for r in range(2, 6) for c in range(2, 6)]
    ring = [(2, 3), (2, 4), (3, 5), (4, 5), (5, 4), (5, 3), (4, 2), (3, 2)]
    id_cells = [(3, 3), (3, 4), (4, 4), (4, 3)]
    codes = []
    for ident in range(16):
        white = set(ring) | {(5, 5)} | {rc for b, rc in enumerate(id_cells) if (ident >> b) & 1}
        codes.append(sum(1 << (15 - i) for i, rc in enumerate(bits) if rc in white))
    return Family(
        name="course", layout=layout, quad=(0, 8), reversed=False, bits=bits, codes=codes, max_correction=0,
        source=["the course AR tag (README; crates/tagsight/src/tag.rs): codes generated from tag.rs's rules",
                "by tools/gen_families.py; code bit i = inner 4x4 cell i row-major (white = 1)"],
        licence="MIT (tagsight)", aliases=["artag", "course_artag"])


def aruco_family(cv2, name: str, const: str) -> Family:
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, const))
    m = d.markerSize
    n = m + 2
    layout = ["b" * n] + ["b" + "d" * m + "b" for _ in range(m)] + ["b" * n]
    bits = [(1 + r, 1 + c) for r in range(m) for c in range(m)]
    codes = []
    for i in range(d.bytesList.shape[0]):
        b = cv2.aruco.Dictionary.getBitsFromByteList(d.bytesList[i:i + 1], m).ravel()
        codes.append(int("".join(str(int(v)) for v in b), 2))
    aliases = [const.lower()] + ([name[len("aruco_"):]] if name[len("aruco_")].isdigit() else [])
    return Family(
        name=name, layout=layout, quad=(0, n), reversed=False, bits=bits, codes=codes,
        max_correction=int(d.maxCorrectionBits),
        source=[f"OpenCV {cv2.__version__} cv2.aruco.getPredefinedDictionary({const}).bytesList (rotation 0);",
                "code bit i = cell i of the marker's inner grid row-major (white = 1), as OpenCV's",
                "Dictionary::getBitsFromByteList; max_correction = OpenCV's maxCorrectionBits"],
        licence=OPENCV_LICENCE, aliases=aliases)


def apriltag_family(src: pathlib.Path, gen: pathlib.Path, name: str, cname: str, cv_const: str | None) -> Family:
    text = read_repo_file(src, f"{cname}.c")

    def scalar(field_name: str) -> str:
        m = re.search(rf"tf->{field_name}\s*=\s*([^;]+);", text)
        if not m:
            raise SystemExit(f"{cname}.c: no tf->{field_name}")
        return m.group(1).strip()

    m = re.search(r"codedata\[(\d+)\]\s*=\s*\{(.*?)\};", text, re.S)
    codes = [int(v, 16) for v in re.findall(r"0x([0-9a-fA-F]+)UL", m.group(2))]
    ncodes, nbits, h = int(scalar("ncodes")), int(scalar("nbits")), int(scalar("h"))
    wab, total = int(scalar("width_at_border")), int(scalar("total_width"))
    rev = scalar("reversed_border") == "true"
    if len(codes) != ncodes or int(m.group(1)) != ncodes:
        raise SystemExit(f"{cname}.c: {len(codes)} codes read, ncodes = {ncodes}")
    bx = {int(i): int(v) for i, v in re.findall(r"bit_x\[(\d+)\]\s*=\s*(-?\d+);", text)}
    by = {int(i): int(v) for i, v in re.findall(r"bit_y\[(\d+)\]\s*=\s*(-?\d+);", text)}
    if sorted(bx) != list(range(nbits)) or sorted(by) != list(range(nbits)):
        raise SystemExit(f"{cname}.c: bit_x/bit_y do not cover 0..{nbits}")
    if scalar("name") != f'strdup("{cname}")':
        raise SystemExit(f"{cname}.c: name is {scalar('name')}")
    # apriltag_to_image: black, a 1-cell white ring of side width_at_border (+2 unless reversed), the
    # bits at (bit_y, bit_x) + (total_width - width_at_border)/2, white = 1.
    grid = [["b"] * total for _ in range(total)]
    wbw = wab + (0 if rev else 2)
    ws = (total - wbw) // 2
    for i in range(wbw):
        for r, c in ((ws, ws + i), (ws + wbw - 1, ws + i), (ws + i, ws), (ws + i, ws + wbw - 1)):
            grid[r][c] = "w"
    off = (total - wab) // 2
    bits = [(by[i] + off, bx[i] + off) for i in range(nbits)]
    for r, c in bits:
        if grid[r][c] != "b":
            raise SystemExit(f"{cname}.c: bit at ({r}, {c}) on the white ring")
        grid[r][c] = "d"
    layout = ["".join(row) for row in grid]
    source = [f"AprilRobotics/apriltag {cname}.c @ {repo_commit(src)}: codedata, bit_x/bit_y, width_at_border,",
              "total_width, reversed_border (layout as apriltag_to_image draws it)"]
    if cname in GENERATION_JAVA:
        # The shape's 'x' cells: apriltag-generation's layout string (d/b/w/x) for this family, which must
        # agree with the C file on every other cell.
        java = read_repo_file(gen, f"src/april/tag/{GENERATION_JAVA[cname]}.java")
        ls = re.search(r'createFromString\("\w*",\s*"([bwdx]+)"\)', java).group(1)
        if len(ls) != total * total:
            raise SystemExit(f"{GENERATION_JAVA[cname]}.java: layout of {len(ls)} cells, total_width {total}")
        rows = [ls[i * total:(i + 1) * total] for i in range(total)]
        for r in range(total):
            for c in range(total):
                want = "b" if rows[r][c] == "x" else rows[r][c]
                if want != layout[r][c]:
                    raise SystemExit(f"{cname}: apriltag-generation layout differs from the C file at ({r}, {c})")
        layout = rows
        source.append(f"AprilRobotics/apriltag-generation src/april/tag/{GENERATION_JAVA[cname]}.java @ "
                      f"{repo_commit(gen)}: layout string (the 'x' cells)")
    aliases = []
    if cv_const:
        aliases += [cv_const.lower(), "apriltag_" + name[3:]]
    fam = Family(name=name, layout=layout, quad=(off, wab), reversed=rev, bits=bits, codes=codes,
                 max_correction=min(APRILTAG_DEFAULT_BITS, (h - 1) // 2), source=source, licence=APRILTAG_LICENCE,
                 aliases=aliases)
    fam.published_h = h  # type: ignore[attr-defined]
    fam.cname = cname  # type: ignore[attr-defined]
    return fam


# ---------------------------------------------------------------------------------------------- files


def write_family(fam: Family, path: pathlib.Path) -> None:
    hexw = (fam.nbits + 3) // 4
    lines = [
        "# tagsight marker family, written by tools/gen_families.py: do not edit, regenerate (tools/README.md).",
        "# layout: b black, w white, d data bit, x outside the marker's shape; bits: row col of code bit i,",
        "# bit 0 the most significant; codes: hex, one per ID, white = 1, upright.",
        f"format: {FORMAT}",
        f"name: {fam.name}",
        f"aliases: {' '.join(fam.aliases)}" if fam.aliases else "aliases:",
        f"size: {fam.size}",
        f"quad: {fam.quad[0]} {fam.quad[1]}",
        f"reversed: {'true' if fam.reversed else 'false'}",
        f"nbits: {fam.nbits}",
        f"ncodes: {len(fam.codes)}",
        f"min_hamming: {fam.min_hamming}",
        f"symmetric: {' '.join(map(str, fam.symmetric))}" if fam.symmetric else "symmetric:",
        f"max_correction: {fam.max_correction}",
        *[f"source: {s}" for s in fam.source],
        f"licence: {fam.licence}",
        *[f"check: {c}" for c in fam.checks],
        "layout:",
        *fam.layout,
        "bits:",
        *[f"{r} {c}" for r, c in fam.bits],
        "codes:",
        *[f"{c:0{hexw}x}" for c in fam.codes],
    ]
    path.write_text("\n".join(lines) + "\n")


def read_family(path: pathlib.Path) -> Family:
    """Parses a data file (the generator's own reader, to check what it wrote and the --check mode)."""
    head: dict[str, list[str]] = {}
    section = None
    layout, bits, codes = [], [], []
    for no, line in enumerate(path.read_text().splitlines(), 1):
        if not line or line.startswith("#"):
            continue
        if line in ("layout:", "bits:", "codes:"):
            section = line[:-1]
            continue
        if section is None:
            k, _, v = line.partition(":")
            head.setdefault(k.strip(), []).append(v.strip())
        elif section == "layout":
            layout.append(line)
        elif section == "bits":
            r, c = line.split()
            bits.append((int(r), int(c)))
        else:
            codes.append(int(line, 16))
    fam = Family(name=head["name"][0], layout=layout, quad=tuple(int(v) for v in head["quad"][0].split()),
                 reversed=head["reversed"][0] == "true", bits=bits, codes=codes,
                 max_correction=int(head["max_correction"][0]), source=head.get("source", []),
                 licence=head["licence"][0], aliases=head["aliases"][0].split(), checks=head.get("check", []),
                 min_hamming=int(head["min_hamming"][0]), symmetric=[int(v) for v in head["symmetric"][0].split()])
    for k, want in (("size", fam.size), ("nbits", fam.nbits), ("ncodes", len(codes))):
        if int(head[k][0]) != want:
            raise SystemExit(f"{path}: {k} {head[k][0]} but {want} read")
    return fam


# ---------------------------------------------------------------------------------------------- checks


def check_opencv(cv2, fam: Family, const: str, rotation: int) -> str:
    """Every ID rendered from our data (rotated `rotation` quarter turns) equals generateImageMarker."""
    d = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, const))
    if d.bytesList.shape[0] != len(fam.codes):
        raise SystemExit(f"{fam.name}: {len(fam.codes)} codes, OpenCV's {const} has {d.bytesList.shape[0]}")
    q0, qn = fam.quad
    k = 3  # pixels per cell, sampled at cell centres
    for i in range(len(fam.codes)):
        ours = render_cells(fam, i, rotation)[q0:q0 + qn, q0:q0 + qn]
        img = cv2.aruco.generateImageMarker(d, i, qn * k, borderBits=(qn - d.markerSize) // 2)
        cells = img[k // 2::k, k // 2::k]
        if not np.array_equal(np.kron(cells, np.ones((k, k), np.uint8)), img):
            raise SystemExit(f"{fam.name} id {i}: OpenCV's image is not {qn}x{qn} uniform cells")
        if not np.array_equal(ours.astype(np.int32) * 255, cells):
            raise SystemExit(f"{fam.name} id {i}: our pattern differs from OpenCV's generateImageMarker({const})")
    turn = "" if rotation == 0 else f" after rotating ours by {rotation * 90} degrees"
    return (f"all {len(fam.codes)} IDs rendered equal OpenCV {cv2.__version__} "
            f"generateImageMarker({const}) bit for bit{turn}")


def apriltag_detector_for(cname: str):
    """An AprilTag 3 detector (pupil_apriltags) for `cname` that corrects no bits (a clean render must
    decode exactly; and 52h13 with 2 bits would need gigabytes of tables)."""
    import ctypes

    sys.path.insert(0, str(ROOT / "bench"))
    from peers import apriltag_detector

    det = apriltag_detector(families="tag16h5", quad_decimate=1.0, refine_edges=1, decode_sharpening=0.25)
    lib = det.libc
    lib.apriltag_detector_clear_families.restype = None
    lib.apriltag_detector_clear_families(det.tag_detector_ptr)
    create = getattr(lib, f"{cname}_create")
    create.restype = type(det.tag_families["tag16h5"])
    tf = create()
    lib.apriltag_detector_add_family_bits.restype = None
    lib.apriltag_detector_add_family_bits(det.tag_detector_ptr, tf, ctypes.c_int(0))
    det.tag_families[cname] = tf
    return det


def marker_image(fam: Family, idx: int, rotation: int, px: int, pad: int) -> np.ndarray:
    """The marker at `px` pixels per cell ('x' cells white) with `pad` white cells around it."""
    g = render_cells(fam, idx, rotation)
    g = np.where(g < 0, 1, g).astype(np.uint8) * 255
    g = np.pad(g, pad, constant_values=255)
    return np.kron(g, np.ones((px, px), np.uint8))


def check_apriltag_detects(fam: Family, ids: list[int]) -> str:
    """AprilTag 3 detects our rendered markers: right ID, 0 bits corrected, corners on our quad (in
    AprilTag's order BL, BR, TR, TL and pixel-corner origin), in all four rotations."""
    cname = fam.cname  # type: ignore[attr-defined]
    det = apriltag_detector_for(cname)
    px, pad = 12, 2
    q0, qn = fam.quad
    worst = 0.0
    for i in ids:
        for rot in range(4):
            img = marker_image(fam, i, rot, px, pad)
            found = det.detect(img)
            if len(found) != 1 or found[0].tag_id != i or found[0].hamming != 0:
                raise SystemExit(f"{fam.name} id {i} rotation {rot}: AprilTag found "
                                 f"{[(f.tag_id, f.hamming) for f in found]}")
            # Our corners TL, TR, BR, BL of the upright tag, in pixel-corner coordinates of this image.
            a, b = (pad + q0) * px, (pad + q0 + qn) * px
            ours = np.array([[a, a], [b, a], [b, b], [a, b]], float)
            n = img.shape[0]
            for _ in range(rot):  # the image turned clockwise: (x, y) -> (n - y, x)
                ours = np.stack([n - ours[:, 1], ours[:, 0]], axis=1)
            april = found[0].corners[[3, 2, 1, 0]]
            worst = max(worst, float(np.abs(april - ours).max()))
    if worst > 0.5:
        raise SystemExit(f"{fam.name}: AprilTag's corners {worst:.2f} px off our quad")
    what = f"all {len(ids)} IDs" if len(ids) == len(fam.codes) else f"{len(ids)} IDs (every {len(fam.codes) // len(ids)}th)"
    return (f"{what} rendered (12 px/cell, 4 rotations) detected by AprilTag 3 (pupil_apriltags, 0 bits "
            f"corrected) with the right ID; its corners within {worst:.2f} px of our quad")


def check_apriltag_imgs(imgs: pathlib.Path, fam: Family) -> str:
    """Every ID equals AprilTag's published image (apriltag-imgs; transparent pixels = our 'x')."""
    import io

    from PIL import Image

    cname = fam.cname  # type: ignore[attr-defined]
    m = re.match(r"tag(?:Circle|Standard)?(\d+)h(\d+)", cname)
    prefix = f"tag{m.group(1)}_{int(m.group(2)):02d}"
    names = [f"{cname}/{prefix}_{i:05d}.png" for i in range(len(fam.codes))]
    blobs = []
    if (imgs / cname).is_dir():
        blobs = [(imgs / nm).read_bytes() for nm in names]
    else:
        inp = "".join(f"HEAD:{nm}\n" for nm in names).encode()
        out = subprocess.run(["git", "--git-dir", str(imgs), "cat-file", "--batch"], input=inp, check=True,
                             capture_output=True).stdout
        pos = 0
        for nm in names:
            nl = out.index(b"\n", pos)
            header = out[pos:nl].split()
            if header[-1] == b"missing":
                raise SystemExit(f"apriltag-imgs: {nm} missing")
            size = int(header[2])
            blobs.append(out[nl + 1:nl + 1 + size])
            pos = nl + 1 + size + 1
    for i, blob in enumerate(blobs):
        a = np.array(Image.open(io.BytesIO(blob)).convert("RGBA"))
        theirs = np.where(a[..., 3] == 0, -1, (a[..., 0] > 127).astype(np.int8))
        if not np.array_equal(theirs, render_cells(fam, i)):
            raise SystemExit(f"{fam.name} id {i}: differs from apriltag-imgs {names[i]}")
    return f"all {len(fam.codes)} IDs equal AprilTag's published images (AprilRobotics/apriltag-imgs @ {repo_commit(imgs)[:12]})"


# ---------------------------------------------------------------------------------------------- main


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--apriltag", type=pathlib.Path, help="clone or bare git dir of AprilRobotics/apriltag")
    ap.add_argument("--apriltag-generation", type=pathlib.Path,
                    help="clone or bare git dir of AprilRobotics/apriltag-generation")
    ap.add_argument("--apriltag-imgs", type=pathlib.Path,
                    help="clone or bare git dir of AprilRobotics/apriltag-imgs (optional extra check)")
    ap.add_argument("--sample-52h13", type=int, default=400,
                    help="tagStandard52h13 IDs to detect with AprilTag (0 = all 48714; default 400)")
    ap.add_argument("--only", nargs="*", help="families to (re)generate (default: all)")
    ap.add_argument("--check", action="store_true", help="check the committed files instead of writing")
    args = ap.parse_args(argv)

    import cv2

    OUT_DIR.mkdir(parents=True, exist_ok=True)
    t0 = time.time()
    fams: list[tuple[Family, str | None, int]] = []  # family, OpenCV constant to compare with, rotation
    if args.check:
        opencv_of = {n: (c, 0) for n, c in ARUCO} | {n: (c, 2) for n, _, c in APRILTAG if c}
        cnames = {n: c for n, c, _ in APRILTAG}
        for path in sorted(OUT_DIR.glob("*.txt")):
            fam = read_family(path)
            if fam.name in cnames:
                fam.cname = cnames[fam.name]  # type: ignore[attr-defined]
            c, rot = opencv_of.get(fam.name, (None, 0))
            fams.append((fam, c, rot))
    else:
        if not args.apriltag or not args.apriltag_generation:
            ap.error("--apriltag and --apriltag-generation are required to generate (or use --check)")
        fams.append((course_family(), None, 0))
        for name, const in ARUCO:
            fams.append((aruco_family(cv2, name, const), const, 0))
        for name, cname, const in APRILTAG:
            fams.append((apriltag_family(args.apriltag, args.apriltag_generation, name, cname, const), const, 2))
    if args.only:
        fams = [f for f in fams if f[0].name in args.only]

    for fam, const, rot in fams:
        t = time.time()
        checks = []
        if const:
            checks.append(check_opencv(cv2, fam, const, rot))
        if fam.name in ("tagcircle21h7", "tagstandard41h12", "tagstandard52h13"):
            n = len(fam.codes)
            step = 1 if fam.name != "tagstandard52h13" or args.sample_52h13 == 0 else max(1, n // args.sample_52h13)
            checks.append(check_apriltag_detects(fam, list(range(0, n, step))))
        if args.apriltag_imgs and hasattr(fam, "cname"):
            checks.append(check_apriltag_imgs(args.apriltag_imgs, fam))
        mh, symmetric = min_hamming(fam)
        if args.check and (mh, symmetric) != (fam.min_hamming, fam.symmetric):
            raise SystemExit(f"{fam.name}: min_hamming {fam.min_hamming}, symmetric {fam.symmetric} in the file; "
                             f"{mh}, {symmetric} recomputed")
        fam.min_hamming, fam.symmetric = mh, symmetric
        h = getattr(fam, "published_h", None)
        if h is not None and mh < h:
            raise SystemExit(f"{fam.name}: minimum Hamming distance {mh} < the published h = {h}")
        if mh == 0:
            raise SystemExit(f"{fam.name}: two codes (or a code and its rotation) are equal")
        checks.append(f"min_hamming {mh} recomputed over all pairs of codes and rotations"
                      + (f" (published h = {h})" if h is not None else "")
                      + (f"; IDs {symmetric} equal their own rotation (orientation unreadable), their"
                         " self-distance left out" if symmetric else ""))
        path = OUT_DIR / f"{fam.name}.txt"
        if not args.check:
            fam.checks = checks
            write_family(fam, path)
            back = read_family(path)
            if (back.layout, back.bits, back.codes, back.quad, back.reversed) != (
                    fam.layout, fam.bits, fam.codes, fam.quad, fam.reversed):
                raise SystemExit(f"{path}: does not read back as written")
        print(f"{fam.name:18s} {fam.size:2d}x{fam.size:<2d} quad {fam.quad[0]}+{fam.quad[1]:<2d} {fam.nbits:2d} bits "
              f"{len(fam.codes):6d} codes  min_hamming {mh:2d}  ({time.time() - t:.1f} s)"
              + ("" if args.check else f"  -> {path.relative_to(ROOT)}"))
        for c in checks:
            print(f"    {c}")
    print(f"{len(fams)} families {'checked' if args.check else 'written and checked'} in {time.time() - t0:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
