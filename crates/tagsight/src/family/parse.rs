//! The family data file format (`crates/tagsight/data/families/*.txt`, written by
//! `tools/gen_families.py`).
//!
//! A text file of lines; `#` starts a comment line, blank lines are skipped. First a header of
//! `key: value` lines, then three sections, each opened by its own line:
//!
//! ```text
//! format: tagsight-family 1
//! name: tag36h11                 canonical lower-case name
//! aliases: dict_apriltag_36h11   other names, space-separated (may be empty)
//! size: 10                       cells per side of the layout
//! quad: 1 8                      offset and side, in cells, of the detected square
//! reversed: false                true when the detected square is light on a dark surround
//! nbits: 36
//! ncodes: 587
//! min_hamming: 11                over all pairs of codes and rotations (checked by the tests)
//! symmetric:                     IDs equal to one of their own rotations (space-separated)
//! max_correction: 2
//! source: ...                    (repeatable; the lines are joined)
//! licence: ...
//! check: ...                     what the generator verified (repeatable; not read)
//! layout:
//! wwwwwwwwww                     `size` rows of `size` cells: b black, w white, d data bit,
//! ...                            x outside the marker's shape
//! bits:
//! 2 2                            `nbits` lines "row col": the cell of code bit i, bit 0 the most
//! ...                            significant; every d cell exactly once
//! codes:
//! d7e00984b                      `ncodes` lines, hex, codes[id], white = 1, upright
//! ```
//!
//! The parser checks everything but `min_hamming` (quadratic in the number of codes; the tests
//! recompute it): the sections' sizes, that the bits cover the d cells, that the codes fit in `nbits`,
//! that the layout is the same under a quarter turn, and that the quad is a black square on white (a
//! white one on black when `reversed`).

use super::{rotation_perms, Cell, Family};
use crate::error::{invalid, Result};

/// The file format version this parser reads.
pub const FORMAT: &str = "tagsight-family 1";

const KEYS: [&str; 14] = [
    "format",
    "name",
    "aliases",
    "size",
    "quad",
    "reversed",
    "nbits",
    "ncodes",
    "min_hamming",
    "symmetric",
    "max_correction",
    "source",
    "licence",
    "check",
];

/// Parses a family data file. `origin` names the file in error messages, which also give the line.
pub fn parse(text: &str, origin: &str) -> Result<Family> {
    let err =
        |line: usize, msg: String| -> crate::Error { crate::Error::Invalid(format!("{origin} line {line}: {msg}")) };
    let mut head: Vec<(&str, &str, usize)> = Vec::new();
    let mut section = "";
    let mut layout: Vec<(&str, usize)> = Vec::new();
    let mut bits: Vec<(&str, usize)> = Vec::new();
    let mut codes: Vec<(&str, usize)> = Vec::new();
    let mut last = 0;
    for (i, raw) in text.lines().enumerate() {
        let no = i + 1;
        last = no;
        let line = raw.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        match line {
            "layout:" | "bits:" | "codes:" => {
                let want = match section {
                    "" => "layout:",
                    "layout" => "bits:",
                    "bits" => "codes:",
                    _ => "",
                };
                if line != want {
                    return Err(err(no, format!("section {line} out of order (expected {want})")));
                }
                section = &line[..line.len() - 1];
                continue;
            }
            _ => {}
        }
        match section {
            "" => {
                let Some((k, v)) = line.split_once(':') else {
                    return Err(err(no, format!("expected 'key: value' or 'layout:', found {line:?}")));
                };
                let k = k.trim();
                if !KEYS.contains(&k) {
                    return Err(err(no, format!("unknown key {k:?}")));
                }
                if k != "source" && k != "check" && head.iter().any(|h| h.0 == k) {
                    return Err(err(no, format!("{k} given twice")));
                }
                head.push((k, v.trim(), no));
            }
            "layout" => layout.push((line, no)),
            "bits" => bits.push((line, no)),
            _ => codes.push((line, no)),
        }
    }
    if section != "codes" {
        return Err(err(last, "the file ends before its codes: section".into()));
    }
    let get = |k: &str| -> Result<(&str, usize)> {
        match head.iter().find(|h| h.0 == k) {
            Some(h) => Ok((h.1, h.2)),
            None => invalid(format!("{origin}: no {k}: line in the header")),
        }
    };
    let num = |k: &str| -> Result<usize> {
        let (v, no) = get(k)?;
        v.parse::<usize>().map_err(|_| err(no, format!("{k}: expected a non-negative integer, found {v:?}")))
    };
    let (format, fno) = get("format")?;
    if format != FORMAT {
        return Err(err(fno, format!("format {format:?}, this version reads {FORMAT:?}")));
    }
    let name = get("name")?.0.to_string();
    if name.is_empty() || name != name.to_lowercase() || name.contains(char::is_whitespace) {
        return Err(err(get("name")?.1, format!("name {name:?} must be one lower-case word")));
    }
    let aliases: Vec<String> = get("aliases")?.0.split_whitespace().map(|s| s.to_lowercase()).collect();
    let size = num("size")?;
    let nbits = num("nbits")?;
    let ncodes = num("ncodes")?;
    let min_hamming = num("min_hamming")? as u32;
    let max_correction = num("max_correction")? as u32;
    let (quad, qno) = get("quad")?;
    let q: Vec<usize> = quad.split_whitespace().filter_map(|s| s.parse().ok()).collect();
    let [quad_offset, quad_cells] = q[..] else {
        return Err(err(qno, format!("quad: expected 'offset side', found {quad:?}")));
    };
    let (rev, rno) = get("reversed")?;
    let reversed = match rev {
        "true" => true,
        "false" => false,
        _ => return Err(err(rno, format!("reversed: expected true or false, found {rev:?}"))),
    };
    let (sym, sno) = get("symmetric")?;
    let symmetric: Vec<u32> = sym
        .split_whitespace()
        .map(|s| s.parse::<u32>().map_err(|_| err(sno, format!("symmetric: {s:?} is not an ID"))))
        .collect::<Result<_>>()?;
    if size == 0 || size > 64 {
        return Err(err(get("size")?.1, format!("size {size} out of range 1..=64")));
    }
    if !(1..=64).contains(&nbits) {
        return Err(err(get("nbits")?.1, format!("nbits {nbits} out of range 1..=64")));
    }
    if quad_cells < 3 || quad_offset + quad_cells > size {
        return Err(err(qno, format!("quad {quad_offset}+{quad_cells} does not fit in a layout of {size}")));
    }

    // Layout.
    if layout.len() != size {
        let no = layout.last().map_or(last, |l| l.1);
        return Err(err(no, format!("layout has {} rows, size is {size}", layout.len())));
    }
    let mut cells = Vec::with_capacity(size * size);
    for &(row, no) in &layout {
        if row.chars().count() != size {
            return Err(err(no, format!("layout row of {} cells, size is {size}", row.chars().count())));
        }
        for ch in row.chars() {
            cells.push(match ch {
                'b' => Cell::Black,
                'w' => Cell::White,
                'd' => Cell::Bit(u16::MAX),
                'x' => Cell::Ignore,
                _ => return Err(err(no, format!("layout cell {ch:?} (expected b, w, d or x)"))),
            });
        }
    }

    // Bits.
    if bits.len() != nbits {
        let no = bits.last().map_or(last, |l| l.1);
        return Err(err(no, format!("{} bit positions, nbits is {nbits}", bits.len())));
    }
    for (i, &(line, no)) in bits.iter().enumerate() {
        let rc: Vec<usize> = line.split_whitespace().filter_map(|s| s.parse().ok()).collect();
        let [r, c] = rc[..] else {
            return Err(err(no, format!("expected 'row col', found {line:?}")));
        };
        if r >= size || c >= size {
            return Err(err(no, format!("bit {i} at ({r}, {c}) is outside the {size}x{size} layout")));
        }
        match cells[r * size + c] {
            Cell::Bit(u16::MAX) => cells[r * size + c] = Cell::Bit(i as u16),
            Cell::Bit(j) => return Err(err(no, format!("bits {j} and {i} are both at ({r}, {c})"))),
            _ => return Err(err(no, format!("bit {i} at ({r}, {c}) is not a d cell of the layout"))),
        }
    }
    if let Some(k) = cells.iter().position(|c| *c == Cell::Bit(u16::MAX)) {
        return Err(err(layout[k / size].1, format!("the d cell at ({}, {}) has no bit", k / size, k % size)));
    }

    // Codes.
    if codes.len() != ncodes {
        let no = codes.last().map_or(last, |l| l.1);
        return Err(err(no, format!("{} codes, ncodes is {ncodes}", codes.len())));
    }
    let mut cv = Vec::with_capacity(ncodes);
    for &(line, no) in &codes {
        let c = u64::from_str_radix(line, 16).map_err(|_| err(no, format!("code {line:?} is not hexadecimal")))?;
        if nbits < 64 && c >> nbits != 0 {
            return Err(err(no, format!("code {line} has more than {nbits} bits")));
        }
        cv.push(c);
    }
    if let Some(&s) = symmetric.iter().find(|&&s| s as usize >= ncodes) {
        return Err(err(sno, format!("symmetric: ID {s} out of range (ncodes {ncodes})")));
    }

    let perm = rotation_perms(&cells, size, nbits).map_err(|m| err(layout[0].1, m))?;

    // The detected square: its ring of cells is black (white when reversed), the ring just outside it
    // white (black), where the layout has it.
    let ring = |off: usize, side: usize| -> Vec<(usize, usize)> {
        let e = off + side - 1;
        (off..=e).flat_map(|i| [(off, i), (e, i), (i, off), (i, e)]).collect()
    };
    let (inside, outside) = if reversed { (Cell::White, Cell::Black) } else { (Cell::Black, Cell::White) };
    for (r, c) in ring(quad_offset, quad_cells) {
        if cells[r * size + c] != inside {
            return Err(err(qno, format!("quad: cell ({r}, {c}) of its border is not {inside:?}")));
        }
    }
    if quad_offset > 0 {
        for (r, c) in ring(quad_offset - 1, quad_cells + 2) {
            if cells[r * size + c] != outside {
                return Err(err(qno, format!("quad: cell ({r}, {c}) around it is not {outside:?}")));
            }
        }
    }

    let join = |k: &str| head.iter().filter(|h| h.0 == k).map(|h| h.1).collect::<Vec<_>>().join(" ");
    Ok(Family {
        name,
        aliases,
        size,
        quad_offset,
        quad_cells,
        reversed,
        cells,
        nbits,
        codes: cv,
        min_hamming,
        symmetric,
        max_correction,
        source: join("source"),
        licence: join("licence"),
        perm,
    })
}
