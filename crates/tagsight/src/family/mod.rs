//! Marker families: the course tag, AprilTag 3's families and OpenCV's ArUco dictionaries, as data.
//!
//! A [`Family`] is a layout (a square grid of cells: black, white, a data bit, or outside the marker's
//! shape), the square the detector finds in it (its *quad*), and a codebook: `codes[id]` is the upright
//! marker's data bits, bit 0 the most significant, white = 1. Decoding any family is then the same
//! search over codes x rotations.
//!
//! The built-in families are data files under `crates/tagsight/data/families/` (one per family, their
//! format in [`parse`]), written from the published definitions and checked by
//! `tools/gen_families.py`, embedded in the library and parsed on first use. [`lookup`] finds one by
//! name, case-insensitively, also under OpenCV's names (`DICT_4X4_50`, `DICT_APRILTAG_36h11`);
//! [`Family::custom`] builds a user's ArUco-style dictionary.
//!
//! Conventions (as in [`crate::tag`]): cells `[row][col]` of the upright marker, row 0 at the top;
//! a rotation is a number of quarter turns clockwise, as the image of the marker rotates; `true` (or
//! `Some(true)`) = white.
//!
//! One convention differs between the sources: OpenCV draws AprilTag's tag16h5, tag25h9 and tag36h11
//! (its `DICT_APRILTAG_*`) rotated by 180°. tagsight keeps AprilTag's upright (the family's own
//! definition, its published images, AprilTag's detector), so an OpenCV-drawn `DICT_APRILTAG_36h11`
//! marker is `cells_of(id, 2)` here and OpenCV reports its corners starting from our BR corner.
//! See docs/families.md.

mod builtin;
mod parse;

pub use builtin::{lookup, names};
pub use parse::parse;

use crate::error::{invalid, Result};

/// What a cell of a marker's layout is (upright marker, row-major).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cell {
    /// Always black.
    Black,
    /// Always white.
    White,
    /// A data bit: the index into the code, 0 = the code's most significant bit (white = 1).
    Bit(u16),
    /// Outside the marker's shape (e.g. tagCircle21h7's corners): neither printed nor read. Printed
    /// markers leave it white (paper).
    Ignore,
}

/// A marker family: layout, detected square and codebook. Built by [`parse`] (the data files),
/// [`lookup`] (the built-in families) or [`Family::custom`]; the constructors check that the fields
/// agree with each other, so change them only through those.
#[derive(Debug, Clone)]
pub struct Family {
    /// Canonical lower-case name: "course", "tag36h11", "aruco_4x4_50", ...
    pub name: String,
    /// Other names [`lookup`] accepts (lower-case), e.g. "dict_4x4_50".
    pub aliases: Vec<String>,
    /// Cells per side of the whole layout grid.
    pub size: usize,
    /// Cells from the layout's top-left to the detected square's outer edge.
    pub quad_offset: usize,
    /// Side of the detected square, in cells. Its outer edge is the marker's corners (TL, TR, BR, BL
    /// of the upright marker) and its side the `tag_size` of a pose.
    pub quad_cells: usize,
    /// True when the detected square is LIGHT on a dark surround (AprilTag's `reversed_border`:
    /// tagCircle21h7, tagStandard41h12, tagStandard52h13, whose data bits lie also outside it).
    pub reversed: bool,
    /// The layout, `size * size` cells row-major.
    pub cells: Vec<Cell>,
    /// Number of data bits (at most 64).
    pub nbits: usize,
    /// `codes[id]`: the upright marker's bits, bit 0 (of [`Cell::Bit`]) the most significant of the
    /// `nbits` low bits, white = 1.
    pub codes: Vec<u64>,
    /// Minimum Hamming distance over all pairs of codes and all their rotations, and of each code to
    /// its own rotations (except the [`symmetric`](Self::symmetric) IDs').
    pub min_hamming: u32,
    /// IDs whose code equals one of its own rotations, so that their orientation cannot be read (only
    /// ARUCO_ORIGINAL's ID 1023 among the built-in families, symmetric under 180°).
    pub symmetric: Vec<u32>,
    /// Default maximum number of corrected bits: AprilTag 3's default (2) for its families, OpenCV's
    /// `maxCorrectionBits` for its dictionaries, 0 for the course tag.
    pub max_correction: u32,
    /// Where the data come from.
    pub source: String,
    /// The data's licence.
    pub licence: String,
    /// `perm[k][i]`: the bit of the upright code read at bit `i`'s cell of the marker turned `k`
    /// quarter turns clockwise.
    perm: [Vec<u16>; 4],
}

/// Number of differing bits.
#[inline]
pub fn hamming(a: u64, b: u64) -> u32 {
    (a ^ b).count_ones()
}

impl Family {
    /// Number of codes (IDs `0..ncodes`).
    pub fn ncodes(&self) -> usize {
        self.codes.len()
    }

    /// The cell at `(row, col)` of the upright layout.
    pub fn cell(&self, row: usize, col: usize) -> Cell {
        self.cells[row * self.size + col]
    }

    /// `(row, col)` of every data bit, bit 0 first.
    pub fn bit_cells(&self) -> Vec<(usize, usize)> {
        let mut out = vec![(0, 0); self.nbits];
        for (k, c) in self.cells.iter().enumerate() {
            if let Cell::Bit(b) = *c {
                out[b as usize] = (k / self.size, k % self.size);
            }
        }
        out
    }

    /// The centre of cell `(row, col)` in the detected square's coordinates: (0, 0) its top-left
    /// corner, (1, 1) its bottom-right (outside 0..1 for cells outside the quad).
    pub fn cell_centre(&self, row: usize, col: usize) -> (f64, f64) {
        let q = self.quad_cells as f64;
        ((col as f64 + 0.5 - self.quad_offset as f64) / q, (row as f64 + 0.5 - self.quad_offset as f64) / q)
    }

    fn code(&self, id: usize) -> Result<u64> {
        match self.codes.get(id) {
            Some(&c) => Ok(c),
            None => invalid(format!("{}: no ID {id} (IDs 0..={})", self.name, self.codes.len() - 1)),
        }
    }

    /// The code read, in upright bit order, off a marker of code `code` turned `rotation` quarter turns
    /// clockwise: `cells_of(id, k)` at the data cells is `rotated_code(codes[id], k)`. The decoder reads
    /// the bits once in the detected square's frame and compares them with the four rotations.
    pub fn rotated_code(&self, code: u64, rotation: usize) -> u64 {
        let perm = &self.perm[rotation % 4];
        let nb = self.nbits;
        let mut out = 0u64;
        for (i, &j) in perm.iter().enumerate() {
            out |= ((code >> (nb - 1 - j as usize)) & 1) << (nb - 1 - i);
        }
        out
    }

    /// The black/white pattern of marker `id` turned `rotation` quarter turns clockwise (as the image
    /// of the marker rotates; `new[r][c] = old[size-1-c][r]`, as [`crate::tag::rotate_cw`]):
    /// `size * size` cells row-major, `Some(true)` white, `None` for [`Cell::Ignore`].
    pub fn cells_of(&self, id: usize, rotation: usize) -> Result<Vec<Option<bool>>> {
        let code = self.code(id)?;
        let n = self.size;
        let upright: Vec<Option<bool>> = self
            .cells
            .iter()
            .map(|c| match *c {
                Cell::Black => Some(false),
                Cell::White => Some(true),
                Cell::Bit(b) => Some((code >> (self.nbits - 1 - b as usize)) & 1 == 1),
                Cell::Ignore => None,
            })
            .collect();
        Ok(rotate_grid(&upright, n, rotation))
    }

    /// White cells to add around the layout for a printed marker: 1 when its outer ring has a cell
    /// that can be black (a black border's quiet zone; a reversed family's outer data bits), else 0
    /// (AprilTag's classic families carry their white ring in the layout).
    pub fn quiet_zone(&self) -> usize {
        let n = self.size;
        let outer = (0..n).flat_map(|i| [(0, i), (n - 1, i), (i, 0), (i, n - 1)]);
        let mut needs = false;
        for (r, c) in outer {
            if matches!(self.cell(r, c), Cell::Black | Cell::Bit(_)) {
                needs = true;
            }
        }
        needs as usize
    }

    /// The printable pattern of marker `id` turned `rotation` quarter turns: the layout with its
    /// [`quiet_zone`](Self::quiet_zone) of white around it, [`Cell::Ignore`] white. Returns the side in
    /// cells and the cells row-major, `true` = white.
    pub fn printable(&self, id: usize, rotation: usize) -> Result<(usize, Vec<bool>)> {
        let cells = self.cells_of(id, rotation)?;
        let q = self.quiet_zone();
        let n = self.size;
        let side = n + 2 * q;
        let mut out = vec![true; side * side];
        for r in 0..n {
            for c in 0..n {
                out[(r + q) * side + c + q] = cells[r * n + c].unwrap_or(true);
            }
        }
        Ok((side, out))
    }

    /// A user's ArUco-style dictionary: `marker_size` x `marker_size` data bits (at most 8 x 8) inside a
    /// black border `border_bits` cells wide; `codes[id]` holds the bits row-major, the top-left cell
    /// the most significant of the `marker_size²` low bits, white = 1 (OpenCV's bit order). The
    /// detected square is the whole black border. The minimum Hamming distance is computed;
    /// `max_correction` defaults to `(min_hamming - 1) / 2`.
    ///
    /// Errors: no codes, a size out of range, a code with bits beyond `marker_size²`, two codes equal
    /// up to rotation.
    pub fn custom(name: &str, marker_size: usize, border_bits: usize, codes: Vec<u64>) -> Result<Family> {
        let name = name.trim();
        if name.is_empty() {
            return invalid("custom dictionary: the name is empty");
        }
        if !(1..=8).contains(&marker_size) {
            return invalid(format!("{name}: marker size {marker_size} out of range (1..=8 bits per side)"));
        }
        if !(1..=8).contains(&border_bits) {
            return invalid(format!("{name}: border of {border_bits} cells out of range (1..=8)"));
        }
        if codes.is_empty() {
            return invalid(format!("{name}: no markers"));
        }
        let nbits = marker_size * marker_size;
        for (id, &c) in codes.iter().enumerate() {
            if nbits < 64 && c >> nbits != 0 {
                return invalid(format!("{name}: code of marker {id} ({c:#x}) has more than {nbits} bits"));
            }
        }
        let size = marker_size + 2 * border_bits;
        let mut cells = vec![Cell::Black; size * size];
        for r in 0..marker_size {
            for c in 0..marker_size {
                cells[(r + border_bits) * size + c + border_bits] = Cell::Bit((r * marker_size + c) as u16);
            }
        }
        let mut fam = Family {
            name: name.to_string(),
            aliases: Vec::new(),
            size,
            quad_offset: 0,
            quad_cells: size,
            reversed: false,
            cells,
            nbits,
            codes,
            min_hamming: 0,
            symmetric: Vec::new(),
            max_correction: 0,
            source: "custom dictionary".to_string(),
            licence: String::new(),
            perm: Default::default(),
        };
        fam.perm =
            rotation_perms(&fam.cells, size, nbits).map_err(|m| crate::Error::Invalid(format!("{name}: {m}")))?;
        let (mh, symmetric, closest) = fam.compute_min_hamming();
        if mh == 0 {
            let (a, b, k) = closest;
            return invalid(format!(
                "{name}: markers {a} and {b} are the same marker{}",
                if k == 0 { String::new() } else { format!(" rotated {}°", 90 * k) }
            ));
        }
        fam.min_hamming = mh;
        fam.symmetric = symmetric;
        fam.max_correction = (mh - 1) / 2;
        Ok(fam)
    }

    /// Recomputes the minimum Hamming distance (see [`min_hamming`](Self::min_hamming)): returns it, the
    /// symmetric IDs, and the closest pair `(a, b, rotation)` (a < b; `b` turned `rotation` quarter
    /// turns; `(a, a, k)` when it is a code and its own rotation). O(ncodes² · 4), in parallel.
    pub fn compute_min_hamming(&self) -> (u32, Vec<u32>, (usize, usize, usize)) {
        use rayon::prelude::*;
        let n = self.codes.len();
        let rots: Vec<[u64; 4]> = self.codes.iter().map(|&c| [0, 1, 2, 3].map(|k| self.rotated_code(c, k))).collect();
        let mut symmetric = Vec::new();
        let mut best = (self.nbits as u32 + 1, (0, 0, 0));
        for (i, r) in rots.iter().enumerate() {
            if (1..4).any(|k| r[k] == r[0]) {
                symmetric.push(i as u32);
                continue;
            }
            for (k, &rk) in r.iter().enumerate().skip(1) {
                let d = hamming(r[0], rk);
                if d < best.0 {
                    best = (d, (i, i, k));
                }
            }
        }
        let pairs = (0..n)
            .into_par_iter()
            .with_min_len(64)
            .map(|i| {
                let ci = rots[i][0];
                let mut b = (u32::MAX, (i, i, 0));
                for (j, rj) in rots.iter().enumerate().skip(i + 1) {
                    for (k, &c) in rj.iter().enumerate() {
                        let d = hamming(ci, c);
                        if d < b.0 {
                            b = (d, (i, j, k));
                        }
                    }
                }
                b
            })
            .min_by_key(|b| (b.0, b.1));
        if let Some(p) = pairs {
            if p.0 < best.0 {
                best = p;
            }
        }
        (best.0.min(self.nbits as u32), symmetric, best.1)
    }
}

/// Rotates a row-major `n` x `n` grid `k` quarter turns clockwise: `new[r][c] = old[n-1-c][r]`.
pub fn rotate_grid<T: Clone>(g: &[T], n: usize, k: usize) -> Vec<T> {
    let mut out = g.to_vec();
    for _ in 0..(k % 4) {
        let src = out.clone();
        for r in 0..n {
            for c in 0..n {
                out[r * n + c] = src[(n - 1 - c) * n + r].clone();
            }
        }
    }
    out
}

/// The bit permutations of the four rotations (see `Family::perm`); an error when the layout is not
/// the same under a quarter turn (a data cell would land on a non-data cell).
fn rotation_perms(cells: &[Cell], n: usize, nbits: usize) -> std::result::Result<[Vec<u16>; 4], String> {
    let mut perms: [Vec<u16>; 4] = Default::default();
    for (k, perm) in perms.iter_mut().enumerate() {
        let rotated = rotate_grid(cells, n, k);
        *perm = vec![0; nbits];
        for (idx, (now, then)) in cells.iter().zip(rotated.iter()).enumerate() {
            match (*now, *then) {
                (Cell::Bit(i), Cell::Bit(j)) => perm[i as usize] = j,
                (a, b) if std::mem::discriminant(&a) == std::mem::discriminant(&b) => {}
                _ => {
                    return Err(format!(
                        "the layout is not symmetric under a quarter turn (cell ({}, {}))",
                        idx / n,
                        idx % n
                    ))
                }
            }
        }
    }
    Ok(perms)
}

#[cfg(test)]
mod tests;
