//! Stage 4 — decoding: reads the 8x8 cells of a candidate quad at full resolution and accepts it only
//! when every structural cell reads cleanly.
//!
//! Each cell's value is the mean of 3x3 bilinear samples over its central half. The black level is a
//! plane fitted to the 28 border cells and the white level a plane fitted to the 8 ring cells, so a
//! lighting gradient across the tag shifts both together; a cell is white when it is brighter than the
//! local midpoint. Its margin is its signed distance from the midpoint in units of the local
//! black-to-white contrast (+0.5 = as white as the ring, -0.5 = as black as the border). The quad is a
//! tag only when: the contrast is high enough; every border cell is black and every ring cell white by
//! at least `min_margin`; exactly one of the four orientation cells is white and the four ID cells are
//! unambiguous, by at least `min_margin`. The white orientation cell fixes the rotation; the corners are
//! re-ordered TL, TR, BR, BL of the upright tag.

use crate::error::Reject;
use crate::homography::{apply, square_to_quad};
use crate::image::{sample_bilinear, ImageView};
use crate::tag::{self, GRID, ID_CELLS, ORIENT_CELLS, RING_CELLS};
use nalgebra::{Matrix3, Vector3};
crate::params! {
    /// Parameters of the decode stage.
    pub struct DecodeParams {
        /// Minimum local white-minus-black contrast (gray levels) at the tag.
        min_contrast: f64 = 20.0,
        /// Minimum distance of every orientation and ID cell from the threshold, in units of the local
        /// black-to-white contrast.
        min_margin: f64 = 0.12,
        /// Minimum gap between the brightest border cell and the darkest ring cell, same units.
        min_gap: f64 = 0.25,
        /// Model decoding: the largest cell residual allowed, relative to the fitted cell contrast.
        max_residual: f64 = 0.45,
        /// Model decoding: the largest allowed ratio of RMS residuals, best hypothesis to runner-up.
        max_ratio: f64 = 0.6,
        /// A threshold reading this clean (margin, 0..1) stands even when the model cannot read the tag
        /// (strong bloom and saturation are outside the model).
        sure_margin: f64 = 0.4,
        /// Largest bloom (see [`estimate_bloom`], measured-square units) at which a reading is trusted as
        /// it is. Over-exposure plus blur makes white grow into black; past about a third of a cell (0.04)
        /// a lone black ID cell between white ones can vanish altogether and read white, so the ID would
        /// be a guess (e.g. ID 14 read as 15). Past it the reading stands only if the hidden-cell bound
        /// clears it (`min_hidden_gap`); otherwise the quad is rejected rather than misread.
        max_bloom: f64 = 0.04,
        /// The largest normalised value (0 black .. 1 white) a black orientation corner may read. Blur
        /// lifts a lone black ID cell about twice as much (four white neighbours against two), and with
        /// clipped whites past the point where it reads white; 0.25 keeps such a cell below the midpoint.
        max_corner_lift: f64 = 0.25,
        /// A quad past `max_bloom` or `max_corner_lift` is still read when every ID cell that reads white
        /// is brighter, by this much (normalised units), than any black cell could read there (the bound
        /// measured on the border, see [`hidden_cell_bound`]).
        min_hidden_gap: f64 = 0.15,
        /// How much more than the sum of its two one-sided border lifts a black orientation corner may read
        /// before the tone response is taken to have a toe (convex at the dark end), under which the
        /// hidden-cell bound is not trusted (see [`response_has_toe`]).
        max_toe: f64 = 0.05,
        /// Read the quads the checks above reject by likelihood ([`soft_read`]): reported, with an unsure
        /// ID, when their orientation is certain; the checks' own unsure readings then need a certain
        /// orientation too. Off: the checks alone (their unsure readings without that condition).
        likelihood: bool = true,
        /// Likelihood reading (a quad the checks above reject): the orientation is accepted, and the tag
        /// reported with its candidate IDs, when the best rotation's log-likelihood beats every other
        /// rotation's by this many nats (see [`soft_read`]; chosen on data, docs/detect.md).
        tau_orientation: f64 = 15.0,
        /// Likelihood reading: the IDs within this many nats of the best one are its candidates; a
        /// reading whose best ID beats every other ID in use by more is certain.
        tau_id: f64 = 50.0,
        /// Likelihood reading: the largest anomaly (nats) one cell may show, its squared residual under the
        /// best hypothesis over twice the residuals' robust variance. A pattern that differs from a tag
        /// in one cell (a decoy) fits every other cell tightly and that one not at all (55-1400 nats on the
        /// synthetic decoys); blur the model does not capture spreads its misfit over many cells (at most
        /// 22 on Tag0, 46 on over-exposed renders).
        max_outlier: f64 = 20.0,
        /// Likelihood reading: the noise floor (fraction of the contrast) under the model's residuals, so
        /// that a crisp render's near-zero residuals do not make every ratio infinite.
        noise_floor: f64 = 0.02,
    }
}

/// A decoded tag.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    /// The tag's ID (0..15).
    pub id: u32,
    /// Corners TL, TR, BR, BL of the upright tag.
    pub corners: [[f64; 2]; 4],
    /// Smallest distance of a cell (or half the border/ring gap) from the threshold, scaled to 0..1.
    pub margin: f64,
    /// Number of quarter turns (clockwise) that were undone.
    pub rotation: usize,
    /// The reading alone could not rule out IDs with hidden black cells; the ID is the expected one
    /// ([`decode_expecting`]).
    pub id_from_prior: bool,
}

/// Cells under an occluder (see [`crate::quad`]'s occluded borders): unknown, so excluded from the
/// level fits, the model fit and every score rather than counted as evidence. Bit `(r + 1) * 10 + (c + 1)`
/// is cell (r, c) for r, c in -1..=8: the tag's 8x8 cells and the ring of paper one cell outside it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Unknown(pub u128);

impl Unknown {
    /// Every cell known.
    pub const NONE: Unknown = Unknown(0);

    /// Whether cell (r, c) (-1..=8 each) is unknown.
    #[inline]
    pub fn has(&self, r: i32, c: i32) -> bool {
        (-1..=8).contains(&r) && (-1..=8).contains(&c) && self.0 >> ((r + 1) * 10 + (c + 1)) & 1 == 1
    }

    /// Marks cell (r, c) unknown.
    pub fn set(&mut self, r: i32, c: i32) {
        if (-1..=8).contains(&r) && (-1..=8).contains(&c) {
            self.0 |= 1u128 << ((r + 1) * 10 + (c + 1));
        }
    }

    /// The cells under the hidden stretches of the quad's sides (side i from corner i to corner i + 1 of
    /// the quad as given to the decoder, stretch `[t0, t1]` in fractions of the side, grown by `grow`):
    /// the paper cell outside and the two border cells inside along each stretch (an occluder at most
    /// 1.5 cells deep covers no more).
    pub fn from_hidden(hidden: &[Option<[f64; 2]>; 4], grow: f64) -> Unknown {
        let mut u = Unknown::NONE;
        let g = GRID as f64;
        for (side, h) in hidden.iter().enumerate() {
            let Some([t0, t1]) = *h else { continue };
            let (t0, t1) = (t0 - grow, t1 + grow);
            for j in -1..=8i32 {
                // Cell j along the side spans t in [j/8, (j+1)/8] measured from the side's first corner.
                let (a, b) = (j as f64 / g, (j + 1) as f64 / g);
                if b <= t0 || a >= t1 {
                    continue;
                }
                for depth in -1..=1i32 {
                    let (r, c) = match side {
                        0 => (depth, j),
                        1 => (j, 7 - depth),
                        2 => (7 - depth, 7 - j),
                        _ => (7 - j, depth),
                    };
                    u.set(r, c);
                }
            }
        }
        u
    }
}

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

/// Mean of 3x3 bilinear samples over the central 40% of cell (r, c) (r, c may lie outside 0..8: the
/// paper around the tag), on the grid stretched by `bloom` (tag units, see [`estimate_bloom`]).
fn cell_mean(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2], r: i32, c: i32) -> Option<f64> {
    let g = GRID as f64;
    let (su, sv) = (1.0 + 2.0 * bloom[0], 1.0 + 2.0 * bloom[1]);
    let mut acc = 0.0;
    for j in 0..3 {
        for i in 0..3 {
            let u = -bloom[0] + su * (c as f64 + 0.3 + 0.2 * i as f64) / g;
            let v = -bloom[1] + sv * (r as f64 + 0.3 + 0.2 * j as f64) / g;
            let p = apply(h, [u, v])?;
            acc += sample_bilinear(img, p[0], p[1])?;
        }
    }
    Some(acc / 9.0)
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

fn estimate_bloom_axis(img: &ImageView, h: &Matrix3<f64>, sides: [usize; 2]) -> f64 {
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

/// A cheap test before the refine stage: with one sample per cell centre on the coarse corners,
/// the 8 ring cells must be clearly brighter than the 48 border cells (medians compared). Rejects
/// the solid dark blobs that most textures produce without spending an edge fit on them; lenient
/// enough for corners a pixel or two off.
pub(crate) fn quick_check(img: &ImageView, corners: &[[f64; 2]; 4], min_contrast: f64) -> bool {
    let Some(h) = square_to_quad(corners) else { return false };
    let g = GRID as f64;
    let mut border = [0.0f64; 48];
    let mut nb = 0;
    let mut ring = [0.0f64; 8];
    let value = |r: usize, c: usize| -> Option<f64> {
        let p = apply(&h, [(c as f64 + 0.5) / g, (r as f64 + 0.5) / g])?;
        sample_bilinear(img, p[0], p[1])
    };
    for r in 0..GRID {
        for c in 0..GRID {
            if tag::is_border(r, c) {
                let Some(v) = value(r, c) else { return false };
                border[nb] = v;
                nb += 1;
            }
        }
    }
    for (k, &(r, c)) in RING_CELLS.iter().enumerate() {
        let Some(v) = value(r, c) else { return false };
        ring[k] = v;
    }
    let median = |a: &mut [f64]| {
        a.sort_by(|x, y| x.partial_cmp(y).unwrap());
        a[a.len() / 2]
    };
    median(&mut ring) - median(&mut border[..nb]) > 0.8 * min_contrast
}

/// The plain reading: a threshold in the gap between the known-black border cells and the
/// known-white ring cells, every orientation and ID cell at least `min_margin` from it.
fn threshold_decode(
    z: &[[f64; GRID]; GRID],
    params: &DecodeParams,
    unknown: &Unknown,
) -> Result<(u32, usize, f64), Reject> {
    // The threshold sits in the gap between the known-black (border) and known-white (ring) cells.
    // Blur and bloom lift the border cells next to white ones, so the gap's midpoint, not the
    // black/white midpoint, is the threshold; the gap must be wide.
    let mut max_black = f64::NEG_INFINITY;
    for (r, row) in z.iter().enumerate() {
        for (c, &zc) in row.iter().enumerate() {
            if tag::is_border(r, c) && !unknown.has(r as i32, c as i32) {
                max_black = max_black.max(zc);
            }
        }
    }
    let min_white = RING_CELLS.iter().map(|&(r, c)| z[r][c]).fold(f64::INFINITY, f64::min);
    let gap = min_white - max_black;
    if gap < params.min_gap {
        return Err(if max_black > 0.5 { Reject::BorderCellNotBlack } else { Reject::RingCellNotWhite });
    }
    let tau = 0.5 * (min_white + max_black);
    let mut min_abs = 0.5 * gap;
    // Orientation: exactly one white corner of the inner 4x4 (in image order TL, TR, BR, BL).
    let mut white_corner = None;
    for (i, &(r, c)) in ORIENT_CELLS.iter().enumerate() {
        let m = z[r][c] - tau;
        if m.abs() < params.min_margin {
            return Err(Reject::OrientationCellAmbiguous);
        }
        min_abs = min_abs.min(m.abs());
        if m > 0.0 {
            if white_corner.is_some() {
                return Err(Reject::SeveralWhiteOrientationCells);
            }
            white_corner = Some(i);
        }
    }
    let wc = white_corner.ok_or(Reject::NoWhiteOrientationCell)?;
    // In the image, the white corner is at ORIENT_CELLS[wc]; upright it is at index 2 (BR). The image
    // shows the upright tag turned clockwise by k = (wc + 2) % 4 quarter turns (TL->TR->BR->BL).
    let k = (wc + 2) % 4;
    let mut bits = [false; 4];
    for (b, bit) in bits.iter_mut().enumerate() {
        // Upright ID cell b sits, in the image, at ID position (b + k) % 4.
        let (ri, ci) = ID_CELLS[(b + k) % 4];
        let m = z[ri][ci] - tau;
        if m.abs() < params.min_margin {
            return Err(Reject::IdCellAmbiguous);
        }
        min_abs = min_abs.min(m.abs());
        *bit = m > 0.0;
    }
    let id = bits.iter().enumerate().map(|(b, &on)| (on as u32) << b).sum();
    Ok((id, k, (2.0 * min_abs).min(1.0)))
}

/// One hypothesis of the model reading: a tag (id, rotation k), its 64x5 design matrix and the inverse
/// of its normal matrix — both independent of the image, so they are built once for all 64 hypotheses.
struct Hypothesis {
    id: u32,
    k: usize,
    feats: [[f64; 5]; GRID * GRID],
    inv: nalgebra::SMatrix<f64, 5, 5>,
}

fn hypotheses() -> &'static [Hypothesis] {
    use nalgebra::{SMatrix, SVector};
    static H: std::sync::OnceLock<Vec<Hypothesis>> = std::sync::OnceLock::new();
    H.get_or_init(|| {
        let mut out = Vec::with_capacity(64);
        for id in 0..tag::NUM_IDS {
            let up = tag::pattern(id).expect("id in range");
            for k in 0..4 {
                let p = tag::rotate_cw(&up, k);
                let at = |r: i32, c: i32| -> f64 {
                    if r < 0 || c < 0 || r >= GRID as i32 || c >= GRID as i32 {
                        1.0
                    } else {
                        p[r as usize][c as usize] as u8 as f64
                    }
                };
                let mut feats = [[0.0f64; 5]; GRID * GRID];
                let mut ata = SMatrix::<f64, 5, 5>::zeros();
                for r in 0..GRID as i32 {
                    for c in 0..GRID as i32 {
                        // Vertical and horizontal neighbours apart: motion blur mixes along one direction.
                        let nv = (at(r - 1, c) + at(r + 1, c)) / 2.0;
                        let nh = (at(r, c - 1) + at(r, c + 1)) / 2.0;
                        let nd = (at(r - 1, c - 1) + at(r - 1, c + 1) + at(r + 1, c - 1) + at(r + 1, c + 1)) / 4.0;
                        let f = SVector::<f64, 5>::new(1.0, at(r, c), nv, nh, nd);
                        feats[(r as usize) * GRID + c as usize] = [f[0], f[1], f[2], f[3], f[4]];
                        ata += f * f.transpose();
                    }
                }
                if let Some(inv) = ata.try_inverse() {
                    out.push(Hypothesis { id, k, feats, inv });
                }
            }
        }
        out
    })
}

/// The model of [`model_decode`] fitted under every hypothesis (index as [`hypotheses`]): its residual
/// sum of squares over the known cells and its coefficients, `None` where the known cells leave it
/// undetermined. Unknown cells (under an occluder) are left out of the fit: weight 0.
fn fit_hypotheses(z: &[[f64; GRID]; GRID], unknown: &Unknown) -> Vec<Option<(f64, nalgebra::SVector<f64, 5>)>> {
    use nalgebra::SVector;
    let known = |i: usize| !unknown.has((i / GRID) as i32, (i % GRID) as i32);
    let masked = unknown.0 != 0;
    let zz: f64 = (0..GRID * GRID).filter(|&i| known(i)).map(|i| z[i / GRID][i % GRID].powi(2)).sum();
    hypotheses()
        .iter()
        .map(|hyp| {
            let mut atb = SVector::<f64, 5>::zeros();
            let mut ata = nalgebra::SMatrix::<f64, 5, 5>::zeros();
            for (i, f) in hyp.feats.iter().enumerate() {
                if !known(i) {
                    continue;
                }
                let zi = z[i / GRID][i % GRID];
                for j in 0..5 {
                    atb[j] += f[j] * zi;
                }
                if masked {
                    let fv = SVector::<f64, 5>::from(*f);
                    ata += fv * fv.transpose();
                }
            }
            let inv = if masked { ata.try_inverse()? } else { hyp.inv };
            let th = inv * atb;
            // Least squares: the residual sum of squares is z·z − (Aᵀz)·θ.
            Some(((zz - atb.dot(&th)).max(0.0), th))
        })
        .collect()
}

/// A reading's verdict: (id, rotation, margin) or why it failed.
type Reading = Result<(u32, usize, f64), Reject>;

/// Blur-aware decoding: every valid tag (16 IDs x 4 rotations) is a hypothesis for the whole 8x8
/// grid, and each is fitted to the normalised cell values with a linear cross-talk model
/// `z = a + b·P + c·NV + d·NH + e·ND`, where P is the hypothesis' own cell (1 = white), NV, NH and ND
/// the means of its vertical, horizontal and diagonal neighbours (the white paper outside the tag counts as white). Blur mixes each
/// cell with its neighbours — the model predicts exactly how much from the known cells — so a black
/// ID cell among white ones, lifted above a fixed threshold, still fits "black" better than "white".
/// Returns (id, rotation k, margin) when the best hypothesis explains every cell (largest residual
/// below `max_residual`·b) and is clearly better than the runner-up.
fn model_decode(
    z: &[[f64; GRID]; GRID],
    max_residual: f64,
    max_ratio: f64,
    unknown: &Unknown,
) -> (Option<(u32, usize)>, Reading) {
    use nalgebra::SVector;
    let known = |i: usize| !unknown.has((i / GRID) as i32, (i % GRID) as i32);
    let fits = fit_hypotheses(z, unknown);
    let mut best: Option<(f64, usize, SVector<f64, 5>)> = None; // (sse, hypothesis index, theta)
    let mut second = f64::INFINITY;
    for (hi, fit) in fits.iter().enumerate() {
        let Some((sse, th)) = *fit else { continue };
        match best {
            Some((bs, ..)) if sse >= bs => second = second.min(sse),
            _ => {
                if let Some((bs, ..)) = best {
                    second = second.min(bs);
                }
                best = Some((sse, hi, th));
            }
        }
    }
    let Some((sse, hi, th)) = best else { return (None, Err(Reject::NoHypothesisFits)) };
    let hyp = &hypotheses()[hi];
    let (id, k, b) = (hyp.id, hyp.k, th[1]);
    let mut worst: f64 = 0.0;
    for (i, f) in hyp.feats.iter().enumerate().filter(|(i, _)| known(*i)) {
        let pred: f64 = (0..5).map(|j| th[j] * f[j]).sum();
        worst = worst.max((z[i / GRID][i % GRID] - pred).abs());
    }
    let verdict = if b < 0.15 {
        Err(Reject::NoTagPattern)
    } else if worst > max_residual * b {
        Err(Reject::CellContradicts)
    } else {
        let ratio = (sse / second.max(1e-12)).sqrt();
        if ratio > max_ratio {
            Err(Reject::TwoTagsFit)
        } else {
            Ok((id, k, 1.0 - ratio))
        }
    };
    (Some((id, k)), verdict)
}

/// Bloom (measured-square units) below this is measurement noise: the grid and corners are left alone.
const BLOOM_SIGNIFICANT: f64 = 0.015;

/// Stage entry point: decodes the quad with corners clockwise on screen (any starting corner).
pub fn decode(img: &ImageView, corners: &[[f64; 2]; 4], params: &DecodeParams) -> Option<Decoded> {
    decode_verbose(img, corners, params).ok()
}

/// [`decode`], saying why a quad was rejected.
pub(crate) fn decode_verbose(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
) -> Result<Decoded, Reject> {
    decode_expecting(img, corners, params, None)
}

/// [`decode_verbose`] with prior knowledge: tag `expect` is known to be here (a tracker's prediction).
/// A quad too degraded to tell its ID from IDs with hidden black cells (strong bloom or lifted black
/// corners the hidden-cell bound cannot clear, crushed blacks, a toe in the tone curve; see
/// `read_with`) is then read anyway and accepted as `expect` when the reading is compatible with it:
/// the same orientation, and every ID cell that reads black black in `expect` too. Clean quads decode
/// as without a prior.
pub(crate) fn decode_expecting(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
    expect: Option<u32>,
) -> Result<Decoded, Reject> {
    decode_masked(img, corners, params, expect, &Unknown::NONE)
}

/// [`decode_expecting`] with the cells under an occluder unknown ([`Unknown`], cells as seen through
/// `corners` in the order given): left out of the level fits, the model and every check.
pub(crate) fn decode_masked(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
    expect: Option<u32>,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    decode_grids(&Grids::read(img, corners, params, unknown)?, params, expect, unknown)
}

/// The cells of one quad, read once for every reading of it (with and without a prior, by the checks
/// and by likelihood): on the grid stretched by the estimated bloom and, when that is significant, on
/// the plain grid too (the bloom estimate is itself a measurement on a blurred border: when the cells
/// do not read on its grid, they get a second chance on the plain one).
pub(crate) struct Grids {
    grids: Vec<Result<Grid, Reject>>,
    /// Past `max_bloom`: a reading stands only if the hidden-cell bound clears it.
    bloomed: bool,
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

/// [`decode_masked`] on cells already read.
pub(crate) fn decode_grids(
    g: &Grids,
    params: &DecodeParams,
    expect: Option<u32>,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    let mut first_err = None;
    for grid in &g.grids {
        let r = grid.as_ref().map_err(|e| *e).and_then(|grid| {
            let mut first = None;
            for white in grid.white_refs() {
                match read_with(&grid.cells, &white, &grid.corners, params, expect, g.bloomed, unknown) {
                    Ok(d) => return Ok(d),
                    Err(e) => {
                        first.get_or_insert(e);
                    }
                }
            }
            Err(first.unwrap_or(Reject::NoWhiteReference))
        });
        match r {
            Ok(d) => return Ok(d),
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    Err(first_err.unwrap_or(Reject::CellsOutsideImage))
}

/// The "not a tag" test of [`soft_read`]: the worst cell's squared residual under hypothesis `hyp`
/// (coefficients `th`, residuals in units of its fitted contrast) over twice the residuals' robust
/// variance (1.4826 x their median absolute value, at least `floor`), in nats: the log-likelihood a
/// pattern gains by having that one cell differ from the tag.
fn cell_anomaly(
    z: &[[f64; GRID]; GRID],
    hyp: &Hypothesis,
    th: &nalgebra::SVector<f64, 5>,
    unknown: &Unknown,
    floor: f64,
) -> f64 {
    let mut r: Vec<f64> = (0..GRID * GRID)
        .filter(|&i| !unknown.has((i / GRID) as i32, (i % GRID) as i32))
        .map(|i| {
            let pred: f64 = (0..5).map(|j| th[j] * hyp.feats[i][j]).sum();
            ((z[i / GRID][i % GRID] - pred) / th[1]).abs()
        })
        .collect();
    r.sort_by(f64::total_cmp);
    let sigma = (1.4826 * r[r.len() / 2]).max(floor);
    0.5 * (r[r.len() - 1] / sigma).powi(2)
}

/// A quad read by likelihood alone: the orientation its cells support and how well each ID fits.
#[derive(Clone, Debug)]
pub(crate) struct SoftReading {
    /// Quarter turns (clockwise) undone.
    pub rotation: usize,
    /// Corners TL, TR, BR, BL of the upright tag.
    pub corners: [[f64; 2]; 4],
    /// Log-likelihood ratio (nats) of the best rotation to the best of the other three.
    pub llr_orientation: f64,
    /// Log-likelihood (nats) of each ID at that rotation, relative to the best ID (0; −∞ where the
    /// model is undetermined).
    pub ll_id: [f64; tag::NUM_IDS as usize],
}

/// Reads a quad by likelihood alone, the decision rule of issue #10 (docs/detect.md, "Decoding by
/// likelihood"): every hypothesis (16 IDs x 4 rotations) is fitted with the blur model of
/// [`model_decode`] on each grid and white reference the checks try, and scored by its profile
/// log-likelihood under Gaussian noise of unknown level, `−(n/2)·ln(SSE/n + σ0²)` over the n known
/// cells (σ0 = [`DecodeParams::noise_floor`]): whatever the model does not explain (bloom, clipping,
/// a codec) counts as noise, so a tag the model fits badly gets small ratios, never confident ones.
/// The reading kept is the one whose orientation is best supported. `None` without contrast, or when
/// no hypothesis shows a tag pattern (the fitted contrast of the best below 0.15).
pub(crate) fn soft_read(g: &Grids, params: &DecodeParams, unknown: &Unknown) -> Option<SoftReading> {
    let n = (0..GRID * GRID).filter(|&i| !unknown.has((i / GRID) as i32, (i % GRID) as i32)).count() as f64;
    let mut best: Option<SoftReading> = None;
    for grid in g.grids.iter().flatten() {
        let black = fit_plane(&border_samples(&grid.cells, unknown));
        for white in grid.white_refs() {
            let white = fit_plane(&white);
            let mut z = [[0.0; GRID]; GRID];
            let mut flat = false;
            for (r, row) in z.iter_mut().enumerate() {
                for (c, zc) in row.iter_mut().enumerate() {
                    let (u, v) = cell_centre(r as f64, c as f64);
                    let b = black[0] + black[1] * u + black[2] * v;
                    let w = white[0] + white[1] * u + white[2] * v;
                    flat |= w - b < params.min_contrast;
                    *zc = (grid.cells[r][c] - b) / (w - b);
                }
            }
            if flat {
                continue;
            }
            let fits = fit_hypotheses(&z, unknown);
            let ll: Vec<f64> = fits
                .iter()
                .map(|f| match f {
                    Some((sse, _)) => -0.5 * n * (sse / n + params.noise_floor.powi(2)).ln(),
                    None => f64::NEG_INFINITY,
                })
                .collect();
            let Some(bi) = (0..ll.len()).max_by(|&a, &b| ll[a].total_cmp(&ll[b])) else { continue };
            let hyps = hypotheses();
            let Some((_, th)) = fits[bi] else { continue };
            if th[1] < 0.15 {
                continue;
            }
            let k = hyps[bi].k;
            let other = (0..ll.len()).filter(|&i| hyps[i].k != k).map(|i| ll[i]).fold(f64::NEG_INFINITY, f64::max);
            let llr_orientation = ll[bi] - other;
            if best.as_ref().is_some_and(|b| llr_orientation <= b.llr_orientation)
                || cell_anomaly(&z, &hyps[bi], &th, unknown, params.noise_floor) > params.max_outlier
            {
                continue;
            }
            let mut ll_id = [f64::NEG_INFINITY; tag::NUM_IDS as usize];
            for (i, hyp) in hyps.iter().enumerate().filter(|(_, hyp)| hyp.k == k) {
                ll_id[hyp.id as usize] = ll[i] - ll[bi];
            }
            // Upright corner j (TL, TR, BR, BL) is image corner (j + k) % 4.
            let corners = std::array::from_fn(|j| grid.corners[(j + k) % 4]);
            best = Some(SoftReading { rotation: k, corners, llr_orientation, ll_id });
        }
    }
    best
}

/// The cells of one quad read on one grid: the tag's 8x8, the paper around it, and the corners that
/// go with that grid.
struct Grid {
    cells: [[f64; GRID]; GRID],
    paper: Option<Vec<(f64, f64, f64)>>,
    corners: [[f64; 2]; 4],
}

impl Grid {
    /// Reads the cells on the grid stretched by `bloom`.
    fn read(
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
        let clipped = RING_CELLS.iter().filter(|&&(r, c)| cells[r][c] >= 250.0).count() >= 3;
        let b = bloom.map(|d| if clipped && d.abs() > BLOOM_SIGNIFICANT { d } else { 0.0 });
        let corners = if b == [0.0, 0.0] {
            *corners
        } else {
            let at = |u: f64, v: f64| apply(h, [u, v]).ok_or(Reject::DegenerateQuad);
            [at(-b[0], -b[1])?, at(1.0 + b[0], -b[1])?, at(1.0 + b[0], 1.0 + b[1])?, at(-b[0], 1.0 + b[1])?]
        };
        Ok(Grid { cells, paper: read_paper(img, h, bloom, unknown), corners })
    }

    /// The white references, in the order tried: first the paper just outside the tag (a ring of 36
    /// cells one cell out, untouched by the tag's own pattern, so it stays white when blur greys the
    /// 1-cell-wide white ring of a tiny tag), then, where there is no clean paper there (a thin margin,
    /// the image border), the tag's own white ring.
    fn white_refs(&self) -> impl Iterator<Item = Vec<(f64, f64, f64)>> + '_ {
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
fn cell_centre(r: f64, c: f64) -> (f64, f64) {
    let g = GRID as f64;
    ((c + 0.5) / g - 0.5, (r + 0.5) / g - 0.5)
}

/// The 36 cells of paper one cell outside the tag (same sampling as [`read_cells`]); `None` when any
/// is outside the image.
fn read_paper(img: &ImageView, h: &Matrix3<f64>, bloom: [f64; 2], unknown: &Unknown) -> Option<Vec<(f64, f64, f64)>> {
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

/// The brightest a black ID cell could read (normalised cells `z`), whatever the blur: an upper bound
/// measured on the border. Model: the image is the tag blurred by any point-spread function (motion,
/// defocus, both), then passed through a monotone response that is concave above black (gain and
/// clipping, gamma; a toe that crushes the blacks is not, see `read_with`), possibly blurred again
/// (codec). A black cell surrounded by white loses, at a sample point, the fraction of
/// the PSF that lands outside the cell; by the union bound that is at most the sum of the fractions
/// beyond its left, right, top and bottom edges. Each of those is what the border reads at the mirrored
/// depth inside its inner edge (the border cells next to the middle ring cells, which have the white
/// ring on one side and, two cells away, the paper). A concave response keeps sums subadditive, so
/// the bound survives it: a black ID cell reads at most `L + R + T + B`, those four being the
/// readings of the border cells beside the ring on each side (the larger of each pair). A cell on
/// the wrong side of the grid by a fraction of a cell reads brighter than the bound says; hence the
/// gap [`DecodeParams::min_hidden_gap`]. So does blur wider than about a cell: the border cell's white
/// side then also holds black orientation corners, and the bound falls short by up to 0.08 (isotropic
/// σ = 1.25 cells). Cells with black neighbours read darker than a lone one.
///
/// `y` must be normalised from a level at or below the true black: a black level lifted by β
/// (normalised) would lower the bound by about 3β, so [`read_with`] passes cells normalised from the
/// darkest border cell, not from the fitted black plane.
#[cfg(test)]
pub(crate) fn hidden_cell_bound(y: &[[f64; GRID]; GRID]) -> f64 {
    hidden_cell_bound_known(y, &Unknown::NONE)
}

/// [`hidden_cell_bound`] from the known cells only (see [`one_sided_lifts`]).
fn hidden_cell_bound_known(y: &[[f64; GRID]; GRID], unknown: &Unknown) -> f64 {
    one_sided_lifts(y, unknown).iter().sum()
}

/// The lifts the border shows on each side, named by where the white is: [east, west, south, north]
/// (the border cells left of, right of, above and below the middle ring cells; the larger of each pair).
/// Unknown cells (under an occluder) are left out; a side with both cells unknown takes the largest
/// lift of the other sides.
fn one_sided_lifts(y: &[[f64; GRID]; GRID], unknown: &Unknown) -> [f64; 4] {
    let val = |a: (usize, usize)| (!unknown.has(a.0 as i32, a.1 as i32)).then(|| y[a.0][a.1]);
    let side = |a: (usize, usize), b: (usize, usize)| match (val(a), val(b)) {
        (None, None) => None,
        (x, z) => Some(x.unwrap_or(f64::NEG_INFINITY).max(z.unwrap_or(f64::NEG_INFINITY)).max(0.0)),
    };
    let s = [side((3, 1), (4, 1)), side((3, 6), (4, 6)), side((1, 3), (1, 4)), side((6, 3), (6, 4))];
    let fallback = s.iter().flatten().copied().fold(0.0f64, f64::max);
    s.map(|v| v.unwrap_or(fallback))
}

/// Whether the tone response looks convex at the dark end (a toe), which the hidden-cell bound may not
/// survive: everything white around a black orientation corner lies beyond one of its two inner edges,
/// so under blur and a concave response its lift is at most the sum of the two one-sided lifts the
/// border shows (the border cells beside the ring, as in [`hidden_cell_bound`]). A corner lifted more
/// than that, by `tol`, means small lifts were squeezed (a toe) relative to larger ones.
#[cfg(test)]
pub(crate) fn response_has_toe(y: &[[f64; GRID]; GRID], tol: f64) -> bool {
    response_has_toe_known(y, tol, &Unknown::NONE)
}

fn response_has_toe_known(y: &[[f64; GRID]; GRID], tol: f64, unknown: &Unknown) -> bool {
    let [east, west, south, north] = one_sided_lifts(y, unknown);
    // Orientation corners (image order TL, TR, BR, BL) and the two directions their white lies in.
    let sums = [east + south, west + south, west + north, east + north];
    let corners = [y[2][2], y[2][5], y[5][5], y[5][2]];
    // The white orientation corner reads white, far above any sum; only black ones can show a toe.
    corners.iter().zip(sums).any(|(&c, s)| c < 0.5 && c > s + tol)
}

/// A suspect reading (a black ID cell could be hidden): rejected without a prior, with one marked
/// `degraded` so that the prior decides the ID.
fn suspect(expect: Option<u32>, degraded: &mut bool, why: Reject) -> Result<(), Reject> {
    if expect.is_none() {
        return Err(why);
    }
    *degraded = true;
    Ok(())
}

/// The known border cells as (u, v, value) (the black level's samples).
fn border_samples(cells: &[[f64; GRID]; GRID], unknown: &Unknown) -> Vec<(f64, f64, f64)> {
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

/// Normalises the cells between the border's black plane and the given white samples' plane, then
/// reads them both ways.
#[allow(clippy::too_many_arguments)]
fn read_with(
    cells: &[[f64; GRID]; GRID],
    white_samples: &[(f64, f64, f64)],
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
    expect: Option<u32>,
    bloomed: bool,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    let known = |r: usize, c: usize| !unknown.has(r as i32, c as i32);
    let border = border_samples(cells, unknown);
    let black = fit_plane(&border);
    let white = fit_plane(white_samples);
    let floor = border.iter().map(|b| b.2).fold(f64::INFINITY, f64::min);
    // The hidden-cell bound's white is the brightest cell when that is above the fitted white (blur
    // greys the paper beside the border; a cell above "white" would make the gap look wider than it is).
    let top = (0..GRID * GRID)
        .filter(|&i| known(i / GRID, i % GRID))
        .map(|i| cells[i / GRID][i % GRID])
        .fold(f64::NEG_INFINITY, f64::max);
    // Normalised cell values: 0 at the local black level, 1 at the local white level; `y`, the same
    // from the darkest border cell (the crushed-blacks check); `yb`, as `y` but with the brightest cell
    // as white where that is above the fitted white (the hidden-cell bound and the toe test).
    let mut z = [[0.0; GRID]; GRID];
    let mut y = [[0.0; GRID]; GRID];
    let mut yb = [[0.0; GRID]; GRID];
    for r in 0..GRID {
        for c in 0..GRID {
            let (u, v) = cell_centre(r as f64, c as f64);
            let b = black[0] + black[1] * u + black[2] * v;
            let w = white[0] + white[1] * u + white[2] * v;
            if w - b < params.min_contrast {
                return Err(Reject::TooLittleContrast);
            }
            z[r][c] = (cells[r][c] - b) / (w - b);
            y[r][c] = (cells[r][c] - floor) / (w - floor).max(1e-9);
            yb[r][c] = (cells[r][c] - floor) / (w.max(top) - floor).max(1e-9);
        }
    }
    // Two readings: the plain threshold one and the blur-aware model. A tag is accepted when one of
    // them reads it cleanly and the other's best guess is the same tag; any disagreement rejects it.
    // (Blur lifts black cells among white ones past a fixed threshold — the model sees through it;
    // bloom and saturation in real footage are not linear — the threshold reading copes.)
    let (guess, model) = model_decode(&z, params.max_residual, params.max_ratio, unknown);
    // Every ID cell that reads white (tag `id` seen at rotation `k`) is brighter than any black cell
    // could read here, by `min_hidden_gap`.
    let bound = hidden_cell_bound_known(&yb, unknown);
    let toe = response_has_toe_known(&yb, params.max_toe, unknown);
    let clears_hidden = |id: u32, k: usize| {
        !toe && (0..4).all(|b| {
            let (ri, ci) = ID_CELLS[(b + k) % 4];
            (id >> b) & 1 == 0 || yb[ri][ci] >= bound + params.min_hidden_gap
        })
    };
    let plain = threshold_decode(&z, params, unknown);
    let mut degraded = false; // suspect, with a prior to decide the ID
    let (id, k, margin) = match (plain, model) {
        (Ok((sid, sk, sm)), Ok((mid, mk, mm))) => {
            if (sid, sk) != (mid, mk) {
                return Err(Reject::ReadingsDisagree);
            }
            (sid, sk, sm.max(mm))
        }
        (Ok((sid, sk, sm)), Err(why)) => {
            // The model sees two tags fitting equally well and a toe makes the bound unreliable: the
            // threshold reading would be a guess between them.
            if toe && why == Reject::TwoTagsFit {
                suspect(expect, &mut degraded, why)?;
            }
            // A clean threshold reading outvotes the model's different guess only if none of its white
            // ID cells could be a black one lifted by blur (a lone black cell can read 0.75 and clear
            // the threshold by a wide margin while the model, rightly, prefers the black reading).
            if guess != Some((sid, sk)) && (sm < params.sure_margin || !clears_hidden(sid, sk)) {
                return Err(why);
            }
            (sid, sk, sm)
        }
        (Err(_), Ok((mid, mk, mm))) => (mid, mk, mm),
        (Err(why), Err(_)) => return Err(why),
    };
    // Blur lifts a black cell among white ones (clipped whites lift it all the way to white), and a
    // lone black ID cell (four white neighbours) is lifted about twice as much as a black orientation
    // corner (two white ring neighbours, two border ones). So the black corners must stay dark enough
    // that a lone black ID cell would still have read black; otherwise a white ID reading is a guess.
    // The same goes for strong bloom. Either suspicion is lifted when the white ID cells are measurably
    // brighter than the hidden-cell bound: no black cell could have read that bright.
    let white_corner = (2 + k) % 4; // image index of the upright BR corner
    let lifted =
        ORIENT_CELLS.iter().enumerate().any(|(i, &(r, c))| i != white_corner && z[r][c] > params.max_corner_lift);
    if (bloomed || lifted) && !clears_hidden(id, k) {
        suspect(expect, &mut degraded, if bloomed { Reject::Bloomed } else { Reject::CornersLifted })?;
    }
    // Crushed blacks: when the darkest border cells sit at the image's floor, a tone curve (levels, a
    // contrast stretch) has clipped the dark side. That erases the lift blur gives the border and the
    // black corners, which the checks above and the hidden-cell bound read, while a lone black ID cell,
    // lifted about twice as much, can come through as white (and a white ID cell between black ones
    // can go black). So with clipped blacks any sign of blur (a border cell lifted, a ring cell
    // darkened, a cell half-way) makes the reading a guess, and the bound cannot clear it.
    let at_floor = border.iter().filter(|b| b.2 <= floor + 2.0).count();
    if floor <= 2.0 && at_floor >= 4 {
        let half_way = |v: f64| v > 0.08 && v < 0.85;
        let border_lift = (0..GRID * GRID)
            .filter(|&i| tag::is_border(i / GRID, i % GRID) && known(i / GRID, i % GRID))
            .map(|i| y[i / GRID][i % GRID])
            .fold(f64::NEG_INFINITY, f64::max);
        let ring_dip = RING_CELLS.iter().map(|&(r, c)| y[r][c]).fold(f64::INFINITY, f64::min);
        let inner_half_way = ORIENT_CELLS.iter().chain(ID_CELLS.iter()).any(|&(r, c)| half_way(y[r][c]));
        if border_lift > 0.08 || ring_dip < 0.85 || inner_half_way {
            suspect(expect, &mut degraded, Reject::CrushedBlacks)?;
        }
    }
    let id_from_prior = degraded; // (only ever set with a prior)
    let id = match (degraded, expect) {
        (true, Some(x)) => {
            // Bits that read black are black (bit b of an ID is white = 1): x may only add black bits.
            if x >= tag::NUM_IDS {
                return Err(Reject::BadExpectedId);
            }
            if (x | id) != id {
                return Err(Reject::ContradictsExpected);
            }
            x
        }
        _ => id,
    };
    // Upright corner j (TL, TR, BR, BL) is image corner (j + k) % 4.
    let mut out = [[0.0; 2]; 4];
    for (j, o) in out.iter_mut().enumerate() {
        *o = corners[(j + k) % 4];
    }
    Ok(Decoded { id, corners: out, margin, rotation: k, id_from_prior })
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// Renders tag `id` through `h` (unit square -> image), 8x8 supersampling, black 30 / white 220,
    /// with a white margin of one cell around it.
    pub fn render_tag(w: usize, hgt: usize, id: u32, h: &Matrix3<f64>) -> Vec<u8> {
        let pat = tag::pattern(id).unwrap();
        let hi = h.try_inverse().unwrap();
        crate::testutil::supersample(w, hgt, 8, |sx, sy| {
            let p = hi * Vector3::new(sx, sy, 1.0);
            let (u, v) = (p.x / p.z, p.y / p.z);
            if (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v) && !pat[(v * 8.0) as usize][(u * 8.0) as usize] {
                30.0
            } else {
                220.0
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::render_tag;
    use super::*;

    #[test]
    fn square_to_quad_maps_corners() {
        let q = [[10.0, 12.0], [50.0, 9.0], [55.0, 48.0], [8.0, 44.0]];
        let h = square_to_quad(&q).unwrap();
        for (k, (u, v)) in [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)].iter().enumerate() {
            let p = apply(&h, [*u, *v]).unwrap();
            assert!((p[0] - q[k][0]).abs() < 1e-9 && (p[1] - q[k][1]).abs() < 1e-9);
        }
    }

    #[test]
    fn decodes_every_id_in_every_rotation() {
        let base = [[14.0, 12.0], [62.0, 16.0], [60.0, 63.0], [11.0, 58.0]];
        for id in 0..16 {
            let h = square_to_quad(&base).unwrap();
            let img = render_tag(76, 76, id, &h);
            let view = ImageView::gray(&img, 76, 76).unwrap();
            for k in 0..4 {
                // Present the corners starting at a different one: the decoder must undo it.
                let mut q = base;
                q.rotate_left(k);
                let d = decode(&view, &q, &DecodeParams::default()).expect("decoded");
                assert_eq!(d.id, id);
                assert_eq!(d.corners, base, "id {id} start {k}");
                assert!(d.margin > 0.5, "margin {}", d.margin);
                // The likelihood reading: the right orientation by far more than tau_orientation, the
                // true ID its best, the same upright corners.
                let p = DecodeParams::default();
                let g = Grids::read(&view, &q, &p, &Unknown::NONE).unwrap();
                let s = soft_read(&g, &p, &Unknown::NONE).expect("read");
                assert!(s.llr_orientation > 3.0 * p.tau_orientation, "id {id}: {}", s.llr_orientation);
                assert_eq!(s.corners, base, "id {id} start {k}");
                assert_eq!(s.ll_id[id as usize], 0.0, "id {id}: {:?}", s.ll_id);
            }
        }
    }

    #[test]
    fn soft_read_has_no_orientation_for_a_blank_frame() {
        let base = [[14.0, 12.0], [62.0, 16.0], [60.0, 63.0], [11.0, 58.0]];
        let p = DecodeParams::default();
        // A blank white square inside a black frame has no orientation to read.
        let h = square_to_quad(&base).unwrap();
        let blank = crate::testutil::supersample(76, 76, 4, |x, y| {
            let q = h.try_inverse().unwrap() * Vector3::new(x, y, 1.0);
            let (u, v) = (q[0] / q[2], q[1] / q[2]);
            let inside = (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v);
            let inner = (0.25..0.75).contains(&u) && (0.25..0.75).contains(&v);
            if inside && !inner {
                30.0
            } else {
                220.0
            }
        });
        let view = ImageView::gray(&blank, 76, 76).unwrap();
        let g = Grids::read(&view, &base, &p, &Unknown::NONE).unwrap();
        assert!(soft_read(&g, &p, &Unknown::NONE).is_none_or(|s| s.llr_orientation < p.tau_orientation));
    }

    /// Separable box blur of radius 1, `passes` times (approximates a Gaussian of sigma ~0.8·sqrt(passes)).
    fn box_blur(img: &mut [u8], w: usize, h: usize, passes: usize) {
        for _ in 0..passes {
            let src: Vec<f64> = img.iter().map(|&v| v as f64).collect();
            let mut tmp = src.clone();
            for y in 0..h {
                for x in 1..w - 1 {
                    tmp[y * w + x] = (src[y * w + x - 1] + src[y * w + x] + src[y * w + x + 1]) / 3.0;
                }
            }
            for y in 1..h - 1 {
                for x in 0..w {
                    img[y * w + x] =
                        ((tmp[(y - 1) * w + x] + tmp[y * w + x] + tmp[(y + 1) * w + x]) / 3.0).round() as u8;
                }
            }
        }
    }

    #[test]
    fn tiny_blurred_tags_decode_right_or_not_at_all() {
        // 18 px tags blurred to sigma ~1.1 px: a black ID cell among white ones is lifted past any fixed
        // threshold, so only the cross-talk model reads these; it must never read a wrong ID.
        let base = [[20.2, 19.6], [38.1, 20.4], [37.4, 38.3], [19.5, 37.7]];
        let h = square_to_quad(&base).unwrap();
        let mut right = 0;
        for id in 0..16 {
            let mut img = render_tag(58, 58, id, &h);
            box_blur(&mut img, 58, 58, 2);
            let view = ImageView::gray(&img, 58, 58).unwrap();
            if let Some(d) = decode(&view, &base, &DecodeParams::default()) {
                assert_eq!(d.id, id, "wrong id");
                right += 1;
            }
        }
        assert!(right >= 10, "only {right} of 16 read"); // 11 measured
    }

    /// Blur along x, then exposure `gain` clipped at 255 (an over-exposed sensor).
    fn blur_then_clip(img: &mut [u8], w: usize, h: usize, len: usize, gain: f64) {
        let src = img.to_vec();
        for y in 0..h {
            for x in 0..w {
                let (lo, hi) = (x.saturating_sub(len / 2), (x + len / 2).min(w - 1));
                let m = (lo..=hi).map(|i| src[y * w + i] as f64).sum::<f64>() / (hi - lo + 1) as f64;
                img[y * w + x] = (m * gain).min(255.0) as u8;
            }
        }
    }

    #[test]
    fn over_exposed_blur_never_reads_a_hidden_black_cell_as_white() {
        // 56 px tag (7 px cells), blurred 15 px along x then clipped at 2x exposure: a lone black ID
        // cell between white ones reads white, so without a prior every ID with one is rejected
        // (not read as the ID with that bit set); with the right ID expected, it is accepted.
        let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
        let h = square_to_quad(&base).unwrap();
        let params = DecodeParams::default();
        let mut rejected_then_expected = 0;
        for id in 0..16 {
            let mut img = render_tag(96, 96, id, &h);
            blur_then_clip(&mut img, 96, 96, 15, 2.0);
            let view = ImageView::gray(&img, 96, 96).unwrap();
            match decode_verbose(&view, &base, &params) {
                Ok(d) => assert_eq!(d.id, id, "id {id} read as {}", d.id),
                Err(_) => {
                    if let Ok(d) = decode_expecting(&view, &base, &params, Some(id)) {
                        assert_eq!(d.id, id);
                        rejected_then_expected += 1;
                    }
                }
            }
            // A prior never overrides black cells that are seen: ID 0 (all black) is not any other ID.
            if id == 0 {
                for other in 1..16 {
                    if let Ok(d) = decode_expecting(&view, &base, &params, Some(other)) {
                        assert_eq!(d.id, 0, "ID 0 accepted as {other}");
                    }
                }
            }
        }
        assert!(rejected_then_expected >= 1, "the prior never helped");
    }

    /// Line blur over 2n+1 pixels along (dx, dy), then exposure `gain` clipped at 255.
    fn line_blur_then_clip(img: &mut [u8], w: usize, h: usize, n: i64, (dx, dy): (i64, i64), gain: f64) {
        let src = img.to_vec();
        for y in 0..h as i64 {
            for x in 0..w as i64 {
                let (mut acc, mut cnt) = (0.0, 0.0);
                for t in -n..=n {
                    let (sx, sy) = (x + t * dx, y + t * dy);
                    if (0..w as i64).contains(&sx) && (0..h as i64).contains(&sy) {
                        acc += src[(sy as usize) * w + sx as usize] as f64;
                        cnt += 1.0;
                    }
                }
                img[(y as usize) * w + x as usize] = (acc / cnt * gain).min(255.0) as u8;
            }
        }
    }

    #[test]
    fn hidden_cell_bound_bounds_a_lone_black_cell() {
        // The theory behind the bound, checked on renders: a lone black ID cell (IDs 7, 11, 13, 14),
        // blurred along x, y or a diagonal, or isotropically, then over-exposed and clipped, never reads
        // brighter than the bound measured on the border (cells normalised from the darkest border
        // cell, as read_with does). And the bound is not vacuous: with mild blur it is far below white.
        let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
        let h = square_to_quad(&base).unwrap();
        let mut worst_slack = f64::INFINITY;
        for id in [7u32, 11, 13, 14] {
            let up = tag::pattern(id).unwrap();
            let (br, bc) = (0..GRID * GRID)
                .map(|i| (i / GRID, i % GRID))
                .find(|&(r, c)| (3..5).contains(&r) && (3..5).contains(&c) && !up[r][c])
                .unwrap();
            for (n, dir) in [(1, (1, 0)), (4, (1, 0)), (7, (0, 1)), (5, (1, 1)), (9, (1, -1)), (12, (1, 0))] {
                for gain in [1.0, 1.4, 2.0, 3.0] {
                    for iso in [0, 2] {
                        let mut img = render_tag(96, 96, id, &h);
                        box_blur(&mut img, 96, 96, iso);
                        line_blur_then_clip(&mut img, 96, 96, n, dir, gain);
                        let view = ImageView::gray(&img, 96, 96).unwrap();
                        let cells = read_cells(&view, &h, [0.0, 0.0]).unwrap();
                        let floor = (0..GRID * GRID)
                            .filter(|&i| tag::is_border(i / GRID, i % GRID))
                            .map(|i| cells[i / GRID][i % GRID])
                            .fold(f64::INFINITY, f64::min);
                        let white = (220.0 * gain).min(255.0);
                        let y = cells.map(|row| row.map(|v| (v - floor) / (white - floor)));
                        let bound = hidden_cell_bound(&y);
                        assert!(
                            y[br][bc] <= bound + 0.02,
                            "id {id} blur {n}x{dir:?} iso {iso} gain {gain}: black cell {} > bound {bound}",
                            y[br][bc]
                        );
                        worst_slack = worst_slack.min(bound - y[br][bc]);
                        if n == 1 && iso == 0 {
                            assert!(bound < 0.3, "mild blur, bound {bound}");
                        }
                    }
                }
            }
        }
        assert!(worst_slack < 0.15, "the bound is never tight (slack {worst_slack}): the test is too easy");
    }

    #[test]
    fn a_toe_shows_at_the_black_corners() {
        // Blur then gain and clipping (concave): the black orientation corners stay within the sum of
        // their two one-sided border lifts. The same blur through a steep S-curve (a toe) lifts them
        // above it. Cells normalised from the darkest border cell, as read_with does.
        let base = [[20.0, 20.0], [76.0, 20.0], [76.0, 76.0], [20.0, 76.0]];
        let h = square_to_quad(&base).unwrap();
        let normalised = |img: &[u8]| {
            let view = ImageView::gray(img, 96, 96).unwrap();
            let cells = read_cells(&view, &h, [0.0, 0.0]).unwrap();
            let floor = (0..GRID * GRID)
                .filter(|&i| tag::is_border(i / GRID, i % GRID))
                .map(|i| cells[i / GRID][i % GRID])
                .fold(f64::INFINITY, f64::min);
            let top = cells.iter().flatten().copied().fold(f64::NEG_INFINITY, f64::max);
            cells.map(|row| row.map(|v| (v - floor) / (top - floor)))
        };
        let mut toes = 0;
        for id in [0u32, 7, 15] {
            for (passes, gain) in [(1, 1.0), (3, 1.0), (3, 1.8), (6, 1.4), (12, 1.0), (12, 1.6), (20, 1.3), (30, 1.5)] {
                let mut img = render_tag(96, 96, id, &h);
                box_blur(&mut img, 96, 96, passes);
                line_blur_then_clip(&mut img, 96, 96, 0, (1, 0), gain);
                assert!(!response_has_toe(&normalised(&img), 0.05), "id {id}, {passes} passes, gain {gain}");
                let s_curve = |v: u8| {
                    let f = |x: f64| 1.0 / (1.0 + (-12.0 * (x - 0.6)).exp());
                    (255.0 * (f(v as f64 / 255.0) - f(0.0)) / (f(1.0) - f(0.0))).round() as u8
                };
                let curved: Vec<u8> = img.iter().map(|&v| s_curve(v)).collect();
                toes += response_has_toe(&normalised(&curved), 0.05) as usize;
            }
        }
        // Light blur lifts nothing for the toe to squeeze; from about 0.4 cell on it shows (7 of 24).
        assert!(toes >= 5, "the S-curve showed a toe in only {toes} of 24 renders");
    }

    #[test]
    fn rejects_blank_frame_and_flat_patch() {
        // A black frame with a white inside: all four orientation cells white.
        let (w, hh) = (60, 60);
        let mut img = vec![220u8; w * hh];
        for y in 10..50 {
            for x in 10..50 {
                let inner = (20..40).contains(&x) && (20..40).contains(&y);
                if !inner {
                    img[y * w + x] = 30;
                }
            }
        }
        let view = ImageView::gray(&img, w, hh).unwrap();
        let q = [[9.5, 9.5], [49.5, 9.5], [49.5, 49.5], [9.5, 49.5]];
        assert!(decode(&view, &q, &DecodeParams::default()).is_none());
        let flat = vec![128u8; w * hh];
        let view = ImageView::gray(&flat, w, hh).unwrap();
        assert!(decode(&view, &q, &DecodeParams::default()).is_none());
    }
}
