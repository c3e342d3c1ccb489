//! Sampling: the cells of a quad (3x3 bilinear samples over each cell's central 40%), the paper around
//! it, the bloom estimate and the grids it gives (step 1 of the decoder, docs/detect.md), the level planes.

use super::*;

/// Least-squares plane a + b u + c v through (u, v, value) triples (falls back to the mean). The one
/// home of this fit: the family decoder uses it too.
pub(crate) fn fit_plane(pts: &[(f64, f64, f64)]) -> [f64; 3] {
    let n = pts.len() as f64;
    let (mut su, mut sv, mut sz, mut suu, mut svv, mut suv, mut suz, mut svz) =
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for &(u, v, z) in pts {
        su += u;
        sv += v;
        sz += z;
        suu += u * u;
        svv += v * v;
        suv += u * v;
        suz += u * z;
        svz += v * z;
    }
    let a = Matrix3::new(n, su, sv, su, suu, suv, sv, suv, svv);
    match a.try_inverse() {
        Some(inv) => {
            let x = inv * Vector3::new(sz, suz, svz);
            [x[0], x[1], x[2]]
        }
        None => [sz / n, 0.0, 0.0],
    }
}

/// The plane `p` of [`fit_plane`] at (u, v).
pub(crate) fn plane_at(p: &[f64; 3], u: f64, v: f64) -> f64 {
    p[0] + p[1] * u + p[2] * v
}

/// The cells normalised between the black plane and the white plane: 0 at the local black level, 1 at
/// the local white level. `None` where the two are less than `min_contrast` apart at some cell.
pub(super) fn normalise(
    cells: &[[f64; GRID]; GRID],
    black: &[f64; 3],
    white: &[f64; 3],
    min_contrast: f64,
) -> Option<[[f64; GRID]; GRID]> {
    let mut z = [[0.0; GRID]; GRID];
    for (r, row) in z.iter_mut().enumerate() {
        for (c, zc) in row.iter_mut().enumerate() {
            let (u, v) = cell_centre(r as f64, c as f64);
            let (b, w) = (plane_at(black, u, v), plane_at(white, u, v));
            if w - b < min_contrast {
                return None;
            }
            *zc = (cells[r][c] - b) / (w - b);
        }
    }
    Some(z)
}

/// Mean of 3x3 bilinear samples over the central 40% of cell (r, c) (r, c may lie outside 0..8: the
/// paper around the tag), on the grid stretched by `bloom` (tag units, see [`estimate_bloom`]).
pub(super) fn cell_mean(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2], r: i32, c: i32) -> Option<f64> {
    let mut acc = 0.0;
    for j in 0..3 {
        for i in 0..3 {
            acc += sample_on_grid(img, h, bloom, r as f64 + 0.3 + 0.2 * j as f64, c as f64 + 0.3 + 0.2 * i as f64)?;
        }
    }
    Some(acc / 9.0)
}

/// The image at grid position (row `r`, column `c`, in cells from the tag's top-left corner) on the
/// grid stretched by `bloom`.
fn sample_on_grid(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2], r: f64, c: f64) -> Option<f64> {
    let g = GRID as f64;
    let u = -bloom[0] + (1.0 + 2.0 * bloom[0]) * c / g;
    let v = -bloom[1] + (1.0 + 2.0 * bloom[1]) * r / g;
    let p = apply(h, [u, v])?;
    sample_bilinear(img, p[0], p[1])
}

/// How far the centre of cell (r, c) lies below the four points around it, at ±0.3 cell along each
/// axis of the tag (gray levels; negative when it is not a local minimum), on the grid stretched by
/// `bloom`. A white cell's centre is the point of it farthest from any black, so under any blur it is no
/// darker than those four; a black cell that blur and clipping have turned white keeps its dip there
/// (the light it lost is least at its centre), and a monotone tone curve, however steep, keeps the order.
pub(super) fn centre_dip(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2], r: usize, c: usize) -> Option<f64> {
    let at = |dc: f64, dr: f64| sample_on_grid(img, h, bloom, r as f64 + 0.5 + dr, c as f64 + 0.5 + dc);
    let centre = at(0.0, 0.0)?;
    let around = [at(-0.3, 0.0)?, at(0.3, 0.0)?, at(0.0, -0.3)?, at(0.0, 0.3)?];
    Some(around.iter().copied().fold(f64::INFINITY, f64::min) - centre)
}

/// Reads the mean value of every cell (row-major, as seen in the image through `h`), on the grid
/// stretched by `bloom`.
pub(crate) fn read_cells(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2]) -> Option<[[f64; GRID]; GRID]> {
    let mut cells = [[0.0; GRID]; GRID];
    for (r, row) in cells.iter_mut().enumerate() {
        for (c, cell) in row.iter_mut().enumerate() {
            *cell = cell_mean(img, h, bloom, r as i32, c as i32)?;
        }
    }
    Some(cells)
}

/// Estimates "bloom": how far the white paper and the white ring have spread into the black border
/// (over-exposure, lens glare and soft video codecs make white areas grow, by a third of a cell and
/// more in real footage). The inner edge of the border is measured where it always exists (along the
/// two white ring cells in the middle of each side) and compared with its nominal depth of two cells:
/// when white grows by δ on both sides of the border, the measured square shrinks by δ and the
/// border's measured thickness is 2/8 − 1.5·δ in units of the measured square. Motion blur spreads
/// white along one direction only, so δ is estimated separately across the left/right sides (δu) and
/// the top/bottom sides (δv). Returns [δu, δv] (measured square units, each clamped to [-0.03, 0.15];
/// 0 where the inner edges cannot be measured).
pub(crate) fn estimate_bloom(img: &ImageView, h: &Matrix3<f64>) -> [f64; 2] {
    [estimate_bloom_axis(img, h, [1, 3]), estimate_bloom_axis(img, h, [0, 2])]
}

pub(super) fn estimate_bloom_axis(img: &ImageView, h: &Matrix3<f64>, sides: [usize; 2]) -> f64 {
    let g = GRID as f64;
    let nominal = 2.0 / g;
    let mut depths: Vec<f64> = Vec::with_capacity(16);
    for side in sides {
        for k in 0..5 {
            let s = 3.0 / g + (2.0 / g) * (k as f64 + 0.5) / 5.0;
            // (u, v) of the nominal inner-edge point and the inward unit direction in tag coordinates.
            let (u, v, du, dv) = match side {
                0 => (s, nominal, 0.0, 1.0),
                1 => (1.0 - nominal, s, -1.0, 0.0),
                2 => (1.0 - s, 1.0 - nominal, 0.0, -1.0),
                _ => (nominal, 1.0 - s, 1.0, 0.0),
            };
            let (Some(p0), Some(p1)) = (apply(h, [u, v]), apply(h, [u + 0.01 * du, v + 0.01 * dv])) else { continue };
            let (dx, dy) = (p1[0] - p0[0], p1[1] - p0[1]);
            let px_per_unit = (dx * dx + dy * dy).sqrt() / 0.01;
            if px_per_unit < 1e-6 {
                continue;
            }
            let n = [dx / (0.01 * px_per_unit), dy / (0.01 * px_per_unit)];
            // The search spans depths 0.15 to 2.7 cells: strong bloom thins the border to under a
            // cell; the ring's far edge (3 cells deep) stays outside.
            let (lo, hi) = (0.15 / g, 2.7 / g);
            let centre = 0.5 * (lo + hi);
            let q0 = [p0[0] + (centre - nominal) * px_per_unit * n[0], p0[1] + (centre - nominal) * px_per_unit * n[1]];
            let radius = 0.5 * (hi - lo) * px_per_unit;
            let step = (radius / 12.0).clamp(0.1, 0.5);
            if let Some((off, _)) = crate::refine::edge_offset(img, q0, n, radius, step) {
                depths.push(centre + off / px_per_unit);
            }
        }
    }
    if depths.len() < 4 {
        return 0.0;
    }
    depths.sort_unstable_by(|a, b| a.partial_cmp(b).unwrap());
    let med = depths[depths.len() / 2];
    ((nominal - med) / 1.5).clamp(-0.03, 0.15)
}

/// A cheap test before the refine stage, with one sample per cell centre on the coarse corners: the 8
/// ring cells must be clearly brighter than the 48 border cells (medians compared), and each ring cell
/// must have a point within `reach` px of its centre (the coarse corners' error) that reads at least
/// `min_ring` of the way from the border's level to the ring's (the brightest of a 3x3 pattern at
/// `reach` spacing). Rejects the solid dark blobs and the dark shapes with a dark patch where the white
/// ring should be, which most textures produce, without spending an edge fit on them.
pub(crate) fn quick_check(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    min_contrast: f64,
    min_ring: f64,
    reach: f64,
) -> bool {
    let Some(h) = square_to_quad(corners) else { return false };
    let g = GRID as f64;
    let mut border = [0.0f64; 48];
    let mut nb = 0;
    let mut ring = [0.0f64; 8];
    let mut ring_best = [0.0f64; 8];
    let centre = |r: usize, c: usize| apply(&h, [(c as f64 + 0.5) / g, (r as f64 + 0.5) / g]);
    for r in 0..GRID {
        for c in 0..GRID {
            if tag::is_border(r, c) {
                let Some(v) = centre(r, c).and_then(|p| sample_bilinear(img, p[0], p[1])) else { return false };
                border[nb] = v;
                nb += 1;
            }
        }
    }
    for (k, &(r, c)) in RING_CELLS.iter().enumerate() {
        let Some(p) = centre(r, c) else { return false };
        let Some(v) = sample_bilinear(img, p[0], p[1]) else { return false };
        ring[k] = v;
        ring_best[k] = v;
        for (dx, dy) in
            [(-1.0, -1.0), (0.0, -1.0), (1.0, -1.0), (-1.0, 0.0), (1.0, 0.0), (-1.0, 1.0), (0.0, 1.0), (1.0, 1.0)]
        {
            let Some(v) = sample_bilinear(img, p[0] + dx * reach, p[1] + dy * reach) else { return false };
            ring_best[k] = ring_best[k].max(v);
        }
    }
    let median = |a: &mut [f64]| {
        a.sort_by(|x, y| x.partial_cmp(y).unwrap());
        a[a.len() / 2]
    };
    let (b, w) = (median(&mut border[..nb]), median(&mut ring));
    let lowest = ring_best.iter().copied().fold(f64::INFINITY, f64::min);
    w - b > 0.8 * min_contrast && lowest - b >= min_ring * (w - b)
}

/// Raw cell level (8-bit) at or above which a cell is taken as clipped by the sensor (the bloom
/// correction's clipped whites, [`Grid::read`], and the likelihood reading's censored cells).
pub(super) const CLIPPED: f64 = 250.0;

/// Bloom (measured-square units) below this is measurement noise: the grid and corners are left alone.
pub(super) const BLOOM_SIGNIFICANT: f64 = 0.015;

/// The cells of one quad, read once for every reading of it (with and without a prior, by the checks
/// and by likelihood): on the grid stretched by the estimated bloom and, when that is significant, on
/// the plain grid too (the bloom estimate is itself a measurement on a blurred border: when the cells
/// do not read on its grid, they get a second chance on the plain one).
pub(crate) struct Grids {
    pub(super) grids: Vec<Result<Grid, Reject>>,
    /// Past `max_bloom`: a reading stands only if the hidden-cell bound clears it.
    pub(super) bloomed: bool,
}

impl Grids {
    /// Reads the quad with corners clockwise on screen (any starting corner).
    pub(crate) fn read(
        img: &ImageView,
        corners: &[[f64; 2]; 4],
        params: &DecodeParams,
        unknown: &Unknown,
    ) -> Result<Grids, Reject> {
        let h = square_to_quad(corners).ok_or(Reject::DegenerateQuad)?;
        let est = estimate_bloom(img, &h);
        let bloomed = est[0].max(est[1]) > params.max_bloom;
        let significant = est[0].abs().max(est[1].abs()) > BLOOM_SIGNIFICANT;
        let grids = [est, [0.0, 0.0]]
            .into_iter()
            .take(if significant { 2 } else { 1 })
            .map(|bloom| Grid::read(img, &h, bloom, corners, unknown))
            .collect();
        Ok(Grids { grids, bloomed })
    }
}

/// The cells of one quad read on one grid: the tag's 8x8, the paper around it, and the corners that
/// go with that grid.
pub(super) struct Grid {
    pub(super) cells: [[f64; GRID]; GRID],
    pub(super) paper: Option<Vec<(f64, f64, f64)>>,
    pub(super) corners: [[f64; 2]; 4],
    /// [`centre_dip`] of the four ID cells (image order of `ID_CELLS`).
    pub(super) dips: [f64; 4],
}

impl Grid {
    /// Reads the cells on the grid stretched by `bloom`.
    pub(super) fn read(
        img: &ImageView,
        h: &Matrix3<f64>,
        bloom: [f64; 2],
        corners: &[[f64; 2]; 4],
        unknown: &Unknown,
    ) -> Result<Grid, Reject> {
        let cells = read_cells(img, h, bloom).ok_or(Reject::CellsOutsideImage)?;
        // Bloom from clipped whites moves the visible outer edges inwards as much as the inner ones
        // outwards: there the tag's corners are those of the stretched grid, not the visible dark quad.
        // (Without clipping, blur leaves the edge centroids in place and the estimate is only a grid aid.)
        let clipped = RING_CELLS.iter().filter(|&&(r, c)| cells[r][c] >= CLIPPED).count() >= 3;
        let b = bloom.map(|d| if clipped && d.abs() > BLOOM_SIGNIFICANT { d } else { 0.0 });
        let corners = if b == [0.0, 0.0] {
            *corners
        } else {
            let at = |u: f64, v: f64| apply(h, [u, v]).ok_or(Reject::DegenerateQuad);
            [at(-b[0], -b[1])?, at(1.0 + b[0], -b[1])?, at(1.0 + b[0], 1.0 + b[1])?, at(-b[0], 1.0 + b[1])?]
        };
        let mut dips = [0.0; 4];
        for (d, &(r, c)) in dips.iter_mut().zip(ID_CELLS.iter()) {
            *d = centre_dip(img, h, bloom, r, c).ok_or(Reject::CellsOutsideImage)?;
        }
        Ok(Grid { cells, paper: read_paper(img, h, bloom, unknown), corners, dips })
    }

    /// The white references, in the order tried: first the paper just outside the tag (a ring of 36
    /// cells one cell out, untouched by the tag's own pattern, so it stays white when blur greys the
    /// 1-cell-wide white ring of a tiny tag), then, where there is no clean paper there (a thin margin,
    /// the image border), the tag's own white ring.
    pub(super) fn white_refs(&self) -> impl Iterator<Item = Vec<(f64, f64, f64)>> + '_ {
        let ring = RING_CELLS
            .iter()
            .map(|&(r, c)| {
                let (u, v) = cell_centre(r as f64, c as f64);
                (u, v, self.cells[r][c])
            })
            .collect();
        self.paper.clone().into_iter().chain(std::iter::once(ring))
    }
}

/// Centre of cell (r, c) in tag coordinates relative to the tag's centre (for the level planes).
pub(super) fn cell_centre(r: f64, c: f64) -> (f64, f64) {
    let g = GRID as f64;
    ((c + 0.5) / g - 0.5, (r + 0.5) / g - 0.5)
}

/// The 36 cells of paper one cell outside the tag (same sampling as [`read_cells`]); `None` when any
/// is outside the image.
pub(super) fn read_paper(
    img: &ImageView,
    h: &Matrix3<f64>,
    bloom: [f64; 2],
    unknown: &Unknown,
) -> Option<Vec<(f64, f64, f64)>> {
    let n = GRID as i32;
    let mut out = Vec::with_capacity(36);
    for r in -1..=n {
        for c in -1..=n {
            if (r == -1 || c == -1 || r == n || c == n) && !unknown.has(r, c) {
                let (u, v) = cell_centre(r as f64, c as f64);
                out.push((u, v, cell_mean(img, h, bloom, r, c)?));
            }
        }
    }
    Some(out)
}

/// The known border cells as (u, v, value) (the black level's samples).
pub(super) fn border_samples(cells: &[[f64; GRID]; GRID], unknown: &Unknown) -> Vec<(f64, f64, f64)> {
    let mut border = Vec::with_capacity(48);
    for r in 0..GRID {
        for c in 0..GRID {
            if tag::is_border(r, c) && !unknown.has(r as i32, c as i32) {
                let (u, v) = cell_centre(r as f64, c as f64);
                border.push((u, v, cells[r][c]));
            }
        }
    }
    border
}
