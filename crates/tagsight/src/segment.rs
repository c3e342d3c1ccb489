//! Stage 2 — connected components of the black pixels (8-connected), by union-find over row runs.
//!
//! Each component reports its area, bounding box and the first pixel in scan order (its top-most,
//! then left-most pixel), from which the quad stage traces the outer boundary.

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

/// Finds the 8-connected components of [`BLACK`] pixels in a binary image.
pub fn segment(binary: &ImageBuf, params: &SegmentParams) -> Vec<Component> {
    let (w, h) = (binary.width, binary.height);
    let mut runs: Vec<Run> = Vec::new();
    let mut row_start: Vec<usize> = Vec::with_capacity(h + 1);
    for y in 0..h {
        row_start.push(runs.len());
        let row = &binary.data[y * w..(y + 1) * w];
        let mut x = 0;
        while x < w {
            if row[x] == BLACK {
                let s = x;
                while x < w && row[x] == BLACK {
                    x += 1;
                }
                runs.push(Run { y: y as u32, x0: s as u32, x1: x as u32 });
            } else {
                x += 1;
            }
        }
    }
    row_start.push(runs.len());
    let mut parent: Vec<u32> = (0..runs.len() as u32).collect();
    for y in 1..h {
        let (a0, a1) = (row_start[y - 1], row_start[y]);
        let (b0, b1) = (row_start[y], row_start[y + 1]);
        let mut i = a0;
        for j in b0..b1 {
            let rb = runs[j];
            // Skip runs of the previous row that end before this one starts (8-connectivity: touch
            // diagonally when prev.x1 == rb.x0).
            while i < a1 && runs[i].x1 < rb.x0 {
                i += 1;
            }
            let mut k = i;
            while k < a1 && runs[k].x0 <= rb.x1 {
                union(&mut parent, j as u32, k as u32);
                k += 1;
            }
        }
    }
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
    /// Its runs `(row, first column, one past the last column)`, in scan order.
    pub runs: Vec<(u32, u32, u32)>,
}

/// Finds the 4-connected components of white (non-[`BLACK`]) pixels in a binary image that do not
/// touch the image border, at least `min_area` pixels and `min_extent` wide and tall, at most
/// `max_extent` either way (the white inside of a tag's border: see `quad::fit_from_hole`).
pub fn white_components(binary: &ImageBuf, min_area: usize, min_extent: usize, max_extent: usize) -> Vec<WhiteComponent> {
    let (w, h) = (binary.width, binary.height);
    let mut runs: Vec<Run> = Vec::new();
    let mut row_start: Vec<usize> = Vec::with_capacity(h + 1);
    for y in 0..h {
        row_start.push(runs.len());
        let row = &binary.data[y * w..(y + 1) * w];
        let mut x = 0;
        while x < w {
            if row[x] != BLACK {
                let s = x;
                while x < w && row[x] != BLACK {
                    x += 1;
                }
                runs.push(Run { y: y as u32, x0: s as u32, x1: x as u32 });
            } else {
                x += 1;
            }
        }
    }
    row_start.push(runs.len());
    let mut parent: Vec<u32> = (0..runs.len() as u32).collect();
    for y in 1..h {
        let (a0, a1) = (row_start[y - 1], row_start[y]);
        let mut i = a0;
        for j in row_start[y]..row_start[y + 1] {
            let rb = runs[j];
            // 4-connectivity: runs of the previous row that share a column with this one.
            while i < a1 && runs[i].x1 <= rb.x0 {
                i += 1;
            }
            let mut k = i;
            while k < a1 && runs[k].x0 < rb.x1 {
                union(&mut parent, j as u32, k as u32);
                k += 1;
            }
        }
    }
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
            out.push(WhiteComponent { area, x0, y0, x1, y1, runs: Vec::new() });
        }
    }
    for (i, run) in runs.iter().enumerate() {
        let o = out_of_stat[stat_of_root[root_of[i] as usize] as usize];
        if o != NONE {
            out[o as usize].runs.push((run.y, run.x0, run.x1));
        }
    }
    out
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
        let mut c = white_components(&b, 1, 1, 100);
        c.sort_by_key(|c| (c.y0, c.x0));
        assert_eq!(c.len(), 2, "{c:?}");
        assert_eq!((c[0].area, c[0].x0, c[0].y0, c[0].x1, c[0].y1), (4, 2, 2, 4, 4));
        assert_eq!(c[0].runs, vec![(2, 2, 4), (3, 2, 4)]);
        assert_eq!((c[1].area, c[1].x0, c[1].y0), (4, 5, 3));
        assert!(white_components(&b, 1, 1, 1).is_empty());
    }
}
