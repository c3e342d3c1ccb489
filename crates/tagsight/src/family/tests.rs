use super::*;
use crate::tag;

fn white_cells(cells: &[Option<bool>]) -> Vec<u8> {
    cells.iter().map(|c| c.map_or(2, |w| w as u8)).collect()
}

#[test]
fn every_builtin_parses_under_its_name() {
    let names = names();
    assert_eq!(names.len(), 25);
    for name in &names {
        let f = lookup(name).unwrap();
        assert_eq!(&f.name, name);
        assert_eq!(f.cells.len(), f.size * f.size);
        assert_eq!(f.bit_cells().len(), f.nbits);
        assert!(!f.codes.is_empty() && !f.source.is_empty() && !f.licence.is_empty(), "{name}");
    }
    let sizes: Vec<(usize, usize, usize, usize, bool)> = ["course", "tag36h11", "tagstandard41h12", "aruco_4x4_50"]
        .iter()
        .map(|n| {
            let f = lookup(n).unwrap();
            (f.size, f.quad_offset, f.quad_cells, f.ncodes(), f.reversed)
        })
        .collect();
    assert_eq!(sizes, vec![(8, 0, 8, 16, false), (10, 1, 8, 587, false), (9, 2, 5, 2115, true), (6, 0, 6, 50, false)]);
    assert_eq!(lookup("tagstandard52h13").unwrap().ncodes(), 48714);
}

#[test]
fn min_hamming_recomputed_for_every_family() {
    for name in names() {
        let f = lookup(name).unwrap();
        let (mh, symmetric, _) = f.compute_min_hamming();
        assert_eq!((mh, &symmetric), (f.min_hamming, &f.symmetric), "{name}");
    }
    // The published distances (AprilTag's h; OpenCV's dictionaries as measured).
    let h: Vec<u32> = ["tag16h5", "tag25h9", "tag36h11", "tagcircle21h7", "tagstandard41h12", "tagstandard52h13"]
        .iter()
        .map(|n| lookup(n).unwrap().min_hamming)
        .collect();
    assert_eq!(h, vec![5, 9, 11, 7, 12, 13]);
    assert_eq!(lookup("aruco_original").unwrap().symmetric, vec![1023]);
    assert_eq!(lookup("course").unwrap().min_hamming, 1);
}

#[test]
fn known_codes_carried_over() {
    // tag36h11.c codedata[0]; OpenCV's DICT_4X4_50 marker 0 as writeDictionary writes it.
    assert_eq!(lookup("tag36h11").unwrap().codes[0], 0xd7e00984b);
    assert_eq!(lookup("aruco_4x4_50").unwrap().codes[0], 0b1011010100110010);
    assert_eq!(lookup("tagstandard52h13").unwrap().codes[48713] >> 52, 0);
}

#[test]
fn course_family_is_tag_rs() {
    let f = lookup("course").unwrap();
    for id in 0..tag::NUM_IDS {
        let p = tag::pattern(id).unwrap();
        for k in 0..4 {
            let want: Vec<Option<bool>> = tag::rotate_cw(&p, k).iter().flatten().map(|&w| Some(w)).collect();
            assert_eq!(f.cells_of(id as usize, k).unwrap(), want, "id {id} rotation {k}");
        }
    }
}

#[test]
fn rotated_code_matches_the_rotated_pattern() {
    for name in ["course", "tag36h11", "tagcircle21h7", "tagstandard41h12", "aruco_5x5_100", "aruco_original"] {
        let f = lookup(name).unwrap();
        let bits = f.bit_cells();
        for id in [0, f.ncodes() / 2, f.ncodes() - 1] {
            for k in 0..4 {
                let cells = f.cells_of(id, k).unwrap();
                let read = bits.iter().fold(0u64, |acc, &(r, c)| (acc << 1) | cells[r * f.size + c].unwrap() as u64);
                assert_eq!(read, f.rotated_code(f.codes[id], k), "{name} id {id} rotation {k}");
            }
            assert_eq!(f.rotated_code(f.rotated_code(f.codes[id], 1), 3), f.codes[id]);
        }
    }
}

#[test]
fn circle_corners_are_ignored_and_printed_white() {
    let f = lookup("tagCircle21h7").unwrap();
    let cells = f.cells_of(0, 0).unwrap();
    assert_eq!(cells.iter().filter(|c| c.is_none()).count(), 20);
    assert_eq!(cells[0], None);
    assert_eq!(f.cell(1, 1), Cell::Black);
    assert_eq!(f.cell(2, 2), Cell::White);
    let (side, p) = f.printable(0, 0).unwrap();
    assert_eq!(side, 11);
    assert!(p[..side].iter().all(|&w| w), "quiet zone");
    assert!(p[side + 1], "an ignored corner is white");
    assert!(!p[2 * side + 2], "the dark ring");
}

#[test]
fn quiet_zones() {
    let q: Vec<(usize, usize)> = ["course", "tag36h11", "tag16h5", "tagstandard52h13", "aruco_4x4_50"]
        .iter()
        .map(|n| {
            let f = lookup(n).unwrap();
            (f.quiet_zone(), f.printable(0, 0).unwrap().0)
        })
        .collect();
    assert_eq!(q, vec![(1, 10), (0, 10), (0, 8), (1, 12), (1, 8)]);
}

#[test]
fn cell_centres_in_quad_units() {
    let f = lookup("tagstandard41h12").unwrap();
    assert_eq!(f.cell_centre(2, 2), (0.1, 0.1));
    assert_eq!(f.cell_centre(0, 8), (1.3, -0.3));
    let c = lookup("course").unwrap();
    assert_eq!(c.cell_centre(7, 0), (0.0625, 0.9375));
}

#[test]
fn lookup_by_alias_and_unknown_names() {
    for (alias, name) in [
        ("DICT_4X4_50", "aruco_4x4_50"),
        ("dict_7x7_1000", "aruco_7x7_1000"),
        ("DICT_APRILTAG_36h11", "tag36h11"),
        ("DICT_APRILTAG_16H5", "tag16h5"),
        ("tagCircle21h7", "tagcircle21h7"),
        ("tagStandard52h13", "tagstandard52h13"),
        ("DICT_ARUCO_ORIGINAL", "aruco_original"),
        ("DICT_ARUCO_MIP_36h12", "aruco_mip_36h12"),
        ("  Course ", "course"),
        ("6x6_250", "aruco_6x6_250"),
    ] {
        assert_eq!(lookup(alias).unwrap().name, name, "{alias}");
    }
    let e = lookup("tag37h11").unwrap_err().to_string();
    assert!(e.contains("'tag37h11'") && e.contains("tag36h11") && e.contains("aruco_mip_36h12"), "{e}");
    let e = lookup("course").unwrap().cells_of(16, 0).unwrap_err().to_string();
    assert!(e.contains("no ID 16") && e.contains("0..=15"), "{e}");
}

#[test]
fn custom_dictionary() {
    // Two 3x3 markers far apart and not symmetric.
    let f = Family::custom("mine", 3, 1, vec![0b110_100_000, 0b011_010_111]).unwrap();
    assert_eq!((f.size, f.quad_offset, f.quad_cells, f.nbits, f.reversed), (5, 0, 5, 9, false));
    assert_eq!(f.cell(1, 1), Cell::Bit(0));
    assert_eq!(f.cell(3, 3), Cell::Bit(8));
    assert_eq!(f.cell(0, 2), Cell::Black);
    let (mh, _, _) = f.compute_min_hamming();
    assert_eq!(f.min_hamming, mh);
    assert!(mh >= 1);
    assert_eq!(f.max_correction, (mh - 1) / 2);
    let cells = white_cells(&f.cells_of(0, 1).unwrap());
    // 0b110_100_000 upright: row 1 = 1 1 0, row 2 = 1 0 0; a quarter turn clockwise puts the left column
    // (1 1 0, top to bottom) on the top row, reversed: 0 1 1.
    assert_eq!(&cells[6..9], &[0, 1, 1]);

    let e = |r: Result<Family>| r.unwrap_err().to_string();
    assert!(e(Family::custom("d", 3, 1, vec![0b110_100_000, 0b000_001_011])).contains("markers 0 and 1"));
    assert!(e(Family::custom("d", 3, 1, vec![0b110_100_000, 0b110_100_000])).contains("same marker"));
    assert!(e(Family::custom("d", 3, 1, vec![1 << 9])).contains("more than 9 bits"));
    assert!(e(Family::custom("d", 9, 1, vec![1])).contains("out of range"));
    assert!(e(Family::custom("d", 3, 0, vec![1])).contains("border"));
    assert!(e(Family::custom("d", 3, 1, vec![])).contains("no markers"));
    assert!(e(Family::custom(" ", 3, 1, vec![1])).contains("name is empty"));
    // 8x8 uses all 64 bits.
    assert!(Family::custom("big", 8, 2, vec![u64::MAX - 1, 0x0123_4567_89ab_cdef]).is_ok());
    // A symmetric code is allowed and listed.
    let s = Family::custom("sym", 2, 1, vec![0b1001, 0b1000]).unwrap();
    assert_eq!(s.symmetric, vec![0]);
}

#[test]
fn parse_errors_say_where() {
    let text = include_str!("../../data/families/course.txt");
    let line_of = |needle: &str| text.lines().position(|l| l == needle).unwrap() + 1;
    let bad = |from: &str, to: &str| {
        let t = text.replacen(from, to, 1);
        parse(&t, "x.txt").unwrap_err().to_string()
    };
    assert!(parse(text, "x.txt").is_ok());
    let e = bad("size: 8", "size: eight");
    assert!(e.starts_with(&format!("x.txt line {}: size", line_of("size: 8"))), "{e}");
    let e = bad("bbddddbb\nbbbbbbbb", "bbddddbw\nbbbbbbbb");
    assert!(e.contains("not symmetric") || e.contains("quad"), "{e}");
    let e = bad("\n6ff7\n", "\n6ff7g\n");
    assert!(e.starts_with(&format!("x.txt line {}: code \"6ff7g\"", line_of("6ff7"))), "{e}");
    let e = bad("\n6ff7\n", "\n16ff7\n");
    assert!(e.contains("more than 16 bits"), "{e}");
    let e = bad("5 5\ncodes:", "5 4\ncodes:");
    assert!(e.contains("both at (5, 4)"), "{e}");
    let e = bad("format: tagsight-family 1", "format: tagsight-family 2");
    assert!(e.contains("line 4: format"), "{e}");
    let e = bad("ncodes: 16", "ncodes: 17");
    assert!(e.contains("16 codes, ncodes is 17"), "{e}");
    let e = bad("reversed: false", "reversed: true");
    assert!(e.contains("quad: cell (0, 0) of its border is not White"), "{e}");
    let e = parse(&text.replace("codes:\n", ""), "x.txt").unwrap_err().to_string();
    assert!(e.contains("before its codes"), "{e}");
    let e = bad("licence:", "licensed:");
    assert!(e.contains("unknown key \"licensed\""), "{e}");
}
