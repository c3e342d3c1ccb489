"""Printable markers: sheets rendered to PNG, PDF and SVG are read back and detected by OpenCV's ArUco
detector / AprilTag 3 / tagsight, with the right IDs and the black square at the size asked for."""

import pathlib
import re
import shutil
import subprocess
import xml.etree.ElementTree as ET

import cv2
import numpy as np
import pytest
from PIL import Image

import tagsight
from tagsight import marker
from tagsight.cli import main
from tagsight.peers import apriltag_detector

DATA = pathlib.Path(__file__).resolve().parents[2] / "shared" / "data"


# ---------------------------------------------------------------------------------------------- parsing


def test_parse_ids():
    assert marker.parse_ids("0-11", "tag36h11") == list(range(12))
    assert marker.parse_ids("3,5,7", "tag36h11") == [3, 5, 7]
    assert marker.parse_ids(" 0-2, 9 ,20-21", "tag36h11") == [0, 1, 2, 9, 20, 21]
    assert marker.parse_ids("all", "tag16h5") == list(range(30))
    assert marker.parse_ids([4, np.int64(5)], "course") == [4, 5]
    for spec, msg in [("0-16", r"16 is out of range \(course has IDs 0..15\)"), ("16", "out of range"),
                      ("5-3", "runs backwards"), ("", "no IDs"), ("1;2", "not an ID or a range"),
                      ("-1", "not an ID"), ("a-b", "not an ID")]:
        with pytest.raises(ValueError, match=msg):
            marker.parse_ids(spec, "course")
    with pytest.raises(ValueError, match="ID 40 is out of range"):
        marker.parse_ids([1, 40], "tag16h5")


def test_parse_lengths_and_pages():
    assert marker.parse_length("50mm") == 50.0
    assert marker.parse_length("5cm") == 50.0
    assert marker.parse_length("2in") == pytest.approx(50.8)
    assert marker.parse_length(12.5) == 12.5
    for bad in ("50", "50 px", "mm", "-3mm"):
        with pytest.raises(ValueError, match="unit|length"):
            marker.parse_length(bad)
    assert marker.parse_page("a4") == (210.0, 297.0)
    assert marker.parse_page("A4-landscape") == (297.0, 210.0)
    assert marker.parse_page("letter") == (215.9, 279.4)
    assert marker.parse_page("100x150mm") == (100.0, 150.0)
    assert marker.parse_page("8.5x11in") == pytest.approx((215.9, 279.4))
    assert marker.parse_page("fit") is None
    with pytest.raises(ValueError, match="use a3, a4"):
        marker.parse_page("b5")


# ---------------------------------------------------------------------------------------------- oracles


def _measure(corners):
    """Mean side length of a quad (4, 2)."""
    return float(np.mean([np.linalg.norm(corners[i] - corners[(i + 1) % 4]) for i in range(4)]))


def _expected_corners(placement, dpi):
    """Our corners (TL, TR, BR, BL) of a placement, in tagsight's pixel coordinates at dpi."""
    s = dpi / 25.4
    x, y, side = placement.quad
    return np.array([[x, y], [x + side, y], [x + side, y + side], [x, y + side]]) * s - 0.5


def _check_apriltag(img, pages_markers, dpi, family="tag36h11"):
    """AprilTag 3 finds exactly these markers, each black square of the size asked for; returns the worst
    corner error against our placement. The mean signed error (x and y over all corners) must be ~0:
    a convention error (the 0.5 px origin shift, a wrong quiet zone) shows there."""
    det = apriltag_detector(families=family, quad_decimate=1.0)
    found = {d.tag_id: d.corners[[3, 2, 1, 0]] - 0.5 for d in det.detect(img)}
    assert sorted(found) == sorted(p.id for p in pages_markers)
    errs = []
    for p in pages_markers:
        errs.append(found[p.id] - _expected_corners(p, dpi))
        assert _measure(found[p.id]) == pytest.approx(p.quad[2] * dpi / 25.4, abs=0.3)
    errs = np.array(errs)
    # 0.15 px: AprilTag's own corners on the crisp 300 dpi sheet are biased by up to 0.13 px (measured;
    # a convention error would be 0.5 px).
    assert np.abs(errs.reshape(-1, 2).mean(axis=0)).max() < 0.15, errs.reshape(-1, 2).mean(axis=0)
    return float(np.abs(errs).max())


def _check_aruco(img, pages_markers, dpi, const):
    """OpenCV's ArUco detector (subpixel corners) finds exactly these markers at the size asked for;
    returns the worst corner error; the mean signed error must be ~0."""
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    det = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, const)), params)
    corners, ids, _ = det.detectMarkers(img)
    assert ids is not None
    found = {int(i): c[0] for i, c in zip(ids.ravel(), corners)}
    assert sorted(found) == sorted(p.id for p in pages_markers)
    errs = []
    for p in pages_markers:
        errs.append(found[p.id] - _expected_corners(p, dpi))
        assert _measure(found[p.id]) == pytest.approx(p.quad[2] * dpi / 25.4, abs=1.0)
    errs = np.array(errs)
    assert np.abs(errs.reshape(-1, 2).mean(axis=0)).max() < 0.15, errs.reshape(-1, 2).mean(axis=0)
    return float(np.abs(errs).max())


# ---------------------------------------------------------------------------------------------- PNG


def test_png_sheet_detected_by_apriltag_at_the_right_size(tmp_path, capsys):
    out = tmp_path / "sheet.png"
    assert main(["marker", "--family", "tag36h11", "--ids", "0-5", "--size", "30mm", "-o", str(out),
                 "--dpi", "300"]) == 0
    assert "wrote 6 tag36h11 markers (30 mm tag size) on 1 page" in capsys.readouterr().out
    im = Image.open(out)
    assert im.info["dpi"] == pytest.approx((300, 300), abs=0.01)
    img = np.asarray(im)
    assert img.shape == (round(297 / 25.4 * 300), round(210 / 25.4 * 300))
    pages = marker.sheet("tag36h11", "0-5", size="30mm")
    assert len(pages) == 1
    # The black square: 30 mm = 354.33 px at 300 dpi.
    assert _check_apriltag(img, pages[0].markers, 300) < 0.35


def test_png_aruco_sheet_in_inches_and_letter(tmp_path):
    out = tmp_path / "aruco.png"
    assert main(["marker", "--family", "DICT_4X4_50", "--ids", "3,5,7,49", "--size", "1.5in", "--page", "letter",
                 "-o", str(out), "--dpi", "200"]) == 0
    img = np.asarray(Image.open(out))
    assert img.shape == (round(11 * 200), round(8.5 * 200))
    pages = marker.sheet("aruco_4x4_50", "3,5,7,49", size="1.5in", page="letter")
    assert _check_aruco(img, pages[0].markers, 200, "DICT_4X4_50") < 0.5


def test_reversed_family_sheet(tmp_path):
    """tagStandard41h12: the size is AprilTag's tag size, the edge between the white and black borders."""
    pages = marker.sheet("tagstandard41h12", "0,1,2114", size="25mm", page="a5")
    img = marker.render_page(pages[0], dpi=250)
    assert _check_apriltag(img, pages[0].markers, 250, family="tagStandard41h12") < 0.35
    assert "between the white and the black border" in pages[0].texts[0][3]


def test_course_sheet_detected_by_tagsight_and_matches_ref_marker(tmp_path):
    """The course tag as printed: tagsight reads every ID; ID 15 equals ref_marker.png cell by cell."""
    pages = marker.sheet("course", "all", size="40mm", page="a4")
    seen = []
    for page in pages:
        dets = tagsight.detect(marker.render_page(page, dpi=200))
        assert sorted(d.id for d in dets) == sorted(p.id for p in page.markers)
        by_id = {d.id: d for d in dets}
        for p in page.markers:
            assert np.abs(by_id[p.id].corners - _expected_corners(p, 200)).max() < 0.3
            assert _measure(by_id[p.id].corners) == pytest.approx(40 / 25.4 * 200, abs=0.3)
        seen += [d.id for d in dets]
    assert sorted(seen) == list(range(16))
    # ID 15 alone, 25 px cells (2 in at 100 dpi), sampled at the cell centres.
    one = marker.sheet("course", [15], size="2in", page="fit", labels=False, scale_bar=False, header=False)
    pg = one[0]
    mk = pg.markers[0]
    im = marker.render_page(pg, dpi=100)
    ref = np.asarray(Image.open(DATA / "course_artag" / "ref_marker.png").convert("L"))
    assert ref.shape == (200, 200)
    s = 100 / 25.4
    x0, y0 = mk.quad[0] * s, mk.quad[1] * s
    ours = np.array([[im[int(y0 + (r + 0.5) * 25), int(x0 + (c + 0.5) * 25)] > 127 for c in range(8)]
                     for r in range(8)])
    theirs = ref[12::25, 12::25] > 127
    assert np.array_equal(ours, theirs)
    # The quiet zone: one white cell all around the black square.
    q = int(round(x0 - 25)), int(round(y0 - 25))
    ring = im[q[1] + 3:q[1] + 22, q[0] + 3:q[0] + 22]
    assert ring.min() == 255


# ---------------------------------------------------------------------------------------------- PDF


def _read_pdf(data: bytes):
    """Reads back the PDFs marker.write_pdf writes: checks the structure (header, cross-reference table,
    trailer, page tree, stream lengths) and returns per page (width mm, height mm, paths of (x, y, w, h)
    in mm with y down, texts)."""
    assert data.startswith(b"%PDF-1.4\n")
    m = re.search(rb"startxref\n(\d+)\n%%EOF\n$", data)
    assert m, "no startxref at the end"
    xref = int(m.group(1))
    lines = data[xref:].split(b"\n")
    assert lines[0] == b"xref"
    first, count = map(int, lines[1].split())
    assert first == 0 and lines[2] == b"0000000000 65535 f "
    objs = {}
    for i in range(1, count):
        entry = lines[2 + i]
        assert len(entry) == 19 and entry.endswith(b" n "), entry
        off = int(entry[:10])
        assert data[off:].startswith(b"%d 0 obj\n" % i), f"xref entry {i} points at the wrong place"
        objs[i] = data[off + len(b"%d 0 obj\n" % i):data.index(b"\nendobj\n", off)]
    trailer = data[data.index(b"trailer", xref):]
    assert re.search(rb"/Size %d\b" % count, trailer)
    root = int(re.search(rb"/Root (\d+) 0 R", trailer).group(1))
    pages_ref = int(re.search(rb"/Pages (\d+) 0 R", objs[root]).group(1))
    tree = objs[pages_ref]
    kids = [int(k) for k in re.findall(rb"(\d+) 0 R", re.search(rb"/Kids \[([^\]]*)\]", tree).group(1))]
    assert int(re.search(rb"/Count (\d+)", tree).group(1)) == len(kids)
    out = []
    for kid in kids:
        pg = objs[kid]
        assert b"/Type /Page" in pg and b"/Parent %d 0 R" % pages_ref in pg
        w_pt, h_pt = map(float, re.search(rb"/MediaBox \[0 0 ([\d.]+) ([\d.]+)\]", pg).group(1, 2))
        content_ref = int(re.search(rb"/Contents (\d+) 0 R", pg).group(1))
        body = objs[content_ref]
        length = int(re.match(rb"<< /Length (\d+) >>\nstream\n", body).group(1))
        start = body.index(b"stream\n") + 7
        stream = body[start:start + length]
        assert body[start + length:] == b"endstream"
        # Interpret the operators used: q/Q, cm, g, re, f, BT/Tf/Tm/Tj/ET.
        k = 72 / 25.4
        paths, cur, texts, ctm = [], [], [], None
        for line in stream.decode("latin-1").splitlines():
            tok = line.split()
            if tok[-1] == "cm":
                ctm = tuple(map(float, tok[1:7]))
            elif tok[-1] == "re":
                cur.append(tuple(map(float, tok[:4])))
            elif tok[-1] == "f":
                paths.append(cur)
                cur = []
            elif tok[0] == "BT":
                texts.append(re.search(r"\((.*)\) Tj", line).group(1))
        assert ctm == pytest.approx((k, 0, 0, -k, 0, h_pt), abs=1e-4), "user space must be mm, y down"
        out.append((w_pt / k, h_pt / k, paths, texts))
    return out


def test_pdf_sheet_reads_back_and_is_detected(tmp_path):
    out = tmp_path / "sheet.pdf"
    assert main(["marker", "--family", "tag36h11", "--ids", "0-11", "--size", "50mm", "-o", str(out)]) == 0
    pages = marker.sheet("tag36h11", "0-11", size="50mm")
    read = _read_pdf(out.read_bytes())
    assert len(read) == len(pages) == 2
    for (w, h, paths, texts), pg in zip(read, pages):
        assert (w, h) == pytest.approx((210, 297), abs=1e-3)
        assert len(paths) == len(pg.markers) + 1  # one per marker, the scale bar
        assert any("tag size 50 mm = side of the black square" in t for t in texts)
        # Rasterise what the file says (not what the layout said) and detect it.
        back = marker.Page(w, h, paths=paths)
        img = marker.render_page(back, dpi=150)
        assert _check_apriltag(img, pg.markers, 150) < 0.35


@pytest.mark.skipif(shutil.which("pdftoppm") is None, reason="pdftoppm (poppler-utils) is not installed")
def test_pdf_rasterised_by_poppler(tmp_path):
    out = tmp_path / "aruco.pdf"
    assert main(["marker", "--family", "aruco_6x6_250", "--ids", "0-3", "--size", "4cm", "-o", str(out)]) == 0
    subprocess.run(["pdftoppm", "-r", "200", "-gray", "-png", str(out), str(tmp_path / "page")], check=True)
    img = np.asarray(Image.open(next(tmp_path.glob("page*.png"))).convert("L"))
    pages = marker.sheet("aruco_6x6_250", "0-3", size="4cm")
    assert _check_aruco(img, pages[0].markers, 200, "DICT_6X6_250") < 0.6


# ---------------------------------------------------------------------------------------------- SVG


def test_svg_is_in_mm_and_holds_the_markers(tmp_path):
    out = tmp_path / "m.svg"
    assert main(["marker", "--family", "tagcircle21h7", "--ids", "0-2", "--size", "20mm", "--page", "200x80mm",
                 "-o", str(out), "--no-scale-bar"]) == 0
    root = ET.parse(out).getroot()
    ns = "{http://www.w3.org/2000/svg}"
    assert (root.get("width"), root.get("height"), root.get("viewBox")) == ("200mm", "80mm", "0 0 200 80")
    paths = [p.get("d") for p in root.iter(ns + "path")]
    assert len(paths) == 3
    rects = [[tuple(map(float, m)) for m in re.findall(r"M([\d.]+) ([\d.]+)h([\d.]+)v([\d.]+)h-[\d.]+z", d)]
             for d in paths]
    texts = [t.text for t in root.iter(ns + "text")]
    assert "tagcircle21h7 2" in texts
    pg = marker.sheet("tagcircle21h7", "0-2", size="20mm", page="200x80mm", scale_bar=False)[0]
    assert rects == [[pytest.approx(r) for r in p] for p in pg.paths]
    img = marker.render_page(marker.Page(200, 80, paths=rects), dpi=300)
    assert _check_apriltag(img, pg.markers, 300, family="tagCircle21h7") < 0.35


# ---------------------------------------------------------------------------------------------- CLI


def test_custom_dictionary_sheet(tmp_path):
    out = tmp_path / "board.png"
    dict_path = DATA / "aruco_photos" / "tutorial_dict.yml"
    assert main(["marker", "--dictionary", str(dict_path), "--ids", "all", "--size", "3cm", "-o", str(out)]) == 0
    files = sorted(tmp_path.glob("board*.png"))
    fs = cv2.FileStorage(str(dict_path), cv2.FILE_STORAGE_READ)
    d = cv2.aruco.Dictionary()
    d.readDictionary(fs.root())
    det = cv2.aruco.ArucoDetector(d)
    seen = []
    for f in files:
        _, ids, _ = det.detectMarkers(np.asarray(Image.open(f)))
        seen += ids.ravel().tolist()
    assert sorted(seen) == list(range(35))
    assert len(files) == len(marker.sheet(tagsight.family.load_dictionary(dict_path), "all", size="3cm")) > 1


@pytest.mark.parametrize("args,msg", [
    (["--family", "tag36h11", "--ids", "0-600"], "--ids: IDs '0-600': 600 is out of range (tag36h11 has IDs 0..586)"),
    (["--family", "tag36h12"], "unknown marker family 'tag36h12'; known families: course, tag36h11"),
    (["--size", "50"], "--size '50': give a number and a unit"),
    (["--size", "300mm"], "use a larger page or a smaller size"),
    (["--page", "b5"], "page 'b5': use a3, a4"),
    (["--dpi", "0"], "dpi must be a number in 1..4800"),
    (["--family", "course", "--dictionary", "x.yml"], "give --family or --dictionary, not both"),
    (["--dictionary", "/nonexistent/d.yml"], "No such file"),
])
def test_cli_errors_are_one_line(tmp_path, capsys, args, msg):
    out = tmp_path / "x.png"
    code = main(["marker", "-o", str(out), *args])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.startswith("tagsight: error: ") and err.count("\n") == 1 and msg in err, err
    assert not out.exists()


def test_cli_bad_extension_and_dpi_warning(tmp_path, capsys):
    assert main(["marker", "-o", str(tmp_path / "x.jpg")]) == 2
    assert "unknown format '.jpg'; use .pdf, .svg or .png" in capsys.readouterr().err
    assert main(["marker", "-o", str(tmp_path / "x.svg"), "--dpi", "600"]) == 0
    assert "--dpi applies to PNG output only" in capsys.readouterr().err


def test_multi_page_png_names(tmp_path):
    pages = marker.sheet("tag16h5", "all", size="60mm")
    # 60 mm tag16h5: 8 cells of 10 mm with its white ring, 2 x 2 on an A4 page.
    assert [len(p.markers) for p in pages] == [4] * 7 + [2]
    assert [m.id for p in pages for m in p.markers] == list(range(30))
    written = marker.write(tmp_path / "s.png", pages, dpi=30)
    assert [pathlib.Path(w).name for w in written] == [f"s-{i}.png" for i in range(1, 9)]
