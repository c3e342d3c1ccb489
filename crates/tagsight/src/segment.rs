//! Stage 2 — connected components of the black pixels (8-connected), by union-find over row runs.
//!
//! Each component reports its area, bounding box and the first pixel in scan order (its top-most,
//! then left-most pixel), from which the quad stage traces the outer boundary. The white pixels'
//! 4-connected components (the holes of the black ones) can come from the same row scan
//! ([`segment_with_holes`]): the quad stage seeds occluded borders from the white inside of a tag.

use crate::image::ImageBuf;
use crate::threshold::BLACK;

#[derive(Clone, Debug, PartialEq)]
/// Parameters of the segment stage (set by the detector from `min_tag_size`).
pub struct SegmentParams {
    /// Components with fewer pixels are dropped.
    pub min_area: usize,
    /// Components whose bounding box is narrower or shorter than this are dropped.
    pub min_extent: usize,
    /// Components touching the image border are dropped (a tag cut by the border has no trustworthy
    /// corners).
    pub drop_border: bool,
}

impl Default for SegmentParams {
    fn default() -> Self {
        Self { min_area: 12, min_extent: 5, drop_border: true }
    }
}

#[derive(Clone, Debug, PartialEq)]
/// One connected component of black pixels.
pub struct Component {
    /// Number of pixels.
    pub area: usize,
    /// Bounding box: first column.
    pub x0: usize,
    /// Bounding box: first row.
    pub y0: usize,
    /// Bounding box: one past the last column.
    pub x1: usize,
    /// Bounding box: one past the last row.
    pub y1: usize,
    /// First pixel in scan order (top-most row, left-most pixel in it).
    pub start: (usize, usize),
}

#[derive(Clone, Copy)]
struct Run {
    y: u32,
    x0: u32,
    x1: u32, // exclusive
}

fn find(parent: &mut [u32], mut i: u32) -> u32 {
    while parent[i as usize] != i {
        let p = parent[i as usize];
        parent[i as usize] = parent[p as usize];
        i = p;
    }
    i
}

fn union(parent: &mut [u32], a: u32, b: u32) {
    let ra = find(parent, a);
    let rb = find(parent, b);
    if ra != rb {
        // Keep the smaller index as root: it is the first run in scan order.
        let (lo, hi) = if ra < rb { (ra, rb) } else { (rb, ra) };
        parent[hi as usize] = lo;
    }
}

/// Both colours' row runs of a binary image, in one pass: `[black, white]`, each with the index of
/// every row's first run (and one past the last row's).
struct Runs {
    runs: [Vec<Run>; 2],
    row_start: [Vec<usize>; 2],
}

fn scan(binary: &ImageBuf) -> Runs {
    let (w, h) = (binary.width, binary.height);
    let mut out =
        Runs { runs: [Vec::new(), Vec::new()], row_start: [Vec::with_capacity(h + 1), Vec::with_capacity(h + 1)] };
    for y in 0..h {
        out.row_start[0].push(out.runs[0].len());
        out.row_start[1].push(out.runs[1].len());
        let row = &binary.data[y * w..(y + 1) * w];
        scan_row(row, y as u32, &mut out.runs);
    }
    out.row_start[0].push(out.runs[0].len());
    out.row_start[1].push(out.runs[1].len());
    out
}

/// One row's runs, pushed onto `runs[0]` (black) and `runs[1]` (white). Eight pixels at a time: the
/// bytes that differ from their left neighbour are the candidate colour changes.
fn scan_row(row: &[u8], y: u32, runs: &mut [Vec<Run>; 2]) {
    let w = row.len();
    if w == 0 {
        return;
    }
    let mut start = 0usize;
    let mut black = row[0] == BLACK;
    let push = |runs: &mut [Vec<Run>; 2], s: usize, e: usize, black: bool| {
        runs[usize::from(!black)].push(Run { y, x0: s as u32, x1: e as u32 });
    };
    let mut x = 1;
    while x + 8 <= w {
        let a = u64::from_le_bytes(row[x..x + 8].try_into().expect("8 bytes"));
        let b = u64::from_le_bytes(row[x - 1..x + 7].try_into().expect("8 bytes"));
        let mut t = a ^ b;
        if t != 0 {
            // Bit 0 of each byte: whether any bit of that byte differs.
            t |= t >> 4;
            t |= t >> 2;
            t |= t >> 1;
            t &= 0x0101_0101_0101_0101;
            while t != 0 {
                let pos = x + (t.trailing_zeros() / 8) as usize;
                t &= t - 1;
                if (row[pos] == BLACK) != black {
                    push(runs, start, pos, black);
                    start = pos;
                    black = !black;
                }
            }
        }
        x += 8;
    }
    for (pos, &v) in row.iter().enumerate().skip(x) {
        if (v == BLACK) != black {
            push(runs, start, pos, black);
            start = pos;
            black = !black;
        }
    }
    push(runs, start, w, black);
}

/// Union-find over the runs of one colour: 8-connected (runs of adjacent rows that touch diagonally are
/// joined) or 4-connected (they must share a column). The parent array, roots the first run in scan order.
fn unite(runs: &[Run], row_start: &[usize], eight: bool) -> Vec<u32> {
    let h = row_start.len() - 1;
    let mut parent: Vec<u32> = (0..runs.len() as u32).collect();
    let d = u32::from(eight);
    for y in 1..h {
        let (a0, a1) = (row_start[y - 1], row_start[y]);
        let (b0, b1) = (row_start[y], row_start[y + 1]);
        let mut i = a0;
        for j in b0..b1 {
            let rb = runs[j];
            // Skip runs of the previous row that end before this one starts (8-connectivity: touch
            // diagonally when prev.x1 == rb.x0).
            while i < a1 && runs[i].x1 + d <= rb.x0 {
                i += 1;
            }
            let mut k = i;
            while k < a1 && runs[k].x0 < rb.x1 + d {
                union(&mut parent, j as u32, k as u32);
                k += 1;
            }
        }
    }
    parent
}

/// Finds the 8-connected components of [`BLACK`] pixels in a binary image.
pub fn segment(binary: &ImageBuf, params: &SegmentParams) -> Vec<Component> {
    let r = scan(binary);
    black_components(binary, &r, params)
}

/// [`segment`] and [`white_components`] (with `min_area` 2, `min_extent` 1 and `max_extent`), the binary
/// image scanned once.
pub fn segment_with_holes(
    binary: &ImageBuf,
    params: &SegmentParams,
    max_extent: usize,
) -> (Vec<Component>, WhiteComponents) {
    let r = scan(binary);
    (black_components(binary, &r, params), white_of(binary, &r, 2, 1, max_extent))
}

fn black_components(binary: &ImageBuf, r: &Runs, params: &SegmentParams) -> Vec<Component> {
    let (w, h) = (binary.width, binary.height);
    let runs = &r.runs[0];
    let mut parent = unite(runs, &r.row_start[0], true);
    // Gather stats per root.
    let mut index_of_root: Vec<u32> = vec![u32::MAX; runs.len()];
    let mut comps: Vec<Component> = Vec::new();
    for i in 0..runs.len() {
        let r = find(&mut parent, i as u32) as usize;
        let run = runs[i];
        let ci = if index_of_root[r] == u32::MAX {
            index_of_root[r] = comps.len() as u32;
            let rr = runs[r];
            comps.push(Component {
                area: 0,
                x0: usize::MAX,
                y0: usize::MAX,
                x1: 0,
                y1: 0,
                start: (rr.x0 as usize, rr.y as usize),
            });
            comps.len() - 1
        } else {
            index_of_root[r] as usize
        };
        let c = &mut comps[ci];
        c.area += (run.x1 - run.x0) as usize;
        c.x0 = c.x0.min(run.x0 as usize);
        c.x1 = c.x1.max(run.x1 as usize);
        c.y0 = c.y0.min(run.y as usize);
        c.y1 = c.y1.max(run.y as usize + 1);
    }
    comps.retain(|c| {
        c.area >= params.min_area
            && c.x1 - c.x0 >= params.min_extent
            && c.y1 - c.y0 >= params.min_extent
            && !(params.drop_border && (c.x0 == 0 || c.y0 == 0 || c.x1 == w || c.y1 == h))
    });
    comps
}

/// A component of white pixels, 4-connected (so that the components of white pixels enclosed by an
/// 8-connected black component are its holes), with its row runs.
#[derive(Clone, Debug, PartialEq)]
pub struct WhiteComponent {
    /// Number of pixels.
    pub area: usize,
    /// Bounding box: first column.
    pub x0: usize,
    /// Bounding box: first row.
    pub y0: usize,
    /// Bounding box: one past the last column.
    pub x1: usize,
    /// Bounding box: one past the last row.
    pub y1: usize,
    /// Its runs: the range of [`WhiteComponents::runs`] that holds them.
    pub runs: std::ops::Range<usize>,
}

/// The result of [`white_components`]: the components and their runs.
#[derive(Clone, Debug, PartialEq)]
pub struct WhiteComponents {
    /// The components.
    pub comps: Vec<WhiteComponent>,
    /// The components' runs `(row, first column, one past the last column)`, each component's together
    /// in scan order.
    pub runs: Vec<(u32, u32, u32)>,
}

impl WhiteComponents {
    /// The runs of component `c`.
    pub fn runs_of(&self, c: &WhiteComponent) -> &[(u32, u32, u32)] {
        &self.runs[c.runs.clone()]
    }
}

/// Finds the 4-connected components of white (non-[`BLACK`]) pixels in a binary image that do not
/// touch the image border, at least `min_area` pixels and `min_extent` wide and tall, at most
/// `max_extent` either way (the white inside of a tag's border: see `quad::fit_from_hole`).
pub fn white_components(binary: &ImageBuf, min_area: usize, min_extent: usize, max_extent: usize) -> WhiteComponents {
    white_of(binary, &scan(binary), min_area, min_extent, max_extent)
}

fn white_of(binary: &ImageBuf, r: &Runs, min_area: usize, min_extent: usize, max_extent: usize) -> WhiteComponents {
    let (w, h) = (binary.width, binary.height);
    let runs = &r.runs[1];
    let mut parent = unite(runs, &r.row_start[1], false);
    // Stats per root first; runs gathered only for the components kept.
    const NONE: u32 = u32::MAX;
    let mut stat_of_root: Vec<u32> = vec![NONE; runs.len()];
    let mut stats: Vec<(usize, usize, usize, usize, usize)> = Vec::new(); // area, x0, y0, x1, y1
    let mut root_of: Vec<u32> = Vec::with_capacity(runs.len());
    for i in 0..runs.len() {
        let r = find(&mut parent, i as u32) as usize;
        root_of.push(r as u32);
        let run = runs[i];
        if stat_of_root[r] == NONE {
            stat_of_root[r] = stats.len() as u32;
            stats.push((0, usize::MAX, usize::MAX, 0, 0));
        }
        let s = &mut stats[stat_of_root[r] as usize];
        s.0 += (run.x1 - run.x0) as usize;
        s.1 = s.1.min(run.x0 as usize);
        s.2 = s.2.min(run.y as usize);
        s.3 = s.3.max(run.x1 as usize);
        s.4 = s.4.max(run.y as usize + 1);
    }
    let mut out_of_stat: Vec<u32> = vec![NONE; stats.len()];
    let mut out: Vec<WhiteComponent> = Vec::new();
    let mut start = 0usize;
    for (k, &(area, x0, y0, x1, y1)) in stats.iter().enumerate() {
        let (bw, bh) = (x1 - x0, y1 - y0);
        if area >= min_area
            && bw >= min_extent
            && bh >= min_extent
            && bw <= max_extent
            && bh <= max_extent
            && !(x0 == 0 || y0 == 0 || x1 == w || y1 == h)
        {
            out_of_stat[k] = out.len() as u32;
            // Its runs: counted below, placed after the previous component's.
            out.push(WhiteComponent { area, x0, y0, x1, y1, runs: start..start });
        }
    }
    for i in 0..runs.len() {
        let o = out_of_stat[stat_of_root[root_of[i] as usize] as usize];
        if o != NONE {
            out[o as usize].runs.end += 1;
        }
    }
    for c in out.iter_mut() {
        let n = c.runs.len();
        c.runs = start..start;
        start += n;
    }
    let mut kept = vec![(0u32, 0u32, 0u32); start];
    for (i, run) in runs.iter().enumerate() {
        let o = out_of_stat[stat_of_root[root_of[i] as usize] as usize];
        if o != NONE {
            let c = &mut out[o as usize];
            kept[c.runs.end] = (run.y, run.x0, run.x1);
            c.runs.end += 1;
        }
    }
    WhiteComponents { comps: out, runs: kept }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::threshold::WHITE;

    fn img(rows: &[&str]) -> ImageBuf {
        let h = rows.len();
        let w = rows[0].len();
        let mut b = ImageBuf::filled(w, h, 1, WHITE);
        for (y, r) in rows.iter().enumerate() {
            for (x, ch) in r.chars().enumerate() {
                if ch == '#' {
                    b.set(x, y, BLACK);
                }
            }
        }
        b
    }

    #[test]
    fn components_are_8_connected_with_stats() {
        let b = img(&["..........", ".##....#..", ".##...#...", "...#......", ".........."]);
        let p = SegmentParams { min_area: 1, min_extent: 1, drop_border: true };
        let mut c = segment(&b, &p);
        c.sort_by_key(|c| c.start);
        assert_eq!(c.len(), 2);
        // The 2x2 block and the diagonal pixel at (3,3) are one component (8-connected).
        let a = c.iter().find(|c| c.start == (1, 1)).unwrap();
        assert_eq!(a.area, 5);
        assert_eq!((a.x0, a.y0, a.x1, a.y1), (1, 1, 4, 4));
        let d = c.iter().find(|c| c.start == (7, 1)).unwrap();
        assert_eq!(d.area, 2);
    }

    #[test]
    fn u_shape_merges_and_border_components_drop() {
        let b = img(&["#.........", "..#...#...", "..#...#...", "..#####...", ".........."]);
        let p = SegmentParams { min_area: 1, min_extent: 1, drop_border: true };
        let c = segment(&b, &p);
        assert_eq!(c.len(), 1, "{c:?}");
        assert_eq!(c[0].area, 9);
        assert_eq!(c[0].start, (2, 1));
    }

    #[test]
    fn white_components_are_the_holes_4_connected() {
        // Two holes touching diagonally are two components (the black ring around them is 8-connected);
        // the white outside touches the border and is dropped.
        let b = img(&["........", ".######.", ".#..####", ".#..#..#", ".####..#", ".#######", "........"]);
        let w = white_components(&b, 1, 1, 100);
        let mut c = w.comps.clone();
        c.sort_by_key(|c| (c.y0, c.x0));
        assert_eq!(c.len(), 2, "{c:?}");
        assert_eq!((c[0].area, c[0].x0, c[0].y0, c[0].x1, c[0].y1), (4, 2, 2, 4, 4));
        assert_eq!(w.runs_of(&c[0]), [(2, 2, 4), (3, 2, 4)]);
        assert_eq!((c[1].area, c[1].x0, c[1].y0), (4, 5, 3));
        assert_eq!(w.runs_of(&c[1]), [(3, 5, 7), (4, 5, 7)]);
        assert!(white_components(&b, 1, 1, 1).comps.is_empty());
    }
}
