"""Printable markers: one marker or a sheet of many at a physical size, as PDF or SVG (vector) or PNG.

    tagsight marker --family tag36h11 --ids 0-11 -o sheet.pdf --size 50mm --page a4

The size is the **tag size**: the side of the square the detector finds, which is the ``tag_size`` to
pass to pose estimation. For the course tag, ArUco and AprilTag's classic families (tag16h5, tag25h9,
tag36h11) that is the outer edge of the black square; for AprilTag's reversed families (tagCircle21h7,
tagStandard41h12, tagStandard52h13, whose data bits lie also outside it) it is the edge between the
inner white border and the black border, AprilTag's own definition. Every page says which, and carries a
scale bar to check the print (print at 100 %, no "fit to page").

Each marker is drawn with the white quiet zone it needs (see :func:`tagsight.family.pattern`) and an
optional ID label below. PDF and SVG are vectors in exact physical units (one filled path per marker);
PNG is rasterised at ``dpi`` with exact area coverage at the edges and carries its dpi.

Python API::

    pages = tagsight.marker.sheet("tag36h11", ids=range(12), size="50mm", page="a4")
    tagsight.marker.write("sheet.pdf", pages)          # -> the files written
    img = tagsight.marker.render_page(pages[0], dpi=300)   # uint8 gray, as the PNG

Lengths are numbers in millimetres or strings with a unit: ``"50mm"``, ``"5cm"``, ``"2in"``.
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass, field

import numpy as np

from . import family as _family

__all__ = ["sheet", "write", "render_page", "parse_ids", "parse_length", "parse_page", "Page", "Placement",
           "PAGE_SIZES"]

MM_PER_UNIT = {"mm": 1.0, "cm": 10.0, "in": 25.4}
#: Named page sizes, (width, height) in mm, portrait.
PAGE_SIZES = {"a3": (297.0, 420.0), "a4": (210.0, 297.0), "a5": (148.0, 210.0), "letter": (215.9, 279.4),
              "legal": (215.9, 355.6)}
# The defaults (the CLI shows them).
DEFAULT_FAMILY = "course"
DEFAULT_SIZE = "50mm"
DEFAULT_PAGE = "a4"
DEFAULT_MARGIN = "10mm"
DEFAULT_GAP = "5mm"
DEFAULT_DPI = 300
MAX_PIXELS = 300_000_000  # per PNG page

_LABEL_MM = 3.0  # label text height (a 3 mm cap height is 8.5 pt)
_HEADER_MM = 3.0
_PT_PER_MM = 72.0 / 25.4


# ---------------------------------------------------------------------------------------------- parsing


def parse_length(value, what: str = "length") -> float:
    """A length in mm: a number (mm) or a string "<number><unit>", unit mm, cm or in."""
    if isinstance(value, bool):
        raise TypeError(f"{what} must be a length such as 50mm, not bool")
    if isinstance(value, (int, float)):
        mm = float(value)
    elif isinstance(value, str):
        m = re.fullmatch(r"\s*([0-9]*\.?[0-9]+(?:[eE][-+]?[0-9]+)?)\s*(mm|cm|in)\s*", value)
        if not m:
            raise ValueError(f"{what} {value!r}: give a number and a unit, e.g. 50mm, 5cm or 2in")
        mm = float(m.group(1)) * MM_PER_UNIT[m.group(2)]
    else:
        raise TypeError(f"{what} must be a length such as '50mm', not {type(value).__name__}")
    if not math.isfinite(mm) or mm < 0:
        raise ValueError(f"{what} must be a finite non-negative length, got {value!r}")
    return mm


def _unit_of(value) -> str:
    if isinstance(value, str):
        m = re.search(r"(mm|cm|in)\s*$", value)
        if m:
            return m.group(1)
    return "mm"


def parse_page(value) -> tuple[float, float] | None:
    """A page size in mm: a name (a3, a4, a5, letter, legal; "-landscape" turns it), "WxH" with a unit
    ("210x297mm", "8.5x11in"), a (width, height) pair in mm, or "fit" (None: the page fits the markers)."""
    if isinstance(value, (tuple, list)) and len(value) == 2:
        w, h = parse_length(value[0], "page width"), parse_length(value[1], "page height")
    elif isinstance(value, str):
        v = value.strip().lower()
        if v == "fit":
            return None
        land = v.endswith("-landscape")
        v = v[: -len("-landscape")] if land else v
        if v in PAGE_SIZES:
            w, h = PAGE_SIZES[v]
            if land:
                w, h = h, w
        else:
            m = re.fullmatch(r"([0-9]*\.?[0-9]+)\s*x\s*([0-9]*\.?[0-9]+)\s*(mm|cm|in)", v)
            if not m:
                raise ValueError(f"page {value!r}: use {', '.join(PAGE_SIZES)} (optionally -landscape), "
                                 f"WxH with a unit such as 210x297mm or 8.5x11in, or fit")
            k = MM_PER_UNIT[m.group(3)]
            w, h = float(m.group(1)) * k, float(m.group(2)) * k
    else:
        raise TypeError(f"page must be a name such as 'a4', 'WxHmm' or (w, h) in mm, not {type(value).__name__}")
    if w <= 0 or h <= 0:
        raise ValueError(f"page {value!r} has no area")
    return w, h


def parse_ids(spec, fam) -> list[int]:
    """The IDs of ``spec`` for family ``fam``: "all", "0-11", "3,5,7", "0-3,8,10-12", or an iterable of
    integers. IDs outside the family are refused with a message giving its range."""
    fam = _family.family(fam)
    n = fam.ncodes
    rng = f"{fam.name} has IDs 0..{n - 1}"
    if isinstance(spec, str):
        s = spec.strip().lower()
        if s == "all":
            return list(range(n))
        if not s:
            raise ValueError(f"no IDs given; use e.g. 0-11, 3,5,7 or all ({rng})")
        ids = []
        for part in s.split(","):
            part = part.strip()
            m = re.fullmatch(r"(\d+)(?:\s*-\s*(\d+))?", part)
            if not m:
                raise ValueError(f"IDs {spec!r}: {part!r} is not an ID or a range a-b; use e.g. 0-11, 3,5,7 or all")
            a = int(m.group(1))
            b = int(m.group(2)) if m.group(2) is not None else a
            if b < a:
                raise ValueError(f"IDs {spec!r}: range {part} runs backwards")
            if b >= n:
                raise ValueError(f"IDs {spec!r}: {b} is out of range ({rng})")
            ids.extend(range(a, b + 1))
        return ids
    try:
        ids = [int(_family._int(i, "id")) for i in spec]
    except TypeError:
        raise TypeError(f"ids must be a string such as '0-11' or integers, not {type(spec).__name__}") from None
    if not ids:
        raise ValueError(f"no IDs given ({rng})")
    bad = [i for i in ids if not 0 <= i < n]
    if bad:
        raise ValueError(f"ID {bad[0]} is out of range ({rng})")
    return ids


# ---------------------------------------------------------------------------------------------- layout


@dataclass
class Placement:
    """Where a marker sits on its page (mm, origin at the page's top-left, y down)."""

    id: int
    x: float  # top-left of the printed pattern (its quiet zone included)
    y: float
    cell: float  # cell side
    quad: tuple[float, float, float]  # x, y of the detected square's top-left corner, and its side


@dataclass
class Page:
    """One page: black rectangles grouped in paths (one per marker, the scale bar), and text lines.
    Lengths in mm, origin at the page's top-left, y down."""

    width: float
    height: float
    paths: list[list[tuple[float, float, float, float]]] = field(default_factory=list)  # (x, y, w, h)
    texts: list[tuple[float, float, float, str]] = field(default_factory=list)  # (x, baseline y, size, text)
    markers: list[Placement] = field(default_factory=list)


def _black_rects(p: np.ndarray) -> list[tuple[int, int, int, int]]:
    """The black cells of a pattern as few disjoint rectangles (col, row, w, h): runs along rows,
    merged down the rows while they repeat."""
    open_: dict[tuple[int, int], int] = {}  # (c0, c1) -> first row
    out = []
    n_rows = p.shape[0]
    for r in range(n_rows + 1):
        runs = set()
        if r < n_rows:
            row = p[r] == 0
            c = 0
            while c < len(row):
                if row[c]:
                    c0 = c
                    while c < len(row) and row[c]:
                        c += 1
                    runs.add((c0, c))
                else:
                    c += 1
        for run in list(open_):
            if run not in runs:
                r0 = open_.pop(run)
                out.append((run[0], r0, run[1] - run[0], r - r0))
        for run in runs:
            open_.setdefault(run, r)
    return out


def _fmt_mm(mm: float, unit: str) -> str:
    v = mm / MM_PER_UNIT[unit]
    s = f"{v:.3f}".rstrip("0").rstrip(".")
    return f"{s} {unit}"


def _ids_text(ids: list[int]) -> str:
    parts, i = [], 0
    while i < len(ids):
        j = i
        while j + 1 < len(ids) and ids[j + 1] == ids[j] + 1:
            j += 1
        parts.append(str(ids[i]) if i == j else f"{ids[i]}-{ids[j]}")
        i = j + 1
    text = ",".join(parts)
    return text if len(text) <= 40 else text[:37] + "..."


def _scale_bar(page: Page, x: float, y: float, max_len: float, unit: str) -> None:
    """A bar of a round length with ticks, its top at y, and its caption."""
    if unit == "in":
        choices, tick = [x * 25.4 for x in (8, 6, 4, 3, 2, 1, 0.5)], 25.4 / 4
    else:
        choices, tick = [200.0, 150.0, 100.0, 50.0, 20.0, 10.0], 10.0
    length = next((c for c in choices if c <= max_len), None)
    if length is None:
        return
    if length < 2 * tick:
        tick = length / 2
    thick = 0.4
    rects = [(x, y + 2.0, length, thick)]
    k = 0
    while k * tick <= length + 1e-9:
        major = k % 4 == 0 if unit == "in" else round(k * tick) % 50 == 0
        tall = 2.0 if major or k * tick >= length - 1e-9 else 1.2
        tx = min(x + k * tick, x + length - 0.3)
        rects.append((tx, y + 2.0 - tall + thick, 0.3, tall))
        k += 1
    page.paths.append(rects)
    page.texts.append((x, y + 2.0 + thick + 3.2, 2.5,
                       f"scale check: this bar is {_fmt_mm(length, unit)} (print at 100%, no fit to page)"))


def sheet(family=DEFAULT_FAMILY, ids=(0,), size=DEFAULT_SIZE, page=DEFAULT_PAGE, margin=DEFAULT_MARGIN,
          gap=DEFAULT_GAP, labels: bool = True, scale_bar: bool = True, header: bool = True) -> list[Page]:
    """Lays out markers ``ids`` of ``family`` (a name or a :class:`tagsight.family.Family`) at tag size
    ``size`` on pages of ``page`` (see :func:`parse_page`; ``"fit"``: one page just big enough), with
    ``margin`` around and ``gap`` between the markers' quiet zones, an ID label under each (``labels``),
    a header line saying the family and the tag size (``header``) and a scale bar (``scale_bar``).

    Raises ``ValueError`` when a marker does not fit on the page."""
    fam = _family.family(family)
    ids = parse_ids(ids, fam)
    size_mm = parse_length(size, "size")
    if size_mm <= 0:
        raise ValueError("size must be positive")
    margin_mm = parse_length(margin, "margin")
    gap_mm = parse_length(gap, "gap")
    unit = _unit_of(size)
    paper = parse_page(page)

    cell = size_mm / fam.quad_cells
    q = fam.quiet_zone
    side_cells = fam.size + 2 * q
    block = side_cells * cell
    label = f"{fam.name} {max(ids)}"
    label_mm = min(_LABEL_MM, max(1.2, block / (0.62 * len(label)))) if labels else 0.0
    block_h = block + (label_mm * 1.5 if labels else 0.0)
    what = ("between the white and the black border (AprilTag's tag size)" if fam.reversed
            else "side of the black square")
    head_text = f"tagsight markers: {fam.name}, IDs {_ids_text(ids)}; tag size {_fmt_mm(size_mm, unit)} = {what}"
    head_h = _HEADER_MM * 2.0 if header else 0.0
    foot_h = 10.0 if scale_bar else 0.0

    if paper is None:
        ncols = max(1, math.ceil(math.sqrt(len(ids))))
        nrows = math.ceil(len(ids) / ncols)
        grid_w = ncols * block + (ncols - 1) * gap_mm
        width = grid_w + 2 * margin_mm
        if scale_bar:
            width = max(width, min(grid_w, 100.0) + 2 * margin_mm)
        height = margin_mm + head_h + nrows * block_h + (nrows - 1) * gap_mm + foot_h + margin_mm
        if header:
            header = grid_w >= 0.55 * _HEADER_MM * len(head_text)  # no header wider than the markers
            if not header:
                height -= head_h
                head_h = 0.0
        paper = (width, height)
    width, height = paper
    usable_w = width - 2 * margin_mm
    usable_h = height - 2 * margin_mm - head_h - foot_h
    ncols = int((usable_w + gap_mm + 1e-9) // (block + gap_mm))
    nrows = int((usable_h + gap_mm + 1e-9) // (block_h + gap_mm))
    if ncols < 1 or nrows < 1:
        raise ValueError(
            f"a {_fmt_mm(size_mm, unit)} {fam.name} marker needs {block:.1f} x {block_h:.1f} mm with its quiet zone"
            f"{' and label' if labels else ''}; the page ({width:.1f} x {height:.1f} mm, margins "
            f"{margin_mm:g} mm{', header and scale bar' if header or scale_bar else ''}) leaves {usable_w:.1f} x "
            f"{max(usable_h, 0):.1f} mm: use a larger page or a smaller size")
    per_page = ncols * nrows
    npages = math.ceil(len(ids) / per_page)
    grid_w = min(ncols, len(ids)) * block + (min(ncols, len(ids)) - 1) * gap_mm
    x0 = margin_mm + (usable_w - grid_w) / 2
    y0 = margin_mm + head_h
    pages = []
    rects_cache: dict[int, list] = {}
    for pno in range(npages):
        pg = Page(width, height)
        if header:
            text = head_text + (f"; page {pno + 1} of {npages}" if npages > 1 else "")
            pg.texts.append((margin_mm, margin_mm + _HEADER_MM, _HEADER_MM * 0.9, text))
        for k, ident in enumerate(ids[pno * per_page:(pno + 1) * per_page]):
            r, c = divmod(k, ncols)
            x = x0 + c * (block + gap_mm)
            y = y0 + r * (block_h + gap_mm)
            if ident not in rects_cache:
                rects_cache[ident] = _black_rects(fam.pattern(ident))
            pg.paths.append([(x + cc * cell, y + rr * cell, w * cell, h * cell) for cc, rr, w, h in rects_cache[ident]])
            off = (q + fam.quad_offset) * cell
            pg.markers.append(Placement(ident, x, y, cell, (x + off, y + off, size_mm)))
            if labels:
                pg.texts.append((x + q * cell * 0.5, y + block + label_mm * 1.15, label_mm, f"{fam.name} {ident}"))
        if scale_bar:
            _scale_bar(pg, margin_mm, height - margin_mm - foot_h + 1.0, min(usable_w, 200.0), unit)
        pages.append(pg)
    return pages


# ---------------------------------------------------------------------------------------------- writers


def _num(v: float) -> str:
    s = f"{v:.4f}".rstrip("0").rstrip(".")
    return "0" if s in ("-0", "") else s


def _pdf_text(s: str) -> str:
    s = s.encode("ascii", "replace").decode("ascii")
    return s.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")


def write_pdf(path, pages: list[Page], title: str = "tagsight markers") -> None:
    """A PDF 1.4 of the pages: black filled rectangles in exact physical units (user space scaled to mm),
    labels in the standard Helvetica font (not embedded)."""
    objs: list[bytes] = []

    def add(body: bytes) -> int:
        objs.append(body)
        return len(objs)

    add(b"<< /Type /Catalog /Pages 2 0 R >>")
    add(b"")  # the page tree, written once the pages' numbers are known
    font = add(b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica /Encoding /WinAnsiEncoding >>")
    info = add(f"<< /Producer (tagsight) /Title ({_pdf_text(title)}) >>".encode())
    kids = []
    for pg in pages:
        ops = [f"q {_num(_PT_PER_MM)} 0 0 {_num(-_PT_PER_MM)} 0 {_num(pg.height * _PT_PER_MM)} cm", "0 g"]
        for rects in pg.paths:
            ops.extend(f"{_num(x)} {_num(y)} {_num(w)} {_num(h)} re" for x, y, w, h in rects)
            ops.append("f")
        for x, y, sz, text in pg.texts:
            ops.append(f"BT /F1 {_num(sz / 0.718)} Tf 1 0 0 -1 {_num(x)} {_num(y)} Tm ({_pdf_text(text)}) Tj ET")
        ops.append("Q")
        content = ("\n".join(ops) + "\n").encode()
        cid = add(b"<< /Length %d >>\nstream\n" % len(content) + content + b"endstream")
        kid = add(f"<< /Type /Page /Parent 2 0 R /MediaBox [0 0 {_num(pg.width * _PT_PER_MM)} "
                  f"{_num(pg.height * _PT_PER_MM)}] /Resources << /Font << /F1 {font} 0 R >> >> "
                  f"/Contents {cid} 0 R >>".encode())
        kids.append(kid)
    objs[1] = f"<< /Type /Pages /Kids [{' '.join(f'{k} 0 R' for k in kids)}] /Count {len(kids)} >>".encode()
    out = bytearray(b"%PDF-1.4\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for i, body in enumerate(objs, 1):
        offsets.append(len(out))
        out += b"%d 0 obj\n" % i + body + b"\nendobj\n"
    xref = len(out)
    out += b"xref\n0 %d\n0000000000 65535 f \n" % (len(objs) + 1)
    out += b"".join(b"%010d 00000 n \n" % o for o in offsets)
    out += b"trailer\n<< /Size %d /Root 1 0 R /Info %d 0 R >>\nstartxref\n%d\n%%%%EOF\n" % (len(objs) + 1, info, xref)
    with open(path, "wb") as fh:
        fh.write(out)


def _xml(s: str) -> str:
    return s.replace("&", "&amp;").replace("<", "&lt;").replace(">", "&gt;").replace('"', "&quot;")


def write_svg(path, page: Page) -> None:
    """An SVG of one page, 1 user unit = 1 mm, its width and height in mm."""
    w, h = _num(page.width), _num(page.height)
    lines = ['<?xml version="1.0" encoding="UTF-8"?>',
             f'<svg xmlns="http://www.w3.org/2000/svg" version="1.1" width="{w}mm" height="{h}mm" '
             f'viewBox="0 0 {w} {h}">',
             f'<rect x="0" y="0" width="{w}" height="{h}" fill="#ffffff"/>']
    for rects in page.paths:
        d = " ".join(f"M{_num(x)} {_num(y)}h{_num(rw)}v{_num(rh)}h{_num(-rw)}z" for x, y, rw, rh in rects)
        lines.append(f'<path fill="#000000" d="{d}"/>')
    for x, y, sz, text in page.texts:
        lines.append(f'<text x="{_num(x)}" y="{_num(y)}" font-family="Helvetica, Arial, sans-serif" '
                     f'font-size="{_num(sz / 0.718)}" fill="#000000">{_xml(text)}</text>')
    lines.append("</svg>")
    with open(path, "w", encoding="utf-8") as fh:
        fh.write("\n".join(lines) + "\n")


def _coverage(a: float, b: float, n: int) -> tuple[int, np.ndarray]:
    """Per-pixel overlap of the interval [a, b) with pixels [i, i+1): (first pixel, overlaps)."""
    i0 = max(0, int(math.floor(a)))
    i1 = min(n, int(math.ceil(b)))
    if i1 <= i0:
        return i0, np.zeros(0)
    edges = np.arange(i0, i1 + 1, dtype=np.float64)
    return i0, np.clip(np.minimum(edges[1:], b) - np.maximum(edges[:-1], a), 0.0, 1.0)


def render_page(page: Page, dpi: float = DEFAULT_DPI, text: bool = True) -> np.ndarray:
    """The page rasterised at ``dpi``: uint8 gray (H, W), white paper, black exactly where the rectangles
    cover a pixel (area coverage at the edges). Pixel (0, 0) covers [0, 25.4/dpi) mm in x and y, so a
    point at x mm is at x * dpi / 25.4 - 0.5 in tagsight's image coordinates (pixel centres at integers)."""
    if isinstance(dpi, bool) or not isinstance(dpi, (int, float)) or not 1 <= dpi <= 4800:
        raise ValueError(f"dpi must be a number in 1..4800, got {dpi!r}")
    s = dpi / 25.4
    wpx, hpx = int(round(page.width * s)), int(round(page.height * s))
    if wpx * hpx > MAX_PIXELS:
        raise ValueError(f"a {page.width:.0f} x {page.height:.0f} mm page at {dpi:g} dpi is {wpx} x {hpx} pixels, "
                         f"more than {MAX_PIXELS // 1_000_000} million: use a lower dpi or a smaller page")
    img = np.full((hpx, wpx), 255, np.uint8)
    for path in page.paths:
        if not path:
            continue
        bx0 = max(0, int(math.floor(min(r[0] for r in path) * s)))
        by0 = max(0, int(math.floor(min(r[1] for r in path) * s)))
        bx1 = min(wpx, int(math.ceil(max(r[0] + r[2] for r in path) * s)))
        by1 = min(hpx, int(math.ceil(max(r[1] + r[3] for r in path) * s)))
        if bx1 <= bx0 or by1 <= by0:
            continue
        ink = np.zeros((by1 - by0, bx1 - bx0), np.float64)  # the rectangles are disjoint: coverages add up
        for x, y, w, h in path:
            cx0, cx = _coverage(x * s, (x + w) * s, wpx)
            cy0, cy = _coverage(y * s, (y + h) * s, hpx)
            if cx.size and cy.size:
                ink[cy0 - by0:cy0 - by0 + cy.size, cx0 - bx0:cx0 - bx0 + cx.size] += np.outer(cy, cx)
        region = img[by0:by1, bx0:bx1]
        region[...] = np.minimum(region, np.round(255.0 * (1.0 - np.clip(ink, 0.0, 1.0))).astype(np.uint8))
    if text and page.texts:
        from PIL import Image, ImageDraw, ImageFont

        im = Image.fromarray(img)
        draw = ImageDraw.Draw(im)
        fonts: dict[int, object] = {}
        for x, y, sz, t in page.texts:
            px = max(6, int(round(sz / 0.718 * s)))
            if px not in fonts:
                try:
                    fonts[px] = ImageFont.load_default(size=px)
                except TypeError:  # Pillow < 10.1: the fixed bitmap font
                    fonts[px] = ImageFont.load_default()
            draw.text((x * s, y * s), t, fill=0, font=fonts[px], anchor="ls")
        img = np.asarray(im).copy()
    return img


def write_png(path, page: Page, dpi: float = DEFAULT_DPI) -> None:
    """A PNG of one page at ``dpi`` (recorded in the file, so that printing at 100 % keeps the size)."""
    from PIL import Image

    Image.fromarray(render_page(page, dpi)).save(path, dpi=(dpi, dpi))


def write(path, pages: list[Page], dpi: float = DEFAULT_DPI) -> list[str]:
    """Writes the pages to ``path`` by its extension: .pdf (all pages in one file), .svg or .png (one file
    per page: ``name-1.svg``, ``name-2.svg``, ... when there are several). Returns the files written."""
    path = os.fspath(path)
    stem, ext = os.path.splitext(path)
    ext = ext.lower()
    if ext not in (".pdf", ".svg", ".png"):
        raise ValueError(f"output {path!r}: unknown format {ext or '(no extension)'!r}; use .pdf, .svg or .png")
    if not pages:
        raise ValueError("no pages to write")
    if ext == ".png":
        render_page(Page(pages[0].width, pages[0].height), dpi)  # checks dpi and size before any output
    parent = os.path.dirname(path)
    if parent:
        os.makedirs(parent, exist_ok=True)
    if ext == ".pdf":
        write_pdf(path, pages)
        return [path]
    names = [path] if len(pages) == 1 else [f"{stem}-{i + 1}{ext}" for i in range(len(pages))]
    for name, pg in zip(names, pages):
        if ext == ".svg":
            write_svg(name, pg)
        else:
            write_png(name, pg, dpi)
    return names


# ---------------------------------------------------------------------------------------------- CLI


def register_cli(subparsers) -> None:
    import argparse

    p = subparsers.add_parser(
        "marker", help="write printable markers (PDF, SVG or PNG) of any family at a physical size",
        formatter_class=argparse.RawDescriptionHelpFormatter,
        description="Write one marker or a sheet of markers to print, at a physical size.\n\n"
                    "--size is the tag size: the side of the square the detector finds (the black square; for\n"
                    "tagCircle21h7, tagStandard41h12 and tagStandard52h13 the edge between the white and the\n"
                    "black border, as AprilTag defines it) - the tag_size to give to pose estimation. Print at\n"
                    "100 % (no 'fit to page') and check the scale bar with a ruler.\n\n"
                    "families: " + ", ".join(_family.families()) + "\n(OpenCV names such as DICT_4X4_50 work too)",
        epilog="examples:\n  tagsight marker --family tag36h11 --ids 0-11 -o sheet.pdf\n"
               "  tagsight marker --ids 15 --size 20cm --page fit -o tag15.svg\n"
               "  tagsight marker --dictionary my_dict.yml --ids all --size 2in --page letter -o board.png --dpi 600")
    p.add_argument("-o", "--output", required=True, metavar="FILE", help="output file: .pdf, .svg or .png")
    p.add_argument("--family", default=None, metavar="NAME", help=f"marker family (default: {DEFAULT_FAMILY})")
    p.add_argument("--dictionary", metavar="FILE.yml",
                   help="a custom dictionary written by OpenCV's Dictionary.writeDictionary, instead of --family")
    p.add_argument("--ids", default="0", metavar="IDS", help='IDs: "0-11", "3,5,7", "all" (default: 0)')
    p.add_argument("--size", default=DEFAULT_SIZE, help=f"tag size, with a unit: mm, cm or in (default: {DEFAULT_SIZE})")
    p.add_argument("--page", default=DEFAULT_PAGE,
                   help=f"page: {', '.join(PAGE_SIZES)} (+ -landscape), WxH with a unit (210x297mm, 8.5x11in), "
                        f"or fit (default: {DEFAULT_PAGE})")
    p.add_argument("--margin", default=DEFAULT_MARGIN, help=f"page margin (default: {DEFAULT_MARGIN})")
    p.add_argument("--gap", default=DEFAULT_GAP, help=f"space between markers' quiet zones (default: {DEFAULT_GAP})")
    p.add_argument("--dpi", type=float, default=None, help=f"PNG resolution (default: {DEFAULT_DPI})")
    p.add_argument("--no-labels", action="store_true", help="no ID label under each marker")
    p.add_argument("--no-scale-bar", action="store_true", help="no scale bar")
    p.add_argument("--no-header", action="store_true", help="no header line (family, tag size)")
    p.set_defaults(func=_cli)


def _cli(args) -> int:
    from .cli import CliError, warn

    if args.family and args.dictionary:
        raise CliError("give --family or --dictionary, not both")
    try:
        fam = _family.load_dictionary(args.dictionary) if args.dictionary else _family.family(args.family or DEFAULT_FAMILY)
    except (ValueError, OSError) as e:
        raise CliError(str(e)) from None
    ext = os.path.splitext(args.output)[1].lower()
    if args.dpi is not None and ext != ".png":
        warn(f"--dpi applies to PNG output only; {ext or args.output} is vector")
    dpi = DEFAULT_DPI if args.dpi is None else args.dpi
    try:
        ids = parse_ids(args.ids, fam)
    except ValueError as e:
        raise CliError(f"--ids: {e}") from None
    for opt, value in (("--size", args.size), ("--margin", args.margin), ("--gap", args.gap)):
        try:
            parse_length(value, opt)
        except ValueError as e:
            raise CliError(str(e)) from None
    try:
        parse_page(args.page)
        pages = sheet(fam, ids, size=args.size, page=args.page, margin=args.margin, gap=args.gap,
                      labels=not args.no_labels, scale_bar=not args.no_scale_bar, header=not args.no_header)
        written = write(args.output, pages, dpi=dpi)
    except ValueError as e:
        raise CliError(str(e)) from None
    n = sum(len(p.markers) for p in pages)
    size_mm = parse_length(args.size)
    print(f"wrote {n} {fam.name} marker{'s' if n != 1 else ''} ({_fmt_mm(size_mm, _unit_of(args.size))} tag size) "
          f"on {len(pages)} page{'s' if len(pages) != 1 else ''}: {', '.join(written)}")
    return 0
