//! The course "AR tag": an 8x8 grid of square cells.
//!
//! * the outer 2 cells on every side are black (a 2-cell border; its outer corners are the tag's corners);
//! * of the inner 4x4 (cells 2..=5), the four corner cells carry the orientation: exactly one is white,
//!   and the tag is upright when the white one is at the bottom-right (row 5, column 5);
//! * the other 8 edge cells of the inner 4x4 are white;
//! * the inner 2x2 (cells 3..=4) holds the ID, white = 1, read clockwise from the top-left cell (least
//!   significant bit) through top-right and bottom-right to bottom-left (most significant): 16 IDs.
//!
//! `../shared/data/course_artag/ref_marker.png` is ID 15 upright.
//!
//! Cells are addressed `[row][col]`, row 0 at the top of the upright tag.

/// Cells per side.
pub const GRID: usize = 8;
/// Number of distinct IDs.
pub const NUM_IDS: u32 = 16;

/// (row, col) of the ID bits, least significant first: TL, TR, BR, BL of the inner 2x2.
pub const ID_CELLS: [(usize, usize); 4] = [(3, 3), (3, 4), (4, 4), (4, 3)];
/// (row, col) of the orientation cells: TL, TR, BR, BL corners of the inner 4x4. The white one is BR
/// (index 2) in the upright tag.
pub const ORIENT_CELLS: [(usize, usize); 4] = [(2, 2), (2, 5), (5, 5), (5, 2)];
/// (row, col) of the 8 always-white edge cells of the inner 4x4.
pub const RING_CELLS: [(usize, usize); 8] = [(2, 3), (2, 4), (3, 5), (4, 5), (5, 4), (5, 3), (4, 2), (3, 2)];

/// Is cell (row, col) of the 2-cell black border?
#[inline]
pub fn is_border(row: usize, col: usize) -> bool {
    row < 2 || col < 2 || row >= GRID - 2 || col >= GRID - 2
}

/// The upright pattern of tag `id` (0..16): `true` = white. `None` for an ID out of range.
pub fn pattern(id: u32) -> Option<[[bool; GRID]; GRID]> {
    if id >= NUM_IDS {
        return None;
    }
    let mut p = [[false; GRID]; GRID];
    for &(r, c) in RING_CELLS.iter() {
        p[r][c] = true;
    }
    let (r, c) = ORIENT_CELLS[2];
    p[r][c] = true;
    for (bit, &(r, c)) in ID_CELLS.iter().enumerate() {
        p[r][c] = (id >> bit) & 1 == 1;
    }
    Some(p)
}

/// Rotates a cell grid by 90° clockwise `k` times (as the image of the tag rotates).
pub fn rotate_cw<T: Copy + Default>(g: &[[T; GRID]; GRID], k: usize) -> [[T; GRID]; GRID] {
    let mut out = *g;
    for _ in 0..(k % 4) {
        let src = out;
        for r in 0..GRID {
            for c in 0..GRID {
                // Clockwise: new[r][c] = old[GRID-1-c][r].
                out[r][c] = src[GRID - 1 - c][r];
            }
        }
    }
    out
}

#[cfg(test)]
/// Reads the ID from an upright pattern, checking every structural cell. `None` when any border cell
/// is white, any ring cell black, or the orientation cells are not exactly "BR white".
pub fn read_upright(p: &[[bool; GRID]; GRID]) -> Option<u32> {
    for r in 0..GRID {
        for c in 0..GRID {
            if is_border(r, c) && p[r][c] {
                return None;
            }
        }
    }
    if RING_CELLS.iter().any(|&(r, c)| !p[r][c]) {
        return None;
    }
    for (i, &(r, c)) in ORIENT_CELLS.iter().enumerate() {
        if p[r][c] != (i == 2) {
            return None;
        }
    }
    Some(ID_CELLS.iter().enumerate().map(|(b, &(r, c))| (p[r][c] as u32) << b).sum())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ref_marker_is_id_15() {
        // The reference image's inner 4x4, read off ../shared/data/course_artag/ref_marker.png.
        let p = pattern(15).unwrap();
        let inner: Vec<Vec<u8>> = (2..6).map(|r| (2..6).map(|c| p[r][c] as u8).collect()).collect();
        assert_eq!(inner, vec![vec![0, 1, 1, 0], vec![1, 1, 1, 1], vec![1, 1, 1, 1], vec![0, 1, 1, 1]]);
    }

    #[test]
    fn every_id_round_trips_and_only_upright_reads() {
        for id in 0..NUM_IDS {
            let p = pattern(id).unwrap();
            assert_eq!(read_upright(&p), Some(id));
            for k in 1..4 {
                assert_eq!(read_upright(&rotate_cw(&p, k)), None, "id {id} rotated {k}");
            }
        }
        assert!(pattern(16).is_none());
    }

    #[test]
    fn rotation_moves_br_to_bl() {
        let p = pattern(0).unwrap();
        let q = rotate_cw(&p, 1);
        // After one clockwise turn, the BR corner of the inner 4x4 is at the BL position.
        assert!(q[5][2]);
        assert!(!q[5][5]);
    }
}
