//! Stage 1 — adaptive threshold (and decimation).
//!
//! As in AprilTag 3: the (decimated) image is cut into square tiles; each tile's minimum and maximum
//! are spread to the 3x3 neighbouring tiles, and a pixel is black when it is darker than a level
//! between its neighbourhood's min and max (44% of the way up). Where the neighbourhood's contrast is below `min_contrast` the
//! pixel is left white ("unknown"): flat regions, dark or bright, never form black components. The
//! tag's black border against white paper is always high contrast, so its outer edge is kept whatever
//! the lighting.

use crate::image::{ImageBuf, ImageView};

/// Value of a black pixel in the binary image; everything else is 255.
pub const BLACK: u8 = 0;
/// Value of a white (or undecided) pixel in the binary image.
pub const WHITE: u8 = 255;
crate::params! {
    /// Parameters of the threshold stage.
    pub struct ThresholdParams {
        /// Tile side in (decimated) pixels.
        tile_size: usize = 3,
        /// Minimum max-min contrast of a neighbourhood for its pixels to be classified at all.
        min_contrast: u8 = 24,
        /// Where between the neighbourhood's min and max the threshold sits, in 1/256 (128 = midpoint).
        /// Slightly below the midpoint (112 = 44%): paper in shadow next to a bright background stays white,
        /// so the tag's border does not merge with it (it did at 50% on the lighting set); the border itself
        /// is far darker. Only the search uses this image: it moves no measured edge.
        level_256: u32 = 112,
        /// The level of the detector's second search, over the neighbourhoods whose maximum is clipped
        /// (>= 250; 0 = no second search): where the paper saturates, its true white is above what the
        /// image shows, and a border side washed to gray by bloom and blur (Tag0's paper at 1.3-2x) is
        /// darker than the ink-to-paper midpoint but lighter than 44% of the clipped range, so the first
        /// binary breaks the border into pieces that form no quad. One level cannot serve both: 184
        /// everywhere found 6 more Tag0 frames but cost `hard` 0.98 -> 0.90 and `lighting` 1 -> 0.97
        /// (the white ring of small blurred tags and shaded paper turn black), and 184 in the clipped
        /// neighbourhoods alone still cost `hard` 3 tags; as a second search, whose components already in
        /// the first are skipped and whose quads are measured only where the first found no tag, it costs
        /// neither (Tag0 frame by frame 526 -> 532, `overexposed` 0.68 -> 0.70, every other set and the
        /// decoys unchanged) but about 1.2x the detection time on `standard`, 1.3x on Tag0 frames.
        /// Chosen on Tag0 (level 160: +4 frames, 184: +6, 208: +6).
        level_clipped_256: u32 = 184,
    }
}

/// Both binary images of the course tag's search, from one pass over the neighbourhoods: [`threshold`]'s,
/// and the second (see [`ThresholdParams::level_clipped_256`]): the first with the level
/// `level_clipped_256` in the neighbourhoods whose maximum is clipped — so it holds every black pixel of
/// the first, and a component without new ones is one of the first's. The second is `None` when no
/// neighbourhood is clipped or the level is 0 (nothing new to search).
pub fn threshold_pair(img: &ImageView, params: &ThresholdParams) -> (ImageBuf, Option<ImageBuf>) {
    let Some((lo, hi, tw, ts)) = neighbourhoods(img, params) else {
        return (ImageBuf::filled(img.width, img.height, 1, WHITE), None);
    };
    let first = binarize(img, &tile_thresholds(&lo, &hi, params.min_contrast, |_| params.level_256), tw, ts);
    let clipped =
        params.level_clipped_256 > 0 && hi.iter().zip(&lo).any(|(&b, &a)| b >= CLIPPED && b - a >= params.min_contrast);
    let second = clipped.then(|| {
        let level =
            |max: u8| if max >= CLIPPED { params.level_clipped_256.max(params.level_256) } else { params.level_256 };
        binarize(img, &tile_thresholds(&lo, &hi, params.min_contrast, level), tw, ts)
    });
    (first, second)
}

/// Per-tile thresholds: `level(max)` (in 1/256) of the way from the neighbourhood's min to its max, 0
/// ("no decision": never black) where its contrast is under `min_contrast`.
fn tile_thresholds(lo: &[u8], hi: &[u8], min_contrast: u8, level: impl Fn(u8) -> u32) -> Vec<u8> {
    lo.iter()
        .zip(hi)
        .map(
            |(&a, &b)| {
                if b - a < min_contrast {
                    0
                } else {
                    (a as u32 + ((b - a) as u32 * level(b) + 128) / 256).min(255) as u8
                }
            },
        )
        .collect()
}

/// A neighbourhood's maximum at or above this is clipped (the sensor saturated there).
const CLIPPED: u8 = 250;

/// Box-filter decimation by an integer factor (1 = copy). Output pixel (i, j) averages the input
/// pixels [f*i, f*i+f) x [f*j, f*j+f); its centre is at input coordinate f*i + (f-1)/2.
pub fn decimate(img: &ImageView, factor: usize) -> ImageBuf {
    let f = factor.max(1);
    let w = img.width / f;
    let h = img.height / f;
    let mut out = ImageBuf::new(w, h, 1);
    if f == 1 {
        for y in 0..h {
            out.data[y * w..(y + 1) * w].copy_from_slice(&img.row(y)[..w]);
        }
        return out;
    }
    if f == 2 {
        for oy in 0..h {
            let r0 = &img.row(2 * oy)[..2 * w];
            let r1 = &img.row(2 * oy + 1)[..2 * w];
            let dst = &mut out.data[oy * w..(oy + 1) * w];
            for ((d, a), b) in dst.iter_mut().zip(r0.chunks_exact(2)).zip(r1.chunks_exact(2)) {
                *d = ((a[0] as u16 + a[1] as u16 + b[0] as u16 + b[1] as u16 + 2) >> 2) as u8;
            }
        }
        return out;
    }
    let area = (f * f) as u32;
    let mut acc = vec![0u32; w];
    for oy in 0..h {
        acc.iter_mut().for_each(|a| *a = 0);
        for dy in 0..f {
            let row = img.row(oy * f + dy);
            for (ox, a) in acc.iter_mut().enumerate() {
                let s = &row[ox * f..ox * f + f];
                *a += s.iter().map(|&v| v as u32).sum::<u32>();
            }
        }
        let dst = &mut out.data[oy * w..(oy + 1) * w];
        for (d, a) in dst.iter_mut().zip(acc.iter()) {
            *d = ((a + area / 2) / area) as u8;
        }
    }
    out
}

/// Binarises a gray image: [`BLACK`] where the pixel is darker than its neighbourhood's midpoint
/// (and the neighbourhood has enough contrast), [`WHITE`] elsewhere.
pub fn threshold(img: &ImageView, params: &ThresholdParams) -> ImageBuf {
    let Some((lo, hi, tw, ts)) = neighbourhoods(img, params) else {
        return ImageBuf::filled(img.width, img.height, 1, WHITE);
    };
    binarize(img, &tile_thresholds(&lo, &hi, params.min_contrast, |_| params.level_256), tw, ts)
}

/// Each tile's neighbourhood minimum and maximum (the tile's own spread over its 3x3 neighbours), the
/// number of tiles per row and the tile side; `None` for an empty image.
fn neighbourhoods(img: &ImageView, params: &ThresholdParams) -> Option<(Vec<u8>, Vec<u8>, usize, usize)> {
    let (w, h) = (img.width, img.height);
    let ts = params.tile_size.max(1);
    let tw = w.div_ceil(ts);
    let th = h.div_ceil(ts);
    if w == 0 || h == 0 {
        return None;
    }
    // Tile min/max: down each tile row's columns first (whole rows at a time, which vectorises), then
    // across each tile's columns.
    let (mut tmin, mut tmax) = (vec![0u8; tw * th], vec![0u8; tw * th]);
    let (mut col_lo, mut col_hi) = (vec![0u8; w], vec![0u8; w]);
    for ty in 0..th {
        let (y0, y1) = (ty * ts, ((ty + 1) * ts).min(h));
        col_lo.copy_from_slice(&img.row(y0)[..w]);
        col_hi.copy_from_slice(&img.row(y0)[..w]);
        for y in y0 + 1..y1 {
            for ((lo, hi), &v) in col_lo.iter_mut().zip(col_hi.iter_mut()).zip(&img.row(y)[..w]) {
                *lo = (*lo).min(v);
                *hi = (*hi).max(v);
            }
        }
        let (lo_row, hi_row) = (&mut tmin[ty * tw..(ty + 1) * tw], &mut tmax[ty * tw..(ty + 1) * tw]);
        for (((lo, hi), cl), ch) in
            lo_row.iter_mut().zip(hi_row.iter_mut()).zip(col_lo.chunks(ts)).zip(col_hi.chunks(ts))
        {
            *lo = cl.iter().copied().fold(255, u8::min);
            *hi = ch.iter().copied().fold(0, u8::max);
        }
    }
    // Spread over 3x3 tiles (separable: along the rows, then down the columns; each an element-wise
    // pick over shifted slices, which vectorises).
    let spread = |src: &[u8], take_min: bool| -> Vec<u8> {
        let pick = |a: u8, b: u8| if take_min { a.min(b) } else { a.max(b) };
        let mut tmp = src.to_vec();
        if tw > 1 {
            for (row, out) in src.chunks_exact(tw).zip(tmp.chunks_exact_mut(tw)) {
                for (o, (&l, &r)) in out[1..].iter_mut().zip(row.iter().zip(&row[1..])) {
                    *o = pick(l, r); // tile x and x - 1
                }
                for (o, &r) in out[..tw - 1].iter_mut().zip(&row[1..]) {
                    *o = pick(*o, r); // and x + 1
                }
            }
        }
        let mut res = tmp.clone();
        for ty in 0..th {
            let out = &mut res[ty * tw..(ty + 1) * tw];
            if ty > 0 {
                for (o, &v) in out.iter_mut().zip(&tmp[(ty - 1) * tw..ty * tw]) {
                    *o = pick(*o, v);
                }
            }
            if ty + 1 < th {
                for (o, &v) in out.iter_mut().zip(&tmp[(ty + 1) * tw..(ty + 2) * tw]) {
                    *o = pick(*o, v);
                }
            }
        }
        res
    };
    let lo = spread(&tmin, true);
    let hi = spread(&tmax, false);
    Some((lo, hi, tw, ts))
}

/// The binary image of per-tile thresholds `thr` (0: never black).
fn binarize(img: &ImageView, thr: &[u8], tw: usize, ts: usize) -> ImageBuf {
    let (w, h) = (img.width, img.height);
    let mut out = ImageBuf::filled(w, h, 1, WHITE);
    // Per-pixel thresholds of the current tile row, so the inner loop is a plain compare.
    let mut thr_row = vec![0u8; w];
    for y in 0..h {
        let ty = y / ts;
        if y % ts == 0 {
            for (run, &t) in thr_row.chunks_mut(ts).zip(&thr[ty * tw..]) {
                run.fill(t);
            }
        }
        let row = img.row(y);
        let dst = &mut out.data[y * w..(y + 1) * w];
        for ((d, &v), &t) in dst.iter_mut().zip(row.iter()).zip(thr_row.iter()) {
            *d = if v < t { BLACK } else { WHITE };
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_second_binary_closes_a_washed_border_only_where_the_paper_clips() {
        // Left half: paper clipped at 255, a black stripe (40) and a washed-out one (190) beside it. Right
        // half: the same scene 0.85x as bright (paper 217, not clipped).
        let (w, h) = (48, 12);
        let px = |x: usize| -> u8 {
            let v = match x % 24 {
                8..=10 => 40.0,
                11..=13 => 190.0,
                _ => 255.0,
            };
            if x < 24 {
                v as u8
            } else {
                (v * 0.85) as u8
            }
        };
        let d: Vec<u8> = (0..w * h).map(|i| px(i % w)).collect();
        let img = ImageView::gray(&d, w, h).unwrap();
        let p = ThresholdParams::default();
        let first = threshold(&img, &p);
        let (pair_first, second) = threshold_pair(&img, &p);
        let second = second.expect("a clipped neighbourhood");
        assert_eq!(pair_first.data, first.data, "the pair's first binary is threshold()'s");
        let at = |b: &ImageBuf, x: usize| b.data[6 * w + x];
        // The first binary: the black stripe only, in both halves.
        assert_eq!((at(&first, 9), at(&first, 12)), (BLACK, WHITE));
        assert_eq!((at(&first, 33), at(&first, 36)), (BLACK, WHITE));
        // The second: the washed stripe joins the black one where the paper clips; elsewhere the first's.
        assert_eq!((at(&second, 9), at(&second, 12), at(&second, 2)), (BLACK, BLACK, WHITE));
        assert_eq!((at(&second, 33), at(&second, 36)), (BLACK, WHITE));
        // Off, or no clipped neighbourhood: no second binary.
        assert!(threshold_pair(&img, &ThresholdParams { level_clipped_256: 0, ..p.clone() }).1.is_none());
        let dim: Vec<u8> = (0..w * h).map(|i| px(24 + i % 24)).collect();
        assert!(threshold_pair(&ImageView::gray(&dim, w, h).unwrap(), &p).1.is_none());
    }

    #[test]
    fn neighbourhoods_are_the_min_and_max_over_3x3_tiles() {
        // Odd sizes, so the last tile row and column are partial.
        let (w, h) = (37, 29);
        let mut state = 9u32;
        let d: Vec<u8> = (0..w * h)
            .map(|_| {
                state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                (state >> 24) as u8
            })
            .collect();
        let img = ImageView::gray(&d, w, h).unwrap();
        let p = ThresholdParams::default();
        let (lo, hi, tw, ts) = neighbourhoods(&img, &p).unwrap();
        let th = h.div_ceil(ts);
        for ty in 0..th {
            for tx in 0..tw {
                let (mut l, mut u) = (255u8, 0u8);
                for y in (ty.saturating_sub(1) * ts)..((ty + 2) * ts).min(h) {
                    for x in (tx.saturating_sub(1) * ts)..((tx + 2) * ts).min(w) {
                        l = l.min(d[y * w + x]);
                        u = u.max(d[y * w + x]);
                    }
                }
                assert_eq!((lo[ty * tw + tx], hi[ty * tw + tx]), (l, u), "tile ({tx}, {ty})");
            }
        }
    }

    #[test]
    fn decimate_averages_blocks() {
        let d: Vec<u8> = (0..16).map(|i| (i * 10) as u8).collect();
        let v = ImageView::gray(&d, 4, 4).unwrap();
        let o = decimate(&v, 2);
        assert_eq!((o.width, o.height), (2, 2));
        // Block (0,0): 0,10,40,50 -> 25.
        assert_eq!(o.data[0], 25);
        assert_eq!(o.data[3], ((100 + 110 + 140 + 150) / 4) as u8);
    }

    #[test]
    fn dark_square_on_light_is_black_flat_regions_are_not() {
        let (w, h) = (40, 40);
        let mut d = vec![200u8; w * h];
        for y in 10..20 {
            for x in 10..20 {
                d[y * w + x] = 30;
            }
        }
        let v = ImageView::gray(&d, w, h).unwrap();
        let b = threshold(&v, &ThresholdParams::default());
        assert_eq!(b.get(15, 15), BLACK);
        assert_eq!(b.get(10, 10), BLACK);
        assert_eq!(b.get(9, 10), WHITE);
        assert_eq!(b.get(35, 35), WHITE);
        // A flat dark image has no black pixels (no contrast anywhere).
        let flat = vec![20u8; w * h];
        let b = threshold(&ImageView::gray(&flat, w, h).unwrap(), &ThresholdParams::default());
        assert!(b.data.iter().all(|&v| v == WHITE));
    }
}
