//! The whole marker's forward model, fitted to its corners once its ID is known (see [`super`] and
//! [`pattern_fit`]).
//!
//! Once a tag has read, every cell of it is known, so every edge inside it is a measurement of its
//! homography, not only the four sides of the border. The model of pixel `p`:
//!
//! `I(p) = (a0 + a1·x + a2·y) + (b0 + b1·x + b2·y) · T(H⁻¹ p)`
//!
//! - `T` is the pattern (white 1, black 0, white outside) blurred by a Gaussian of `σ` px in the image
//!   (defocus and the pixel's own area: `σ² + 1/12`), mapped into the tag's cells through the local scale
//!   of `H⁻¹` along each of the tag's axes. A blurred cell is a product of two differences of normal
//!   CDFs, so `T` and its derivatives are closed-form.
//! - The two planes are the ink and paper levels under a lighting gradient; they are linear, solved by
//!   least squares for every trial of the non-linear parameters (variable projection).
//! - A pixel at 0 or 255 is censored: it says only that the model is at or beyond the clip.
//! - Huber weights at 2.5 robust standard deviations, so an occluder or a stray edge does not drag the
//!   fit.
//!
//! The non-linear parameters are the four corners and `σ`, fitted by Levenberg–Marquardt with the planes
//! eliminated from its normal equations (variable projection). What the model does not hold: a motion
//! blur's line-shaped PSF (a symmetric Gaussian fitted to a streak moves the edges of cells one streak
//! apart) and a tone curve. Measured in docs/detect.md ("The pattern fit"): that is why the fit declines
//! clipped paper (at 255, or compressed below it) and tags whose misfit says the model does not explain
//! them, and the edges' corners stand there.

use super::P2;
use crate::error::Result;
use crate::family::Family;
use crate::image::ImageView;
use nalgebra::{Matrix3, SMatrix, SVector};

/// A marker's known pattern: `side x side` cells row-major (`true` white, cells outside white), and
/// where the detected square lies in it: its top-left corner at cell `(offset, offset)`, its side
/// `quad_cells` cells.
#[derive(Clone, Debug)]
pub struct Pattern {
    /// Cells per side of `white`.
    pub side: usize,
    /// The cells, row-major, `true` white.
    pub white: Vec<bool>,
    /// Cell coordinate of the detected square's top-left corner (the same on both axes).
    pub offset: f64,
    /// Side of the detected square in cells.
    pub quad_cells: f64,
}

impl Pattern {
    /// Marker `id` of `fam`, upright: its printable pattern ([`Family::printable`]), the detected square
    /// at the family's quiet zone plus quad offset.
    pub fn of(fam: &Family, id: usize) -> Result<Pattern> {
        let (side, white) = fam.printable(id, 0)?;
        Ok(Pattern {
            side,
            white,
            offset: (fam.quiet_zone() + fam.quad_offset) as f64,
            quad_cells: fam.quad_cells as f64,
        })
    }

    /// Whether the cell at cell coordinates (cu, cv) is white (outside the pattern: white).
    fn white_at(&self, cu: f64, cv: f64) -> bool {
        let (r, c) = (floor(cv), floor(cu));
        let n = self.side as f64;
        if r < 0.0 || c < 0.0 || r >= n || c >= n {
            return true;
        }
        self.white[r as usize * self.side + c as usize]
    }

    /// Cell coordinates `[lo, hi]` of the region the fit reads: the non-white cells and half a cell of
    /// the white around them.
    fn region(&self) -> Option<(f64, f64)> {
        let n = self.side;
        let (mut lo, mut hi) = (usize::MAX, 0);
        for r in 0..n {
            for c in 0..n {
                if !self.white[r * n + c] {
                    lo = lo.min(r).min(c);
                    hi = hi.max(r + 1).max(c + 1);
                }
            }
        }
        (lo < hi).then_some((lo as f64 - 0.5, hi as f64 + 0.5))
    }
}

/// The fitted corners and what the fit says about them.
#[derive(Clone, Copy, Debug)]
pub struct PatternFit {
    /// The corners, in the order given.
    pub corners: [P2; 4],
    /// Per-corner standard deviation of each coordinate (px), from the fit's covariance.
    pub sigma: [f64; 4],
    /// The fitted blur (px, the Gaussian's standard deviation before the pixel's area).
    pub blur: f64,
    /// How far the model is from explaining the tag: the RMS residual where the fitted pattern changes
    /// (between 0.1 and 0.9 of its range) over the RMS residual where it is flat (the noise; at least
    /// 0.5 gray level). About 1 where the model holds; a streak or a tone curve the model lacks leaves
    /// its misfit at the edges.
    pub misfit: f64,
}

const NP: usize = 9;
/// Levenberg–Marquardt steps, and trials of each (the damping ×10 after a failed one).
const ITERS: usize = 5;
const TRIALS: usize = 3;
/// Convergence: a step that moves no corner coordinate by more than this (px) is the last. A quarter of
/// `refine_pattern_min_sigma`, the smallest corner σ the fit runs on; the steps shrink quadratically
/// (0.39, 0.066, 0.002 px on the unit test's tags), so a tighter one buys a pass and nothing else.
const TOL: f64 = 5e-3;
/// The misfit after the first step, as a multiple of the limit, past which the fit stops (see
/// [`pattern_fit`]). Measured on 402 fits (tag36h11 `standard`, `hard`, `hard_tilted`, course `hard`,
/// `hard_tilted`): 70 ended declined, 29 of them over 1.2x the limit after the first step (16 over
/// 1.33x, 3 over 1.67x); of the 332 accepted, 2 were over 1.2x there (the largest 1.62x). At 1.2 (2
/// before) those 29 stop a step or three earlier, the two accepted ones keep their edges' corners, the
/// `hard` sets' corner medians are unchanged, and a tag36h11 `standard` frame takes 3.4% fewer
/// instructions (the markers in its background photos are most of its declined fits).
const EARLY_MISFIT: f64 = 1.2;
type Jac = SVector<f64, NP>;

/// One pixel of the fit: position, normalised position for the lighting planes, value.
#[derive(Clone, Copy)]
struct Px {
    x: f64,
    y: f64,
    xs: f64,
    ys: f64,
    v: f64,
}

impl Px {
    /// Whether the pixel reads at a clip of the 8-bit range (255 or 0): censored.
    fn clipped(&self) -> bool {
        self.v >= 255.0 || self.v <= 0.0
    }
}

/// Φ(z) and φ(z), linearly interpolated in a table of the border model's values on |z| ≤ 6 (step
/// 1/128: error below 10⁻⁵, a 25 kB table that stays in the L1 cache; the fit evaluates some 10 of
/// them per pixel and pass, and `exp` was most of its time).
#[inline]
fn cdf_pdf(z: f64) -> (f64, f64) {
    const STEPS: f64 = 128.0;
    const ZMAX: f64 = 6.0;
    static TABLE: std::sync::OnceLock<Vec<(f64, f64)>> = std::sync::OnceLock::new();
    let table = TABLE.get_or_init(|| {
        let n = (2.0 * ZMAX * STEPS) as usize;
        (0..=n + 1).map(|i| super::border_model::normal_cdf_pdf(i as f64 / STEPS - ZMAX)).collect()
    });
    if z <= -ZMAX {
        return (0.0, 0.0);
    }
    if z >= ZMAX {
        return (1.0, 0.0);
    }
    let x = (z + ZMAX) * STEPS;
    let i = x as i32 as usize; // (0 <= x < 2 ZMAX STEPS: through i32, the cheaper conversion)
    let f = x - i as f64;
    let (a, b) = (table[i], table[i + 1]);
    (a.0 + f * (b.0 - a.0), a.1 + f * (b.1 - a.1))
}

/// `x.floor()` without the call into libm that the baseline x86-64 target makes of it (the fit takes
/// some 10 per pixel and pass). Exact on the range the fit uses (cell coordinates, |x| < 2³¹; through
/// i32, the cheaper saturating conversion); NaN gives 0.
#[inline]
fn floor(x: f64) -> f64 {
    let t = x as i32 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// Pixel (x, y) under `hinv` (image → unit square): its unit-square point (u, v), the local scale of
/// `hinv` along each of the tag's axes in cells per pixel (`q` cells across the square), and `1 / w`, the
/// reciprocal of the pixel's homogeneous coordinate.
#[inline]
fn tag_point(hinv: &Matrix3<f64>, x: f64, y: f64, q: f64) -> (f64, f64, f64, f64, f64) {
    let h = hinv;
    let iw = 1.0 / (h[(2, 0)] * x + h[(2, 1)] * y + h[(2, 2)]);
    let u = (h[(0, 0)] * x + h[(0, 1)] * y + h[(0, 2)]) * iw;
    let v = (h[(1, 0)] * x + h[(1, 1)] * y + h[(1, 2)]) * iw;
    let gu = (((h[(0, 0)] - u * h[(2, 0)]).powi(2) + (h[(0, 1)] - u * h[(2, 1)]).powi(2)).sqrt() * iw).abs() * q;
    let gv = (((h[(1, 0)] - v * h[(2, 0)]).powi(2) + (h[(1, 1)] - v * h[(2, 1)]).powi(2)).sqrt() * iw).abs() * q;
    (u, v, gu, gv, iw)
}

/// `H⁻¹` of the unit square → image homography of `c`.
fn inverse(c: &[P2; 4]) -> Option<Matrix3<f64>> {
    crate::homography::square_to_quad(c)?.try_inverse()
}

/// The pattern's value and derivatives at cell coordinates (cu, cv) with blur (su, sv) in cells:
/// [T, dT/dcu, dT/dcv, dT/dsu, dT/dsv].
fn pattern_at(p: &Pattern, cu: f64, cv: f64, su: f64, sv: f64) -> [f64; 5] {
    const W: usize = 12;
    let n = p.side as isize;
    let span = |c: f64, s: f64| {
        let a = (floor(c - 4.0 * s) as isize).max(0);
        let b = (floor(c + 4.0 * s) as isize).min(n - 1);
        let b = b.min(a + W as isize - 1);
        (a, b)
    };
    let (c0, c1) = span(cu, su);
    let (r0, r1) = span(cv, sv);
    if c0 > c1 || r0 > r1 {
        return [1.0, 0.0, 0.0, 0.0, 0.0];
    }
    // One axis: a cell's factor, its derivative by the coordinate and by the blur.
    // (One division per axis: a division per cell was the fit's bottleneck.)
    let factors = |c: f64, s: f64, a: isize, b: isize, f: &mut [[f64; 3]; W]| {
        let is = 1.0 / s;
        let mut z0 = (c - a as f64) * is;
        let (mut p0, mut d0) = cdf_pdf(z0);
        for k in a..=b {
            let z1 = (c - k as f64 - 1.0) * is;
            let (p1, d1) = cdf_pdf(z1);
            f[(k - a) as usize] = [p0 - p1, (d0 - d1) * is, -(z0 * d0 - z1 * d1) * is];
            p0 = p1;
            d0 = d1;
            z0 = z1;
        }
    };
    let mut fu = [[0.0; 3]; W];
    let mut fv = [[0.0; 3]; W];
    factors(cu, su, c0, c1, &mut fu);
    factors(cv, sv, r0, r1, &mut fv);
    let mut out = [1.0, 0.0, 0.0, 0.0, 0.0];
    for r in r0..=r1 {
        let row = &p.white[r as usize * p.side..(r as usize + 1) * p.side];
        let (mut s, mut du, mut ds) = (0.0, 0.0, 0.0);
        for c in c0..=c1 {
            if !row[c as usize] {
                let f = fu[(c - c0) as usize];
                s += f[0];
                du += f[1];
                ds += f[2];
            }
        }
        let g = fv[(r - r0) as usize];
        out[0] -= g[0] * s;
        out[1] -= g[0] * du;
        out[2] -= g[1] * s;
        out[3] -= g[0] * ds;
        out[4] -= g[2] * s;
    }
    out
}

/// The pattern's value at every pixel and (with `derivs`) its derivatives by the 8 corner coordinates and σ.
fn model(p: &Pattern, px: &[Px], c: &[P2; 4], sigma: f64, derivs: bool, t: &mut Vec<(f64, Jac)>) -> bool {
    let Some(hi) = inverse(c) else { return false };
    // d(H⁻¹)/d(corner coordinate k), by a forward difference (the rows of H⁻¹ by which u and v move,
    // times q: a pixel's derivatives are then two dot products each, with no division).
    const EPS: f64 = 1e-4;
    let mut dh = [[[0.0; 3]; 3]; 8];
    for (k, d) in dh.iter_mut().enumerate().filter(|_| derivs) {
        let mut ck = *c;
        ck[k / 2][k % 2] += EPS;
        let Some(m) = inverse(&ck) else { return false };
        for (i, row) in d.iter_mut().enumerate() {
            for (j, e) in row.iter_mut().enumerate() {
                *e = (m[(i, j)] - hi[(i, j)]) / EPS;
            }
        }
    }
    let se = (sigma * sigma + 1.0 / 12.0).sqrt();
    let dse = sigma / se;
    let q = p.quad_cells;
    t.clear();
    for s in px {
        let (u, v, gu, gv, iw) = tag_point(&hi, s.x, s.y, q);
        let (su, sv) = ((se * gu).max(1e-3), (se * gv).max(1e-3));
        let f = pattern_at(p, p.offset + u * q, p.offset + v * q, su, sv);
        let mut j = Jac::zeros();
        if !derivs {
            t.push((f[0], j));
            continue;
        }
        // u = (g0·p) / (g2·p): du = (dg0·p − u dg2·p) / (g2·p), likewise v.
        let (a, b) = (f[1] * q * iw, f[2] * q * iw);
        for (k, d) in dh.iter().enumerate() {
            let r = |i: usize| d[i][0] * s.x + d[i][1] * s.y + d[i][2];
            let r2 = r(2);
            j[k] = a * (r(0) - u * r2) + b * (r(1) - v * r2);
        }
        j[8] = (f[3] * gu + f[4] * gv) * dse;
        t.push((f[0], j));
    }
    true
}

/// Cost and residual derivatives of the fit at one set of parameters, the planes solved.
struct Eval {
    cost: f64,
    /// Per pixel: residual and its derivative by the non-linear parameters.
    r: Vec<(f64, Jac)>,
    /// The planes' weighted normal matrix `AᵀWA` (its basis: 1, x, y, T, T·x, T·y).
    ata: SMatrix<f64, 6, 6>,
}

/// The lighting planes' basis at pixel `s` with pattern value `tv`.
#[inline]
fn basis(s: &Px, tv: f64) -> SVector<f64, 6> {
    SVector::<f64, 6>::from([1.0, s.xs, s.ys, tv, tv * s.xs, tv * s.ys])
}

/// Solves the planes for pattern values `t` (censored pixels iterated) and returns the residuals,
/// weighted by `w` (Huber weights, 1 when `None`).
fn evaluate(px: &[Px], t: &[(f64, Jac)], w: Option<&[f64]>) -> Option<Eval> {
    let mut beta = SVector::<f64, 6>::zeros();
    let mut normal = SMatrix::<f64, 6, 6>::zeros();
    let censored = px.iter().any(Px::clipped);
    for pass in 0..if censored { 3 } else { 1 } {
        let mut ata = SMatrix::<f64, 6, 6>::zeros();
        let mut atb = SVector::<f64, 6>::zeros();
        for (i, (s, (tv, _))) in px.iter().zip(t).enumerate() {
            let a = basis(s, *tv);
            let pred = a.dot(&beta);
            // Censored: a clipped pixel pulls only while the model is short of its clip.
            let target = if s.v >= 255.0 {
                if pass == 0 {
                    continue;
                }
                s.v.max(pred)
            } else if s.v <= 0.0 {
                if pass == 0 {
                    continue;
                }
                s.v.min(pred)
            } else {
                s.v
            };
            let wi = w.map_or(1.0, |w| w[i]);
            for c in 0..6 {
                let wa = wi * a[c];
                atb[c] += wa * target;
                for r in 0..=c {
                    ata[(r, c)] += wa * a[r];
                }
            }
        }
        for c in 0..6 {
            ata[(c, c)] += 1e-9;
            for r in c + 1..6 {
                ata[(r, c)] = ata[(c, r)];
            }
        }
        beta = ata.cholesky()?.solve(&atb);
        normal = ata;
        // Every clipped pixel predicted at or beyond its clip: no clipped pixel pulls the planes any
        // more (after the first pass, the next pass's solution would be this one exactly), and the
        // passes stop. (Without clipped pixels there is no next pass, and nothing to check.)
        let short = |(s, (tv, _)): (&Px, &(f64, Jac))| {
            s.clipped() && {
                let pred = basis(s, *tv).dot(&beta);
                (s.v >= 255.0 && pred < 255.0) || (s.v <= 0.0 && pred > 0.0)
            }
        };
        if !censored || !px.iter().zip(t).any(short) {
            break;
        }
    }
    let mut cost = 0.0;
    let r = px
        .iter()
        .zip(t)
        .enumerate()
        .map(|(i, (s, (tv, jt)))| {
            let pred = basis(s, *tv).dot(&beta);
            let gain = beta[3] + beta[4] * s.xs + beta[5] * s.ys;
            let (ri, active) = if (s.v >= 255.0 && pred >= 255.0) || (s.v <= 0.0 && pred <= 0.0) {
                (0.0, false)
            } else {
                (pred - s.v, true)
            };
            cost += w.map_or(1.0, |w| w[i]) * ri * ri;
            (ri, if active { jt * gain } else { Jac::zeros() })
        })
        .collect();
    Some(Eval { cost, r, ata: normal })
}

/// The misfit (see [`PatternFit::misfit`]) of pattern values `t` with residuals `r`: the RMS residual
/// where the pattern changes over the RMS residual where it is flat (the noise), clipped pixels aside.
fn misfit_of(px: &[Px], t: &[(f64, Jac)], r: &[(f64, Jac)]) -> f64 {
    let (mut se, mut ne, mut sf, mut nf) = (0.0, 0usize, 0.0, 0usize);
    for ((s, (tv, _)), (r, _)) in px.iter().zip(t).zip(r) {
        if s.clipped() {
            continue;
        }
        if *tv > 0.1 && *tv < 0.9 {
            se += r * r;
            ne += 1;
        } else if *tv < 0.02 || *tv > 0.98 {
            sf += r * r;
            nf += 1;
        }
    }
    let noise = (sf / nf.max(1) as f64).sqrt().max(0.5);
    if ne > 0 {
        (se / ne as f64).sqrt() / noise
    } else {
        f64::INFINITY
    }
}

/// The interquartile range of the values in `hist` (gray levels).
fn iqr(hist: &[usize; 256]) -> f64 {
    let n: usize = hist.iter().sum();
    let quantile = |q: f64| {
        let k = (q * n as f64) as usize;
        let mut acc = 0;
        (0..256).find(|&i| {
            acc += hist[i];
            acc > k
        })
    };
    match (quantile(0.25), quantile(0.75)) {
        (Some(a), Some(b)) => (b - a) as f64,
        _ => 0.0,
    }
}

/// Whether the tone response is compressed at the paper: the white side's values (`white`: the pixels the
/// start puts above 0.9) spread over less than `COMPRESSED` of the range the black side's (below 0.1)
/// do. Both sides hold the same share of each edge's ramp and the same noise (more on paper, in a
/// camera: photon noise), so unclipped their spreads are alike; a clip squeezes the paper's. Ratio of the
/// interquartile ranges, measured: course `hard` p5 0.50, median 1.5; `hard_tilted` p5 0.82; tag36h11
/// `hard` p1 0.53; `Tag0.mp4`'s BGR frames at most 0.14 (median 0.03). The clip need not be at 255 there:
/// the clipped white of a colour video converted to gray reads 250–255, under 10% of it at 255, and the
/// fit, run, moved corners by 1–3 px in 99 frames and flipped 15 of its poses.
fn compressed(white: &[usize; 256], black: &[usize; 256]) -> bool {
    const COMPRESSED: f64 = 0.25;
    let (w, b) = (iqr(white), iqr(black));
    b > 0.0 && w < COMPRESSED * b
}

/// Huber weights at 2.5 robust standard deviations of the residuals (MAD), and that deviation.
fn huber(r: &[(f64, Jac)]) -> (Vec<f64>, f64) {
    let mut a: Vec<f64> = r.iter().map(|(x, _)| x.abs()).collect();
    let mid = a.len() / 2;
    let med = *a.select_nth_unstable_by(mid, f64::total_cmp).1;
    let s = (1.4826 * med).max(0.5);
    (r.iter().map(|(x, _)| if x.abs() <= 2.5 * s { 1.0 } else { 2.5 * s / x.abs() }).collect(), s)
}

/// The corners of a marker whose pattern is known, fitted under the pattern's forward model (module doc)
/// from `corners` (TL, TR, BR, BL of the upright marker, as `pattern` is upright), reading at most
/// `max_pixels` pixels near the pattern's edges (a pseudo-random subsample of larger tags) and a sparse
/// subsample of the flat ones. `None` when there is too little to fit, the
/// fit fails, it moved a corner by more than half a cell (it did not converge on this tag), or more
/// than the fraction `max_clipped` of its white side reads 255 (or of its black side 0), or its paper's
/// values are squeezed by a clip below 255 ([`compressed`]), or its misfit is above `max_misfit`.
pub fn pattern_fit(
    img: &ImageView,
    corners: &[P2; 4],
    pattern: &Pattern,
    max_pixels: usize,
    max_clipped: f64,
    max_misfit: f64,
) -> Option<PatternFit> {
    let (lo, hi) = pattern.region()?;
    let h = crate::homography::square_to_quad(corners)?;
    let hinv = h.try_inverse()?;
    let q = pattern.quad_cells;
    let to_unit = |c: f64| (c - pattern.offset) / q;
    let (ulo, uhi) = (to_unit(lo), to_unit(hi));
    let mut xs = [0.0f64; 4];
    let mut ys = [0.0f64; 4];
    for (k, (u, v)) in [(ulo, ulo), (uhi, ulo), (uhi, uhi), (ulo, uhi)].into_iter().enumerate() {
        let p = crate::homography::apply(&h, [u, v])?;
        xs[k] = p[0];
        ys[k] = p[1];
    }
    let fmin = |a: &[f64; 4]| a.iter().copied().fold(f64::INFINITY, f64::min);
    let fmax = |a: &[f64; 4]| a.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    let x0 = fmin(&xs).floor().max(0.0) as usize;
    let y0 = fmin(&ys).floor().max(0.0) as usize;
    let x1 = (fmax(&xs).ceil().max(0.0) as usize).min(img.width.checked_sub(1)?);
    let y1 = (fmax(&ys).ceil().max(0.0) as usize).min(img.height.checked_sub(1)?);
    if x1 <= x0 || y1 <= y0 {
        return None;
    }
    let (cx, cy) = (0.5 * (x0 + x1) as f64, 0.5 * (y0 + y1) as f64);
    let scale = 0.5 * ((x1 - x0).max(y1 - y0) as f64).max(1.0);
    // Edge pixels: a colour change of the sharp pattern within `BAND` px along either of the tag's axes.
    // The rest (flat) only pin the ink and paper planes: every `FLAT`-th of them is read.
    const BAND: f64 = 3.0;
    const FLAT: u32 = 8;
    let mut edge = Vec::new();
    let mut flat = Vec::new();
    let mut count = 0u32;
    // A large tag: every `pre`-th pixel of each row (each row's start shifted) is a candidate, so the
    // scan stays near 8 candidates per pixel of the budget.
    let area = ((x1 - x0 + 1) * (y1 - y0 + 1)) as f64;
    // (The stride is along rows only, so it is the area's ratio itself, not its square root.)
    let pre = ((area / (8 * max_pixels.max(64)) as f64).floor() as usize).max(1);
    for y in y0..=y1 {
        let row = img.row(y);
        let start = x0 + (y.wrapping_mul(7919) >> 3) % pre;
        for x in (start..=x1).step_by(pre) {
            let (xf, yf) = (x as f64, y as f64);
            let (u, v, gu, gv, _) = tag_point(&hinv, xf, yf, q);
            // (A point off the region, or not finite, is not read.)
            if !(u >= ulo && u <= uhi && v >= ulo && v <= uhi) {
                continue;
            }
            let value = row[x * img.channels];
            let (cu, cv) = (pattern.offset + u * q, pattern.offset + v * q);
            let (bu, bv) = (BAND * gu, BAND * gv);
            // (The band inside one cell: no colour change in it, and no lookups.)
            let one_cell = floor(cu - bu) == floor(cu + bu) && floor(cv - bv) == floor(cv + bv);
            let is_edge = !one_cell && {
                let here = pattern.white_at(cu, cv);
                let near = [(-bu, 0.0), (bu, 0.0), (0.0, -bv), (0.0, bv), (-bu, -bv), (bu, -bv), (-bu, bv), (bu, bv)];
                near.iter().any(|&(du, dv)| pattern.white_at(cu + du, cv + dv) != here)
            };
            let s = Px { x: xf, y: yf, xs: (xf - cx) / scale, ys: (yf - cy) / scale, v: value as f64 };
            if is_edge {
                edge.push(s);
            } else {
                count += 1;
                if count.is_multiple_of(FLAT) {
                    flat.push(s);
                }
            }
        }
    }
    // Over the budget: a deterministic pseudo-random subsample of the edge pixels (a regular one aliases
    // with the edges' phase).
    let budget = max_pixels.max(64);
    if edge.len() > budget {
        let keep = budget as f64 / edge.len() as f64;
        let mut state = 0x9E37_79B9_7F4A_7C15u64;
        edge.retain(|_| {
            state = state.wrapping_mul(6_364_136_223_846_793_005).wrapping_add(1_442_695_040_888_963_407);
            ((state >> 11) as f64 / (1u64 << 53) as f64) < keep
        });
        let fk = (budget / 4).max(16);
        if flat.len() > fk {
            let stride = flat.len().div_ceil(fk);
            flat = flat.into_iter().step_by(stride).collect();
        }
    }
    let mut px = edge;
    px.extend(flat);
    if px.len() < 4 * NP {
        return None;
    }
    let mut c = *corners;
    let mut t = Vec::with_capacity(px.len());
    // The blur's start: the better of two on the corners as given, judged on every 4th pixel.
    let sub: Vec<Px> = px.iter().step_by(4).copied().collect();
    let mut sigma = f64::NAN;
    let mut best = f64::INFINITY;
    for s in [0.5, 1.2] {
        if model(pattern, &sub, &c, s, false, &mut t) {
            if let Some(e) = evaluate(&sub, &t, None) {
                if e.cost < best {
                    best = e.cost;
                    sigma = s;
                }
            }
        }
    }
    // The linearisation at the start; after an accepted step, the trial's own (a trial is evaluated
    // with its derivatives, so accepting it costs no second pass over the pixels).
    if !best.is_finite() || !model(pattern, &px, &c, sigma, true, &mut t) {
        return None;
    }
    // Clipped paper (or crushed ink): the model's censored pixels make it identifiable in principle,
    // but on renders of hand-held footage (over-exposed paper, streaks, H.264) it moved the corners
    // away from the truth (docs/detect.md, "The pattern fit"); there the edges' own model stands. The
    // tests: the share of the pixels the start's pattern puts on the white side (above 0.9) that read
    // 255, and of those on the black side (below 0.1) that read 0; and a clip below 255, the paper's
    // values squeezed ([`compressed`]). (On the sharp cells instead, the blurred pixels beside the edges
    // dilute it: 25 of the hand-held clip's 600 tags got worse.)
    let mut hist = [[0usize; 256]; 2];
    for (s, (tv, _)) in px.iter().zip(&t) {
        if *tv > 0.9 {
            hist[0][s.v as usize] += 1;
        } else if *tv < 0.1 {
            hist[1][s.v as usize] += 1;
        }
    }
    let share = |h: &[usize; 256], range: std::ops::RangeInclusive<usize>| {
        h[range].iter().sum::<usize>() as f64 / h.iter().sum::<usize>().max(1) as f64
    };
    if share(&hist[0], 255..=255) > max_clipped
        || share(&hist[1], 0..=0) > max_clipped
        || compressed(&hist[0], &hist[1])
    {
        return None;
    }
    let mut lambda = 1e-3;
    let mut trial = Vec::with_capacity(px.len());
    // Huber weights from the start's residuals, then from each accepted step's.
    let (mut w, mut s) = huber(&evaluate(&px, &t, None)?.r);
    let mut e = evaluate(&px, &t, Some(&w))?;
    let mut last: Option<(f64, SMatrix<f64, NP, NP>)> = None;
    for it in 0..ITERS {
        // After a step the corners are close to where they settle: a misfit still `EARLY_MISFIT` times
        // the limit will not come under it (sharp, low-noise tags, whose pixel-area blur the model only
        // approximates; markers in photos), and the rest of the fit is not paid for.
        if it >= 1 && misfit_of(&px, &t, &e.r) > EARLY_MISFIT * max_misfit {
            return None;
        }
        // The normal equations of the corners and the blur with the planes eliminated (variable
        // projection in Kaufman's form): JᵀWJ − (JᵀWA)(AᵀWA)⁻¹(AᵀWJ). Without the elimination a step
        // ignores that the planes re-fit after it (the blur trades against the contrast, an edge's
        // position against the lighting), and the fit converged only linearly, each step some 0.4 of
        // the one before.
        let mut jtj = SMatrix::<f64, NP, NP>::zeros();
        let mut jta = SMatrix::<f64, NP, 6>::zeros();
        let mut jtr = Jac::zeros();
        for (((ri, j), wi), (sp, (tv, _))) in e.r.iter().zip(&w).zip(px.iter().zip(&t)) {
            let a = basis(sp, *tv);
            for c in 0..NP {
                let wj = *wi * j[c];
                if wj == 0.0 {
                    continue;
                }
                jtr[c] += wj * *ri;
                for r in 0..=c {
                    jtj[(r, c)] += wj * j[r];
                }
                for k in 0..6 {
                    jta[(c, k)] += wj * a[k];
                }
            }
        }
        for c in 0..NP {
            for r in c + 1..NP {
                jtj[(r, c)] = jtj[(c, r)];
            }
        }
        let planes = e.ata.cholesky()?;
        jtj -= jta * planes.solve(&jta.transpose());
        last = Some((s, jtj));
        let mut moved = None;
        for _ in 0..TRIALS {
            let mut a = jtj;
            for k in 0..NP {
                a[(k, k)] += lambda * jtj[(k, k)].max(1e-9);
            }
            let Some(ch) = a.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let d = ch.solve(&(-jtr));
            // A step that moves no corner by more than `TOL`: converged, not worth a pass.
            if (0..8).all(|k| d[k].abs() <= TOL) {
                break;
            }
            let mut c2 = c;
            for k in 0..8 {
                c2[k / 2][k % 2] += d[k];
            }
            let s2 = (sigma + d[8]).abs();
            if model(pattern, &px, &c2, s2, true, &mut trial) {
                if let Some(e2) = evaluate(&px, &trial, Some(&w)) {
                    if e2.cost < e.cost {
                        c = c2;
                        sigma = s2;
                        std::mem::swap(&mut t, &mut trial);
                        // The new weights, and the cost under them of the trial's residuals (the
                        // planes as solved under the old weights: one pass fewer per step).
                        (w, s) = huber(&e2.r);
                        e = Eval { cost: e2.r.iter().zip(&w).map(|((r, _), wi)| wi * r * r).sum(), ..e2 };
                        lambda = (lambda * 0.3).max(1e-7);
                        moved = Some((0..8).map(|k| d[k].abs()).fold(0.0, f64::max));
                        break;
                    }
                }
            }
            lambda *= 10.0;
        }
        match moved {
            Some(m) if m > TOL => {}
            _ => break,
        }
    }
    let (s, jtj) = last?;
    let cell = crate::track::quad_size(corners) / q;
    let far = (0..4).any(|i| (c[i][0] - corners[i][0]).hypot(c[i][1] - corners[i][1]) > 0.5 * cell);
    if far || !sigma.is_finite() || sigma > cell {
        return None;
    }
    let cov = jtj.try_inverse()? * (s * s);
    let sd = std::array::from_fn(|i| (0.5 * (cov[(2 * i, 2 * i)] + cov[(2 * i + 1, 2 * i + 1)])).max(0.0).sqrt());
    let misfit = misfit_of(&px, &t, &evaluate(&px, &t, None)?.r);
    if misfit > max_misfit {
        return None;
    }
    Some(PatternFit { corners: c, sigma: sd, blur: sigma, misfit })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::render::{self as filter, Canvas};

    /// Marker `id` of `family` rendered on white at `corners` (ink 30, paper `paper`, clipped at 255),
    /// blurred by `blur` px and with noise of `noise` gray levels.
    fn scene(family: &str, id: usize, corners: &[P2; 4], paper: f64, blur: f64, noise: f64) -> (Vec<u8>, Pattern) {
        let pattern = Pattern::of(crate::family::lookup(family).unwrap(), id).unwrap();
        let hinv = crate::homography::square_to_quad(corners).unwrap().try_inverse().unwrap();
        let (w, h) = (64, 64);
        let p = pattern.clone();
        let mut d = crate::testutil::supersample(w, h, 8, |x, y| {
            let [u, v] = crate::homography::apply(&hinv, [x, y]).unwrap();
            if !p.white_at(p.offset + u * p.quad_cells, p.offset + v * p.quad_cells) {
                30.0
            } else {
                paper.min(255.0)
            }
        });
        let mut canvas = Canvas::new(&mut d, w, h, w, 1).unwrap();
        filter::gaussian_blur(&mut canvas, blur).unwrap();
        filter::add_noise(&mut canvas, noise, 7).unwrap();
        (d, pattern)
    }

    fn rms(a: &[P2; 4], b: &[P2; 4]) -> f64 {
        ((0..4).map(|i| (a[i][0] - b[i][0]).powi(2) + (a[i][1] - b[i][1]).powi(2)).sum::<f64>() / 4.0).sqrt()
    }

    #[test]
    fn fits_small_blurred_noisy_markers_to_a_few_hundredths() {
        // 24-28 px markers, a mild perspective, blur of 1 px and noise of 4 levels: the corners of a
        // 0.3 px perturbed start come back to within 0.06 px, with a misfit near 1 (1.08-1.25 here: the
        // model's Gaussian stands in for the render's pixel box convolved with its blur).
        let truth = [[18.3, 19.6], [44.1, 17.2], [46.4, 43.8], [16.9, 45.1]];
        for family in ["course", "tag36h11", "aruco_4x4_50"] {
            let (d, pattern) = scene(family, 3, &truth, 220.0, 1.0, 4.0);
            let img = ImageView::gray(&d, 64, 64).unwrap();
            let start = [[18.6, 19.4], [43.8, 17.5], [46.7, 43.6], [16.7, 44.8]];
            let f = pattern_fit(&img, &start, &pattern, 4000, 0.1, 1.5).expect("fitted");
            let e = rms(&f.corners, &truth);
            assert!(e < 0.06, "{family}: {e} px from the truth ({:?})", f.corners);
            assert!(f.misfit < 1.3, "{family}: misfit {}", f.misfit);
            assert!((f.blur - 1.0).abs() < 0.3, "{family}: blur {}", f.blur);
            assert!(f.sigma.iter().all(|s| *s > 0.0 && *s < 0.1), "{family}: sigma {:?}", f.sigma);
        }
    }

    #[test]
    fn declines_clipped_paper() {
        // Paper at 1.8x the clip: the white side reads 255 and the fit declines; the same scene unclipped
        // fits.
        let truth = [[10.3, 11.6], [52.1, 9.2], [54.4, 51.8], [8.9, 53.1]];
        for (paper, fits) in [(400.0, false), (220.0, true)] {
            let (d, pattern) = scene("course", 3, &truth, paper, 1.0, 4.0);
            let img = ImageView::gray(&d, 64, 64).unwrap();
            assert_eq!(pattern_fit(&img, &truth, &pattern, 4000, 0.1, 1.5).is_some(), fits, "paper {paper}");
        }
    }

    #[test]
    fn declines_paper_clipped_below_255() {
        // Paper exposed far over the clip, as in a colour video whose clipped white, converted to gray,
        // reads 252-253, not 255: a test at 255 passes it; that its values are squeezed to a level or two
        // while the ink's noise spreads over several is what says it is clipped. The same scene with the
        // paper under the clip (220) fits.
        let truth = [[10.3, 11.6], [52.1, 9.2], [54.4, 51.8], [8.9, 53.1]];
        for (paper, fits) in [(255.0, false), (220.0, true)] {
            let (mut d, pattern) = scene("course", 3, &truth, paper, 1.0, 4.0);
            for (i, v) in d.iter_mut().enumerate().filter(|(_, v)| **v >= 236) {
                *v = 253 - (i * 7919 % 10 == 0) as u8;
            }
            assert!(d.iter().all(|v| *v < 255));
            let img = ImageView::gray(&d, 64, 64).unwrap();
            assert_eq!(pattern_fit(&img, &truth, &pattern, 4000, 0.1, 1.5).is_some(), fits, "paper {paper}");
        }
    }
}
