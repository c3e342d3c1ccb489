//! Frame-to-frame tracking of tags: jitter filtering, bridging detection drop-outs, and a stable choice
//! between the two poses of the planar ambiguity.
//!
//! * [`OneEuro`] — the One-Euro filter (Casiez, Roussel, Vogel, CHI 2012): a first-order low-pass whose
//!   cutoff rises with the signal's speed, so a still tag is smoothed hard and a moving one barely lags.
//!   Time-stamped (variable frame intervals are fine). Coordinates can be grouped into points that share
//!   one cutoff (from the point's speed, not per axis), and all points can share one cutoff (a quad then
//!   moves as a whole and is not distorted by unequal smoothing of its corners).
//! * [`align`] — the bridging aligner: the previous frame's appearance of the tag (the tag square plus a
//!   margin of the paper around it, resampled to a canonical square) is aligned to the new frame by
//!   inverse-compositional Lucas–Kanade on an 8-dof homography, coarse to fine over a pyramid built on the
//!   region of interest only, with zero-mean/unit-variance intensity normalisation (robust to exposure
//!   changes). It returns the new corners and the normalised cross-correlation of the aligned patches as a
//!   quality score, so that a poor alignment can be rejected.
//! * [`Tracker`] — one [`TagTrack`] per tag ID: state machine *detected → bridged (≤ N frames) → lost*,
//!   constant-velocity prediction of the corners (used to search near the previous position and to
//!   initialise the aligner), corner smoothing, and [`TagTrack::choose_pose`]: among the pose solutions
//!   whose reprojection errors are plausible, the one whose rotation is closest to the previous frame's.

use crate::error::{invalid, Result};
use crate::homography::{apply, quad_of, square_to_quad};
use crate::image::ImageView;
use crate::pose::rotation_angle;
use nalgebra::{Matrix3, SMatrix, SVector};
use std::collections::BTreeMap;

/// Four image points (x, y): TL, TR, BR, BL.
pub type Quad = [[f64; 2]; 4];

// ------------------------------------------------------------------------------------------------
// One-Euro filter
// ------------------------------------------------------------------------------------------------

/// Parameters of the One-Euro filter. Units: the signal's (pixels for corners) and seconds.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct OneEuroParams {
    /// Cutoff frequency (Hz) at zero speed: lower = less jitter, more lag when slow.
    pub min_cutoff: f64,
    /// Speed coefficient (Hz per unit/s): higher = less lag when fast.
    pub beta: f64,
    /// Cutoff (Hz) of the low-pass on the derivative.
    pub d_cutoff: f64,
}

impl Default for OneEuroParams {
    fn default() -> Self {
        // Tuned on synthetic hand-held clips with exact truth and on Tag0.mp4: the detector is accurate to a
        // few hundredths of a pixel, so a slow filter only adds lag (1.5 Hz / 0.5 gave 0.31 px median corner
        // error on a moving camera against 0.008 px raw); 3 Hz / 2 gives 0.08 px and still cuts jitter.
        Self { min_cutoff: 3.0, beta: 2.0, d_cutoff: 2.0 }
    }
}

impl OneEuroParams {
    /// Checks every parameter (positive cutoffs, beta >= 0).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_cutoff > 0.0 && self.min_cutoff.is_finite()) {
            return invalid(format!("min_cutoff must be a positive number of Hz, got {}", self.min_cutoff));
        }
        if !(self.beta >= 0.0 && self.beta.is_finite()) {
            return invalid(format!("beta must be >= 0, got {}", self.beta));
        }
        if !(self.d_cutoff > 0.0 && self.d_cutoff.is_finite()) {
            return invalid(format!("d_cutoff must be a positive number of Hz, got {}", self.d_cutoff));
        }
        Ok(())
    }
}

#[inline]
fn smoothing_alpha(cutoff: f64, dt: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

/// A One-Euro filter over a vector of `dim` coordinates, grouped into points of `group` coordinates.
#[derive(Clone, Debug)]
pub struct OneEuro {
    /// The filter's parameters.
    pub params: OneEuroParams,
    dim: usize,
    group: usize,
    link: bool,
    x: Vec<f64>,
    dx: Vec<f64>,
    t: Option<f64>,
    /// Samples taken since the last reset.
    n: usize,
}

impl OneEuro {
    /// `group` coordinates form a point whose speed (2-norm of its derivative) sets its cutoff;
    /// `link` = all points share one cutoff from their mean speed. `group` = 1, `link` = false is the
    /// classic per-coordinate filter.
    pub fn new(params: OneEuroParams, dim: usize, group: usize, link: bool) -> Result<Self> {
        params.validate()?;
        if dim == 0 || group == 0 || !dim.is_multiple_of(group) {
            return invalid(format!("filter dimension {dim} must be a positive multiple of the group size {group}"));
        }
        Ok(Self { params, dim, group, link, x: vec![0.0; dim], dx: vec![0.0; dim], t: None, n: 0 })
    }

    /// Number of filtered values.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Forgets the past: the next sample passes through unchanged.
    pub fn reset(&mut self) {
        self.t = None;
        self.n = 0;
        self.dx.iter_mut().for_each(|v| *v = 0.0);
    }

    /// Time of the last sample, if any.
    pub fn last_time(&self) -> Option<f64> {
        self.t
    }

    /// The current filtered value (zeros before the first sample).
    pub fn value(&self) -> &[f64] {
        &self.x
    }

    /// Filters sample `x` taken at time `t` (seconds, non-decreasing). A sample at the same time as the
    /// previous one returns the previous output.
    pub fn filter(&mut self, t: f64, x: &[f64]) -> Result<Vec<f64>> {
        if x.len() != self.dim {
            return invalid(format!("filter expects {} values, got {}", self.dim, x.len()));
        }
        if !t.is_finite() || x.iter().any(|v| !v.is_finite()) {
            return invalid("filter input and time must be finite");
        }
        let Some(t0) = self.t else {
            self.x.copy_from_slice(x);
            self.dx.iter_mut().for_each(|v| *v = 0.0);
            self.t = Some(t);
            self.n = 1;
            return Ok(self.x.clone());
        };
        let dt = t - t0;
        if dt < 0.0 {
            return invalid(format!("filter time went backwards: {t} after {t0}"));
        }
        if dt == 0.0 {
            return Ok(self.x.clone());
        }
        // The second sample seeds the derivative with its raw value (from zero it would ramp up over
        // ~1/d_cutoff seconds, and a track that starts on a moving tag would lag meanwhile).
        let ad = if self.n == 1 { 1.0 } else { smoothing_alpha(self.params.d_cutoff, dt) };
        for i in 0..self.dim {
            let raw = (x[i] - self.x[i]) / dt;
            self.dx[i] += ad * (raw - self.dx[i]);
        }
        self.n += 1;
        let ng = self.dim / self.group;
        let speeds: Vec<f64> = (0..ng)
            .map(|g| self.dx[g * self.group..(g + 1) * self.group].iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect();
        let mean_speed = speeds.iter().sum::<f64>() / ng as f64;
        for g in 0..ng {
            let speed = if self.link { mean_speed } else { speeds[g] };
            let a = smoothing_alpha(self.params.min_cutoff + self.params.beta * speed, dt);
            for i in g * self.group..(g + 1) * self.group {
                self.x[i] += a * (x[i] - self.x[i]);
            }
        }
        self.t = Some(t);
        Ok(self.x.clone())
    }
}

// ------------------------------------------------------------------------------------------------
// Small geometry helpers (private: the tracker must not depend on the detector's internals)
// ------------------------------------------------------------------------------------------------

fn quad_ok(q: &Quad) -> bool {
    q.iter().all(|p| p[0].is_finite() && p[1].is_finite())
}

/// Mean side length of a quad.
pub fn quad_size(q: &Quad) -> f64 {
    (0..4)
        .map(|i| {
            let (a, b) = (q[i], q[(i + 1) % 4]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .sum::<f64>()
        / 4.0
}

/// Is the quad convex with a consistent winding (the image of a square seen from the front)?
fn quad_convex(q: &Quad) -> bool {
    let mut sign = 0.0;
    for i in 0..4 {
        let (a, b, c) = (q[i], q[(i + 1) % 4], q[(i + 2) % 4]);
        let cr = (b[0] - a[0]) * (c[1] - b[1]) - (b[1] - a[1]) * (c[0] - b[0]);
        if cr == 0.0 || (sign != 0.0 && cr.signum() != sign) {
            return false;
        }
        sign = cr.signum();
    }
    true
}

// ------------------------------------------------------------------------------------------------
// Bridging aligner
// ------------------------------------------------------------------------------------------------

/// Parameters of [`align`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct AlignParams {
    /// Margin around the tag square included in the template, as a fraction of the tag side
    /// (the white paper around the black border carries the strongest edges).
    pub margin: f64,
    /// Samples per side of the canonical template at full resolution (at most).
    pub template_size: usize,
    /// Pyramid levels; 0 = automatic (coarsest level keeps the template at least ~24 px).
    pub levels: usize,
    /// Iterations per level (at most).
    pub max_iters: usize,
    /// Convergence: stop a level when no template corner moves more than this (level pixels).
    pub eps: f64,
}

impl Default for AlignParams {
    fn default() -> Self {
        Self { margin: 0.25, template_size: 192, levels: 0, max_iters: 40, eps: 0.01 }
    }
}

/// Result of [`align`].
#[derive(Clone, Debug)]
pub struct Alignment {
    /// The tag's corners in the new frame (TL, TR, BR, BL).
    pub corners: Quad,
    /// Unit tag square → new image.
    pub homography: Matrix3<f64>,
    /// Normalised cross-correlation of the template and the aligned new patch, in [-1, 1].
    pub score: f64,
    /// Fraction of template samples that landed inside the new frame.
    pub coverage: f64,
    /// Total Gauss–Newton iterations over all levels.
    pub iterations: usize,
    /// Whether the finest level converged (rather than hitting `max_iters`).
    pub converged: bool,
}

/// A pyramid level over a region of interest: float gray pixels, its level-0 origin and its level.
struct Level {
    data: Vec<f32>,
    w: usize,
    h: usize,
    /// Full-res point → level pixel: i = (X - x0 + 0.5) * s - 0.5, s = 2^-level.
    x0: f64,
    y0: f64,
    s: f64,
}

impl Level {
    /// The affine map from full-resolution image coordinates to this level's pixel coordinates.
    fn full_to_level(&self) -> Matrix3<f64> {
        let s = self.s;
        Matrix3::new(s, 0.0, (0.5 - self.x0) * s - 0.5, 0.0, s, (0.5 - self.y0) * s - 0.5, 0.0, 0.0, 1.0)
    }

    #[inline]
    fn sample(&self, x: f64, y: f64) -> Option<f32> {
        if !(x >= 0.0 && y >= 0.0) {
            return None;
        }
        let xi = x as usize;
        let yi = y as usize;
        if xi + 1 >= self.w || yi + 1 >= self.h {
            return None;
        }
        let fx = (x - xi as f64) as f32;
        let fy = (y - yi as f64) as f32;
        let i = yi * self.w + xi;
        let a = self.data[i];
        let b = self.data[i + 1];
        let c = self.data[i + self.w];
        let d = self.data[i + self.w + 1];
        Some((a + (b - a) * fx) + ((c + (d - c) * fx) - (a + (b - a) * fx)) * fy)
    }
}

/// Gray pyramid of the region [x0, x1) x [y0, y1) of `img` (clamped to the image).
fn roi_pyramid(img: &ImageView, bbox: [f64; 4], levels: usize) -> Option<Vec<Level>> {
    let x0 = bbox[0].floor().max(0.0) as usize;
    let y0 = bbox[1].floor().max(0.0) as usize;
    let x1 = (bbox[2].ceil().max(0.0) as usize + 1).min(img.width);
    let y1 = (bbox[3].ceil().max(0.0) as usize + 1).min(img.height);
    if x1 < x0 + 4 || y1 < y0 + 4 {
        return None;
    }
    let (w, h) = (x1 - x0, y1 - y0);
    let mut data = vec![0f32; w * h];
    let c = img.channels;
    for y in 0..h {
        let row = img.row(y0 + y);
        let dst = &mut data[y * w..(y + 1) * w];
        if c < 3 {
            for (x, d) in dst.iter_mut().enumerate() {
                *d = row[(x0 + x) * c] as f32;
            }
        } else {
            for (x, d) in dst.iter_mut().enumerate() {
                let p = &row[(x0 + x) * c..];
                *d = 0.114 * p[0] as f32 + 0.587 * p[1] as f32 + 0.299 * p[2] as f32;
            }
        }
    }
    // A [1 2 1]/4 binomial blur (separable): bilinear interpolation of sharp (anti-aliased) edges is
    // phase-dependent, which biases the alignment towards the pixel grid; a slight prefilter removes it.
    let data = blur121(&data, w, h);
    let mut out = vec![Level { data, w, h, x0: x0 as f64, y0: y0 as f64, s: 1.0 }];
    for _ in 1..levels {
        let prev = out.last().unwrap();
        let (nw, nh) = (prev.w / 2, prev.h / 2);
        if nw < 4 || nh < 4 {
            break;
        }
        let mut d = vec![0f32; nw * nh];
        for y in 0..nh {
            let r0 = &prev.data[2 * y * prev.w..];
            let r1 = &prev.data[(2 * y + 1) * prev.w..];
            for x in 0..nw {
                d[y * nw + x] = 0.25 * (r0[2 * x] + r0[2 * x + 1] + r1[2 * x] + r1[2 * x + 1]);
            }
        }
        out.push(Level { data: d, w: nw, h: nh, x0: prev.x0, y0: prev.y0, s: prev.s * 0.5 });
    }
    Some(out)
}

fn blur121(src: &[f32], w: usize, h: usize) -> Vec<f32> {
    let mut tmp = vec![0f32; w * h];
    for y in 0..h {
        let r = &src[y * w..(y + 1) * w];
        let o = &mut tmp[y * w..(y + 1) * w];
        o[0] = 0.75 * r[0] + 0.25 * r[1.min(w - 1)];
        for x in 1..w - 1 {
            o[x] = 0.25 * (r[x - 1] + r[x + 1]) + 0.5 * r[x];
        }
        o[w - 1] = 0.75 * r[w - 1] + 0.25 * r[w.saturating_sub(2)];
    }
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let (ya, yb) = (y.saturating_sub(1), (y + 1).min(h - 1));
        for x in 0..w {
            out[y * w + x] = 0.25 * (tmp[ya * w + x] + tmp[yb * w + x]) + 0.5 * tmp[y * w + x];
        }
    }
    out
}

fn bbox_of(h: &Matrix3<f64>, lo: f64, hi: f64, pad: f64) -> Option<[f64; 4]> {
    let mut b = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    for (u, v) in [(lo, lo), (hi, lo), (hi, hi), (lo, hi)] {
        let p = apply(h, [u, v])?;
        b[0] = b[0].min(p[0]);
        b[1] = b[1].min(p[1]);
        b[2] = b[2].max(p[0]);
        b[3] = b[3].max(p[1]);
    }
    if b.iter().all(|v| v.is_finite()) {
        Some([b[0] - pad, b[1] - pad, b[2] + pad, b[3] + pad])
    } else {
        None
    }
}

/// Template of one level: normalised samples, their gradients and positions in canonical coordinates.
struct Template {
    c: Vec<[f64; 2]>,
    t: Vec<f64>,
    /// d(normalised T)/dc at each sample.
    g: Vec<[f64; 2]>,
}

/// Canonical coordinates c ∈ [-1, 1]² cover the tag square with its margin m: unit tag coordinate
/// u = 0.5 + c * (0.5 + m). Returns the matrix mapping c to u.
fn canon_to_unit(m: f64) -> Matrix3<f64> {
    let k = 0.5 + m;
    Matrix3::new(k, 0.0, 0.5, 0.0, k, 0.5, 0.0, 0.0, 1.0)
}

fn build_template(level: &Level, w_level: &Matrix3<f64>, n: usize) -> Option<Template> {
    // w_level: canonical → this level's pixels.
    let step = 2.0 / (n - 1) as f64;
    let mut vals = vec![f64::NAN; n * n];
    for j in 0..n {
        for i in 0..n {
            let (cx, cy) = (-1.0 + i as f64 * step, -1.0 + j as f64 * step);
            if let Some(p) = apply(w_level, [cx, cy]) {
                if let Some(v) = level.sample(p[0], p[1]) {
                    vals[j * n + i] = v as f64;
                }
            }
        }
    }
    let valid: Vec<f64> = vals.iter().copied().filter(|v| v.is_finite()).collect();
    if valid.len() < n * n / 2 {
        return None;
    }
    let mean = valid.iter().sum::<f64>() / valid.len() as f64;
    let var = valid.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / valid.len() as f64;
    if !(var > 1.0) {
        return None; // a flat patch cannot be aligned
    }
    let sd = var.sqrt();
    let mut tpl = Template { c: Vec::new(), t: Vec::new(), g: Vec::new() };
    for j in 1..n - 1 {
        for i in 1..n - 1 {
            let k = j * n + i;
            let (l, r, u, d) = (vals[k - 1], vals[k + 1], vals[k - n], vals[k + n]);
            if !(vals[k].is_finite() && l.is_finite() && r.is_finite() && u.is_finite() && d.is_finite()) {
                continue;
            }
            tpl.c.push([-1.0 + i as f64 * step, -1.0 + j as f64 * step]);
            tpl.t.push((vals[k] - mean) / sd);
            tpl.g.push([(r - l) / (2.0 * step * sd), (d - u) / (2.0 * step * sd)]);
        }
    }
    Some(tpl)
}

/// Samples the new level at the warped template positions; returns (normalised values, mask count,
/// mean, sd) with NaN where outside.
fn warp_samples(level: &Level, w_level: &Matrix3<f64>, tpl: &Template) -> (Vec<f64>, usize) {
    let mut out = vec![f64::NAN; tpl.c.len()];
    let mut n = 0usize;
    let (mut s, mut s2) = (0.0, 0.0);
    for (o, c) in out.iter_mut().zip(&tpl.c) {
        if let Some(p) = apply(w_level, [c[0], c[1]]) {
            if let Some(v) = level.sample(p[0], p[1]) {
                let v = v as f64;
                *o = v;
                n += 1;
                s += v;
                s2 += v * v;
            }
        }
    }
    if n > 1 {
        let mean = s / n as f64;
        let sd = (s2 / n as f64 - mean * mean).max(1e-6).sqrt();
        for o in out.iter_mut() {
            if o.is_finite() {
                *o = (*o - mean) / sd;
            }
        }
    }
    (out, n)
}

fn ncc(tpl: &Template, warped: &[f64]) -> (f64, usize) {
    // Both are already standardised over their own valid sets; recompute over the common set.
    let (mut n, mut st, mut sw, mut stt, mut sww, mut stw) = (0usize, 0.0, 0.0, 0.0, 0.0, 0.0);
    for (t, w) in tpl.t.iter().zip(warped) {
        if w.is_finite() {
            n += 1;
            st += t;
            sw += w;
            stt += t * t;
            sww += w * w;
            stw += t * w;
        }
    }
    if n < 2 {
        return (-1.0, n);
    }
    let nf = n as f64;
    let cov = stw / nf - st * sw / (nf * nf);
    let vt = stt / nf - st * st / (nf * nf);
    let vw = sww / nf - sw * sw / (nf * nf);
    if vt <= 0.0 || vw <= 0.0 {
        return (-1.0, n);
    }
    ((cov / (vt * vw).sqrt()).clamp(-1.0, 1.0), n)
}

/// Aligns the tag seen at `prev_corners` in `prev` to the frame `next`, starting from `init` (the
/// predicted corners in `next`; pass `prev_corners` when there is no prediction). Images: gray or
/// BGR(A) views; they may differ in size (`prev` can be a crop around the tag, its corners in the
/// crop's coordinates). See the module documentation for the method.
pub fn align(
    prev: &ImageView,
    prev_corners: &Quad,
    next: &ImageView,
    init: &Quad,
    p: &AlignParams,
) -> Result<Alignment> {
    if !(p.margin >= 0.0 && p.margin <= 2.0) {
        return invalid(format!("margin must be in [0, 2], got {}", p.margin));
    }
    if p.template_size < 16 || p.template_size > 1024 {
        return invalid(format!("template_size must be in 16..=1024, got {}", p.template_size));
    }
    if p.max_iters == 0 || !(p.eps > 0.0) {
        return invalid("max_iters must be >= 1 and eps > 0");
    }
    if !quad_ok(prev_corners) || !quad_ok(init) {
        return invalid("corners must be finite");
    }
    let bad = || crate::error::Error::Degenerate("degenerate tag quad (corners collinear or coincident)".into());
    let h_prev = square_to_quad(prev_corners).ok_or_else(bad)?;
    let h_init = square_to_quad(init).ok_or_else(bad)?;
    let cu = canon_to_unit(p.margin);
    let cu_inv = cu.try_inverse().unwrap();
    let lo = -p.margin;
    let hi = 1.0 + p.margin;

    // Pyramid depth: the patch (tag + margin) should span >= ~24 px at the coarsest level.
    let extent = quad_size(prev_corners).max(quad_size(init)) * (1.0 + 2.0 * p.margin);
    let levels = if p.levels > 0 {
        p.levels.min(6)
    } else {
        let mut l = 1;
        while l < 6 && extent / f64::powi(2.0, l as i32) >= 48.0 {
            l += 1;
        }
        l
    };
    let pad = 4.0 * f64::powi(2.0, levels as i32);
    let bb_prev = bbox_of(&h_prev, lo, hi, pad).ok_or_else(bad)?;
    // The search region in the new frame: the predicted patch grown by a quarter of its extent.
    let bb_next = bbox_of(&h_init, lo, hi, pad + 0.25 * extent).ok_or_else(bad)?;
    let too_small = || crate::error::Error::Degenerate("tag region lies outside the frame".into());
    let pyr_prev = roi_pyramid(prev, bb_prev, levels).ok_or_else(too_small)?;
    let pyr_next = roi_pyramid(next, bb_next, levels).ok_or_else(too_small)?;
    let levels = pyr_prev.len().min(pyr_next.len());
    // The finest level used: the one where the template samples the image about once per pixel (finer
    // levels would make the template skip pixels and alias on sharp edges).
    let mut finest = 0;
    while finest + 1 < levels && extent / f64::powi(2.0, finest as i32) > 1.25 * p.template_size as f64 {
        finest += 1;
    }

    // The warp being estimated: unit tag square → full-res new image.
    let mut h_cur = h_init;
    let mut iterations = 0;
    let mut converged = false;
    let mut final_tpl: Option<Template> = None;
    for l in (finest..levels).rev() {
        let (lp, ln) = (&pyr_prev[l], &pyr_next[l]);
        let n = ((extent * lp.s).round() as usize).clamp(16, p.template_size);
        let w_tpl = lp.full_to_level() * h_prev * cu;
        let Some(tpl) = build_template(lp, &w_tpl, n) else {
            if l == finest {
                return Err(crate::error::Error::Degenerate(
                    "the tag's previous appearance is flat or outside the frame; nothing to align".into(),
                ));
            }
            continue;
        };
        // Steepest-descent images: dT/dc · dW/dp at identity, p = 8 homography parameters.
        let sd: Vec<SVector<f64, 8>> = tpl
            .c
            .iter()
            .zip(&tpl.g)
            .map(|(c, g)| {
                let (x, y) = (c[0], c[1]);
                let (gx, gy) = (g[0], g[1]);
                SVector::<f64, 8>::from([
                    gx * x,
                    gx * y,
                    gx,
                    gy * x,
                    gy * y,
                    gy,
                    -(gx * x + gy * y) * x,
                    -(gx * x + gy * y) * y,
                ])
            })
            .collect();
        let to_level = ln.full_to_level();
        converged = false;
        for _ in 0..p.max_iters {
            iterations += 1;
            let w_new = to_level * h_cur * cu;
            let (warped, cnt) = warp_samples(ln, &w_new, &tpl);
            if cnt < tpl.c.len() / 3 || cnt < 16 {
                break;
            }
            let mut hess = SMatrix::<f64, 8, 8>::zeros();
            let mut b = SVector::<f64, 8>::zeros();
            for ((s, t), w) in sd.iter().zip(&tpl.t).zip(&warped) {
                if w.is_finite() {
                    hess.ger(1.0, s, s, 1.0);
                    b.axpy(w - t, s, 1.0);
                }
            }
            let Some(chol) = hess.cholesky() else { break };
            let dp = chol.solve(&b);
            if dp.iter().any(|v| !v.is_finite()) {
                break;
            }
            let m = Matrix3::new(1.0 + dp[0], dp[1], dp[2], dp[3], 1.0 + dp[4], dp[5], dp[6], dp[7], 1.0);
            let Some(m_inv) = m.try_inverse() else { break };
            let new_h = h_cur * cu * m_inv * cu_inv;
            // Largest corner displacement of the update, in this level's pixels.
            let mut shift: f64 = 0.0;
            for (u, v) in [(lo, lo), (hi, lo), (hi, hi), (lo, hi)] {
                match (apply(&(to_level * h_cur), [u, v]), apply(&(to_level * new_h), [u, v])) {
                    (Some(a), Some(bb)) => shift = shift.max(((a[0] - bb[0]).powi(2) + (a[1] - bb[1]).powi(2)).sqrt()),
                    _ => shift = f64::INFINITY,
                }
            }
            if !shift.is_finite() {
                break;
            }
            h_cur = new_h / new_h[(2, 2)];
            if shift < p.eps {
                converged = true;
                break;
            }
        }
        if l == finest {
            final_tpl = Some(tpl);
        }
    }
    let tpl = final_tpl.ok_or_else(too_small)?;
    let w_new = pyr_next[finest].full_to_level() * h_cur * cu;
    let (warped, cnt) = warp_samples(&pyr_next[finest], &w_new, &tpl);
    let (score, _) = ncc(&tpl, &warped);
    let corners = quad_of(&h_cur).filter(quad_ok).ok_or_else(bad)?;
    let score = if quad_convex(&corners) { score } else { -1.0 };
    Ok(Alignment {
        corners,
        homography: h_cur,
        score,
        coverage: cnt as f64 / tpl.c.len().max(1) as f64,
        iterations,
        converged,
    })
}

// ------------------------------------------------------------------------------------------------
// Tracker
// ------------------------------------------------------------------------------------------------

/// Where a track's current corners come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackState {
    /// Detected in the last frame.
    Detected,
    /// Not detected, carried over by the aligner (at most `max_bridge` frames in a row).
    Bridged,
    /// Neither: the track is dropped at the next [`Tracker::prune`].
    Lost,
}

impl TrackState {
    /// The state's name in records ("detected", "bridged", "lost").
    pub fn as_str(&self) -> &'static str {
        match self {
            TrackState::Detected => "detected",
            TrackState::Bridged => "bridged",
            TrackState::Lost => "lost",
        }
    }
}

/// Parameters of the [`Tracker`].
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct TrackParams {
    /// Corner smoothing (pixels, seconds). Applied to detected and bridged corners alike.
    pub filter: OneEuroParams,
    /// Smooth corners at all (false: the raw corners are passed through).
    pub smooth: bool,
    /// Consecutive frames a tag may be bridged by the aligner before it is lost.
    pub max_bridge: usize,
    /// Pose choice: a solution is plausible when its reprojection error is at most
    /// `max(ambiguity_ratio * best, best + ambiguity_px)`.
    pub ambiguity_ratio: f64,
    /// See `ambiguity_ratio`.
    pub ambiguity_px: f64,
    /// A detection farther than this many tag sides from the prediction restarts the track (the filter
    /// would otherwise drag the corners across the image).
    pub jump: f64,
}

impl Default for TrackParams {
    fn default() -> Self {
        Self {
            filter: OneEuroParams::default(),
            smooth: true,
            max_bridge: 10,
            ambiguity_ratio: 3.0,
            ambiguity_px: 1.0,
            jump: 0.5,
        }
    }
}

impl TrackParams {
    /// Checks every parameter.
    pub fn validate(&self) -> Result<()> {
        self.filter.validate()?;
        if !(self.ambiguity_ratio >= 1.0) || !(self.ambiguity_px >= 0.0) {
            return invalid("ambiguity_ratio must be >= 1 and ambiguity_px >= 0");
        }
        if !(self.jump > 0.0) {
            return invalid("jump must be > 0");
        }
        Ok(())
    }
}

/// The track of one tag ID.
#[derive(Clone, Debug)]
pub struct TagTrack {
    /// The tag's ID.
    pub id: u32,
    /// Where its current corners come from.
    pub state: TrackState,
    /// Last measured corners (detected or aligned), unsmoothed: the aligner's template comes from here.
    pub raw: Quad,
    /// Last output corners (smoothed).
    pub corners: Quad,
    /// Corner velocity (pixels per second), smoothed, for prediction.
    pub velocity: Quad,
    /// Time of the last measurement.
    pub time: f64,
    /// Consecutive bridged frames.
    pub bridged: usize,
    /// Rotation of the last chosen pose, if any.
    pub rotation: Option<Matrix3<f64>>,
    /// Frames since the track started (measurements).
    pub age: usize,
    /// Running evidence (EMA of log error ratios) that the unchosen pose branch is the right one.
    pub evidence: f64,
    /// Detections whose corner labels were turned back to the track's orientation.
    pub reoriented: usize,
    filter: OneEuro,
}

fn flat(q: &Quad) -> [f64; 8] {
    [q[0][0], q[0][1], q[1][0], q[1][1], q[2][0], q[2][1], q[3][0], q[3][1]]
}

fn unflat(v: &[f64]) -> Quad {
    [[v[0], v[1]], [v[2], v[3]], [v[4], v[5]], [v[6], v[7]]]
}

impl TagTrack {
    fn new(id: u32, t: f64, corners: &Quad, params: &TrackParams) -> Result<Self> {
        let mut filter = OneEuro::new(params.filter, 8, 2, true)?;
        filter.filter(t, &flat(corners))?;
        Ok(Self {
            id,
            state: TrackState::Detected,
            raw: *corners,
            corners: *corners,
            velocity: [[0.0; 2]; 4],
            time: t,
            bridged: 0,
            rotation: None,
            age: 1,
            evidence: 0.0,
            reoriented: 0,
            filter,
        })
    }

    /// Constant-velocity prediction of the raw corners at time `t`.
    pub fn predict(&self, t: f64) -> Quad {
        let dt = (t - self.time).clamp(0.0, 0.5);
        let mut q = self.raw;
        for (p, v) in q.iter_mut().zip(&self.velocity) {
            p[0] += v[0] * dt;
            p[1] += v[1] * dt;
        }
        q
    }

    fn measure(&mut self, t: f64, corners: &Quad, params: &TrackParams) -> Result<Quad> {
        if !quad_ok(corners) || !t.is_finite() {
            return invalid("track update: corners and time must be finite");
        }
        let dt = t - self.time;
        if dt < 0.0 {
            return invalid(format!("track update: time went backwards ({t} after {})", self.time));
        }
        if dt > 0.0 {
            // Velocity from consecutive measurements, lightly smoothed (half weight to the newest).
            for i in 0..4 {
                for k in 0..2 {
                    let v = (corners[i][k] - self.raw[i][k]) / dt;
                    self.velocity[i][k] = if self.age > 1 { 0.5 * self.velocity[i][k] + 0.5 * v } else { v };
                }
            }
        }
        self.raw = *corners;
        self.time = t;
        self.age += 1;
        self.corners = if params.smooth { unflat(&self.filter.filter(t, &flat(corners))?) } else { *corners };
        Ok(self.corners)
    }

    /// Restarts the track at a new position (after a jump or a loss).
    fn restart(&mut self, t: f64, corners: &Quad) -> Result<()> {
        self.filter.reset();
        self.filter.filter(t, &flat(corners))?;
        self.raw = *corners;
        self.corners = *corners;
        self.velocity = [[0.0; 2]; 4];
        self.time = t;
        self.age = 1;
        self.rotation = None;
        self.evidence = 0.0;
        Ok(())
    }

    /// Chooses among pose solutions `(R, reprojection error)`: of those with a plausible error, the one
    /// whose rotation is closest to the previous choice; the lowest error when there is no previous
    /// choice. Remembers the choice. Returns its index.
    ///
    /// Hysteresis against locking onto the wrong branch (when the first frames picked it by noise): the
    /// log ratio of the chosen branch's error to the other's is averaged over recent frames (EMA, about
    /// 10 frames); when the other branch has been clearly better (mean ratio > 1.6) the track switches
    /// to it once and the average restarts.
    pub fn choose_pose(&mut self, candidates: &[(Matrix3<f64>, f64)], params: &TrackParams) -> Result<usize> {
        let mut i = choose_pose(self.rotation.as_ref(), candidates, params)?;
        if candidates.len() == 2 && self.rotation.is_some() {
            let (ec, eo) = (candidates[i].1, candidates[1 - i].1);
            if ec.is_finite() && eo.is_finite() {
                let r = ((ec + 0.05) / (eo + 0.05)).ln();
                self.evidence = 0.9 * self.evidence + 0.1 * r;
                if self.evidence > 1.6f64.ln() {
                    i = 1 - i;
                    self.evidence = 0.0;
                }
            }
        } else {
            self.evidence = 0.0;
        }
        self.rotation = Some(candidates[i].0);
        Ok(i)
    }
}

/// The pose choice of [`TagTrack::choose_pose`] without a track: `previous` = the last rotation.
pub fn choose_pose(
    previous: Option<&Matrix3<f64>>,
    candidates: &[(Matrix3<f64>, f64)],
    params: &TrackParams,
) -> Result<usize> {
    if candidates.is_empty() {
        return invalid("no pose candidates to choose from");
    }
    let errs: Vec<f64> = candidates.iter().map(|c| if c.1.is_finite() { c.1 } else { f64::INFINITY }).collect();
    let (best_i, best) =
        errs.iter().copied().enumerate().fold((0, f64::INFINITY), |a, (i, e)| if e < a.1 { (i, e) } else { a });
    let Some(prev) = previous else { return Ok(best_i) };
    if !best.is_finite() {
        return Ok(best_i);
    }
    let limit = (params.ambiguity_ratio * best).max(best + params.ambiguity_px);
    let mut pick = best_i;
    let mut pick_angle = rotation_angle(prev, &candidates[best_i].0);
    for (i, c) in candidates.iter().enumerate() {
        if errs[i] <= limit {
            let a = rotation_angle(prev, &c.0);
            if a < pick_angle {
                pick = i;
                pick_angle = a;
            }
        }
    }
    Ok(pick)
}

/// All tracks of a video: one per tag ID.
#[derive(Clone, Debug)]
pub struct Tracker {
    /// The tracking parameters.
    pub params: TrackParams,
    tracks: BTreeMap<u32, TagTrack>,
}

impl Tracker {
    /// A tracker with no tracks; validates the parameters.
    pub fn new(params: TrackParams) -> Result<Self> {
        params.validate()?;
        Ok(Self { params, tracks: BTreeMap::new() })
    }

    /// The track of tag `id`.
    pub fn track(&self, id: u32) -> Option<&TagTrack> {
        self.tracks.get(&id)
    }

    /// The track of tag `id`, mutable.
    pub fn track_mut(&mut self, id: u32) -> Option<&mut TagTrack> {
        self.tracks.get_mut(&id)
    }

    /// IDs of the live (not lost) tracks.
    pub fn ids(&self) -> Vec<u32> {
        self.tracks.values().filter(|t| t.state != TrackState::Lost).map(|t| t.id).collect()
    }

    /// A detection of tag `id` at time `t`: returns the smoothed corners. A detection of a live track
    /// whose corners sit where predicted but labelled turned by 90°/180° (an orientation misread) is
    /// re-labelled in the track's order; [`TagTrack::raw`] then holds the re-labelled corners.
    pub fn detected(&mut self, id: u32, t: f64, corners: &Quad) -> Result<Quad> {
        let params = self.params;
        if !quad_ok(corners) {
            return invalid("detected corners must be finite");
        }
        match self.tracks.get_mut(&id) {
            Some(tr) if tr.state != TrackState::Lost => {
                let pred = tr.predict(t);
                let size = quad_size(&tr.raw).max(1.0);
                let off_by = |q: &Quad| {
                    (0..4)
                        .map(|i| ((pred[i][0] - q[i][0]).powi(2) + (pred[i][1] - q[i][1]).powi(2)).sqrt())
                        .fold(0.0, f64::max)
                };
                // The same quad with its corners in the track's order: a blurred orientation cell can make
                // the decoder read the tag turned by 90°; where the track is sure (the quad sits where it
                // is predicted, only its labels turned), the track's orientation wins.
                let mut c = *corners;
                let mut off = off_by(&c);
                if off > params.jump * size {
                    for k in 1..4 {
                        let q: Quad = std::array::from_fn(|i| corners[(i + k) % 4]);
                        let o = off_by(&q);
                        if o < off && o < 0.5 * params.jump * size {
                            c = q;
                            off = o;
                        }
                    }
                    if c != *corners {
                        tr.reoriented += 1;
                    }
                }
                if off > params.jump * size || t < tr.time {
                    tr.restart(t, &c)?;
                } else {
                    tr.measure(t, &c, &params)?;
                }
                tr.state = TrackState::Detected;
                tr.bridged = 0;
                Ok(tr.corners)
            }
            _ => {
                let tr = TagTrack::new(id, t, corners, &params)?;
                let c = tr.corners;
                self.tracks.insert(id, tr);
                Ok(c)
            }
        }
    }

    /// Tag `id` was not detected but the aligner found it at `corners`. Returns the smoothed corners, or
    /// `None` (and the track is lost) when it has been bridged `max_bridge` frames already.
    pub fn bridged(&mut self, id: u32, t: f64, corners: &Quad) -> Result<Option<Quad>> {
        let params = self.params;
        let Some(tr) = self.tracks.get_mut(&id) else {
            return invalid(format!("no track for tag {id}"));
        };
        if tr.state == TrackState::Lost || tr.bridged >= params.max_bridge {
            tr.state = TrackState::Lost;
            return Ok(None);
        }
        tr.measure(t, corners, &params)?;
        tr.state = TrackState::Bridged;
        tr.bridged += 1;
        Ok(Some(tr.corners))
    }

    /// Tag `id` was neither detected nor bridged: the track is lost.
    pub fn missed(&mut self, id: u32) {
        if let Some(tr) = self.tracks.get_mut(&id) {
            tr.state = TrackState::Lost;
        }
    }

    /// Drops lost tracks.
    pub fn prune(&mut self) {
        self.tracks.retain(|_, t| t.state != TrackState::Lost);
    }

    /// Drops every track.
    pub fn reset(&mut self) {
        self.tracks.clear();
    }
}

// ------------------------------------------------------------------------------------------------
// Tests
// ------------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use crate::image::ImageBuf;

    /// A textured plane: a sum of sinusoids and a dark square with soft (~1 px) edges, like a printed
    /// tag seen through a lens (a hard edge point-sampled would put the ground truth itself off by up
    /// to the supersampling step).
    fn pattern(x: f64, y: f64) -> f64 {
        let v = 128.0
            + 40.0 * (0.11 * x + 0.05 * y).sin()
            + 30.0 * (0.07 * y - 0.03 * x).cos()
            + 25.0 * (0.23 * x).sin() * (0.19 * y).cos();
        let step = |d: f64| 0.5 * (1.0 + (d / 0.6).tanh());
        let inside = step(x - 200.0) * step(360.0 - x) * step(y - 150.0) * step(310.0 - y);
        v * (1.0 - 0.7 * inside)
    }

    /// Renders the pattern seen through homography `h` (pattern coords → image) by supersampling.
    fn render(w: usize, hgt: usize, h: &Matrix3<f64>) -> ImageBuf {
        let inv = h.try_inverse().unwrap();
        let mut img = ImageBuf::new(w, hgt, 1);
        for y in 0..hgt {
            for x in 0..w {
                let mut s = 0.0;
                for sy in 0..3 {
                    for sx in 0..3 {
                        let px = x as f64 + (sx as f64 - 1.0) / 3.0;
                        let py = y as f64 + (sy as f64 - 1.0) / 3.0;
                        let q = apply(&inv, [px, py]).unwrap();
                        s += pattern(q[0], q[1]);
                    }
                }
                img.set(x, y, (s / 9.0).round().clamp(0.0, 255.0) as u8);
            }
        }
        img
    }

    fn warp_quad(h: &Matrix3<f64>, q: &Quad) -> Quad {
        let mut o = *q;
        for p in o.iter_mut() {
            *p = apply(h, [p[0], p[1]]).unwrap();
        }
        o
    }

    #[test]
    fn square_to_quad_maps_corners() {
        let q = [[10.0, 20.0], [110.0, 25.0], [105.0, 130.0], [5.0, 118.0]];
        let h = square_to_quad(&q).unwrap();
        let r = quad_of(&h).unwrap();
        for i in 0..4 {
            assert!((r[i][0] - q[i][0]).abs() < 1e-9 && (r[i][1] - q[i][1]).abs() < 1e-9);
        }
        assert!(square_to_quad(&[[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [3.0, 0.0]]).is_none());
    }

    #[test]
    fn aligner_recovers_known_homography() {
        let (w, h) = (560, 460);
        let tag = [[200.0, 150.0], [360.0, 150.0], [360.0, 310.0], [200.0, 310.0]];
        let id = Matrix3::identity();
        let prev = render(w, h, &id);
        // A perspective motion: shift (7.3, -4.6) px, small rotation, scale and tilt.
        let (c, s) = ((0.04f64).cos(), (0.04f64).sin());
        let cx = 280.0;
        let cy = 230.0;
        let t1 = Matrix3::new(1.0, 0.0, -cx, 0.0, 1.0, -cy, 0.0, 0.0, 1.0);
        let m = Matrix3::new(1.03 * c, -s, 0.0, s, 0.98 * c, 0.0, 2e-5, -1.5e-5, 1.0);
        let t2 = Matrix3::new(1.0, 0.0, cx + 7.3, 0.0, 1.0, cy - 4.6, 0.0, 0.0, 1.0);
        let hm = t2 * m * t1;
        let next = render(w, h, &hm);
        let truth = warp_quad(&hm, &tag);
        // Start from the previous corners (no prediction): the pyramid must absorb the motion.
        let a = align(&prev.view(), &tag, &next.view(), &tag, &AlignParams::default()).unwrap();
        let err = (0..4)
            .map(|i| ((a.corners[i][0] - truth[i][0]).powi(2) + (a.corners[i][1] - truth[i][1]).powi(2)).sqrt())
            .fold(0.0, f64::max);
        assert!(err < 0.1, "max corner error {err} px, corners {:?} truth {:?}", a.corners, truth);
        assert!(a.score > 0.98, "score {}", a.score);
        assert!(a.converged);
    }

    #[test]
    fn aligner_scores_a_wrong_frame_low() {
        let (w, h) = (560, 460);
        let tag = [[200.0, 150.0], [360.0, 150.0], [360.0, 310.0], [200.0, 310.0]];
        let prev = render(w, h, &Matrix3::identity());
        // The new frame shows something else entirely: the tag region is uniform noise.
        let mut next = ImageBuf::new(w, h, 1);
        let mut state = 12345u32;
        for v in next.data.iter_mut() {
            state = state.wrapping_mul(1664525).wrapping_add(1013904223);
            *v = (state >> 24) as u8;
        }
        let a = align(&prev.view(), &tag, &next.view(), &tag, &AlignParams::default());
        if let Ok(a) = a {
            assert!(a.score < 0.5, "score {} on noise", a.score);
        }
    }

    #[test]
    fn aligner_rejects_bad_input() {
        let img = ImageBuf::new(100, 100, 1);
        let q = [[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]];
        // The tag far outside the new frame.
        let off = q.map(|p| [p[0] + 500.0, p[1]]);
        assert!(align(&img.view(), &q, &img.view(), &off, &AlignParams::default()).is_err());
        let line = [[10.0, 10.0], [20.0, 10.0], [30.0, 10.0], [40.0, 10.0]];
        assert!(align(&img.view(), &line, &img.view(), &q, &AlignParams::default()).is_err());
        // A flat image has nothing to align.
        assert!(align(&img.view(), &q, &img.view(), &q, &AlignParams::default()).is_err());
        let nan = [[f64::NAN, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]];
        assert!(align(&img.view(), &nan, &img.view(), &q, &AlignParams::default()).is_err());
        let bad = AlignParams { template_size: 4, ..Default::default() };
        assert!(align(&img.view(), &q, &img.view(), &q, &bad).is_err());
    }

    #[test]
    fn aligner_takes_a_crop_as_the_previous_frame() {
        let (w, h) = (560, 460);
        let tag = [[200.0, 150.0], [360.0, 150.0], [360.0, 310.0], [200.0, 310.0]];
        let prev = render(w, h, &Matrix3::identity());
        let hm = Matrix3::new(1.0, 0.0, 5.2, 0.0, 1.0, 3.1, 0.0, 0.0, 1.0);
        let next = render(w, h, &hm);
        let truth = warp_quad(&hm, &tag);
        // Crop [120, 440) x [70, 390) of prev.
        let mut crop = ImageBuf::new(320, 320, 1);
        for y in 0..320 {
            for x in 0..320 {
                crop.set(x, y, prev.get(x + 120, y + 70));
            }
        }
        let tag_c = tag.map(|p| [p[0] - 120.0, p[1] - 70.0]);
        let a = align(&crop.view(), &tag_c, &next.view(), &tag, &AlignParams::default()).unwrap();
        let err = (0..4)
            .map(|i| (a.corners[i][0] - truth[i][0]).abs().max((a.corners[i][1] - truth[i][1]).abs()))
            .fold(0.0, f64::max);
        assert!(err < 0.1, "{err}");
    }

    use crate::testutil::Rng;

    #[test]
    fn one_euro_reduces_jitter_and_lags_little() {
        let params = OneEuroParams::default();
        let dt = 1.0 / 30.0;
        let mut rng = Rng(7);
        // Static signal + noise at the detector's scale (sigma 0.05 px; see the defaults' note).
        let mut f = OneEuro::new(params, 1, 1, false).unwrap();
        let (mut raw_var, mut out_var) = (0.0, 0.0);
        let n = 600;
        for i in 0..n {
            let x = 100.0 + 0.05 * rng.normal();
            let y = f.filter(i as f64 * dt, &[x]).unwrap()[0];
            if i >= 30 {
                raw_var += (x - 100.0).powi(2);
                out_var += (y - 100.0).powi(2);
            }
        }
        assert!(out_var < 0.5 * raw_var, "variance {} vs raw {}", out_var, raw_var);
        // A lower beta smooths a still signal harder.
        let mut f = OneEuro::new(OneEuroParams { beta: 0.05, ..params }, 1, 1, false).unwrap();
        let mut v2 = 0.0;
        let mut rng = Rng(7);
        for i in 0..n {
            let x = 100.0 + 0.05 * rng.normal();
            let y = f.filter(i as f64 * dt, &[x]).unwrap()[0];
            if i >= 30 {
                v2 += (y - 100.0).powi(2);
            }
        }
        assert!(v2 < 0.25 * raw_var && v2 < out_var);
        // A ramp at 300 px/s (a fast hand-held pan): the lag settles to about a pixel (the plain low-pass
        // at min_cutoff would lag 300/(2π·1.5) = 32 px).
        let mut f = OneEuro::new(params, 1, 1, false).unwrap();
        let mut lag = 0.0;
        for i in 0..90 {
            let t = i as f64 * dt;
            let y = f.filter(t, &[300.0 * t]).unwrap()[0];
            lag = 300.0 * t - y;
        }
        assert!(lag > 0.0 && lag < 1.5, "ramp lag {lag} px");
    }

    #[test]
    fn one_euro_checks_input() {
        assert!(OneEuro::new(OneEuroParams { min_cutoff: 0.0, ..Default::default() }, 1, 1, false).is_err());
        assert!(OneEuro::new(OneEuroParams::default(), 3, 2, false).is_err());
        let mut f = OneEuro::new(OneEuroParams::default(), 2, 2, true).unwrap();
        assert!(f.filter(0.0, &[1.0]).is_err());
        assert_eq!(f.filter(1.0, &[1.0, 2.0]).unwrap(), vec![1.0, 2.0]);
        assert!(f.filter(0.5, &[1.0, 2.0]).is_err());
        assert!(f.filter(2.0, &[f64::NAN, 2.0]).is_err());
    }

    fn rot_x(a: f64) -> Matrix3<f64> {
        Matrix3::new(1.0, 0.0, 0.0, 0.0, a.cos(), -a.sin(), 0.0, a.sin(), a.cos())
    }

    #[test]
    fn pose_choice_is_temporally_consistent() {
        let p = TrackParams::default();
        let a = rot_x(0.3);
        let b = rot_x(-0.3);
        // No history: the lower error wins.
        assert_eq!(choose_pose(None, &[(a, 0.5), (b, 0.4)], &p).unwrap(), 1);
        // History near a, both errors plausible: a wins though its error is higher.
        assert_eq!(choose_pose(Some(&rot_x(0.28)), &[(a, 0.5), (b, 0.4)], &p).unwrap(), 0);
        // ... but not when a's error is implausible.
        assert_eq!(choose_pose(Some(&rot_x(0.28)), &[(a, 9.0), (b, 0.4)], &p).unwrap(), 1);
        assert!(choose_pose(None, &[], &p).is_err());
    }

    #[test]
    fn track_leaves_a_wrong_branch_when_the_other_stays_better() {
        let mut tr = Tracker::new(TrackParams::default()).unwrap();
        let q = [[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]];
        tr.detected(1, 0.0, &q).unwrap();
        let (a, b) = (rot_x(0.3), rot_x(-0.3));
        let t = tr.track_mut(1).unwrap();
        // First frame: a by a hair.
        assert_eq!(t.choose_pose(&[(a, 0.30), (b, 0.31)], &p_default()).unwrap(), 0);
        // Then b is consistently 2x better (still "plausible" for a): a is kept a few frames, then left.
        let picks: Vec<usize> = (0..30).map(|_| t.choose_pose(&[(a, 0.6), (b, 0.3)], &p_default()).unwrap()).collect();
        assert_eq!(picks[0], 0);
        let switch = picks.iter().position(|&k| k == 1).expect("never switched");
        assert!(switch > 2 && picks[switch..].iter().all(|&k| k == 1), "{picks:?}");
    }

    fn p_default() -> TrackParams {
        TrackParams::default()
    }

    #[test]
    fn tracker_state_machine() {
        let mut tr = Tracker::new(TrackParams { max_bridge: 2, ..Default::default() }).unwrap();
        let q = [[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]];
        tr.detected(3, 0.0, &q).unwrap();
        assert_eq!(tr.track(3).unwrap().state, TrackState::Detected);
        let q1 = q.map(|p| [p[0] + 1.0, p[1]]);
        tr.detected(3, 0.1, &q1).unwrap();
        // Velocity 10 px/s in x: prediction 0.1 s later moves 1 px.
        let pr = tr.track(3).unwrap().predict(0.2);
        assert!((pr[0][0] - 12.0).abs() < 1e-9, "{:?}", pr);
        assert!(tr.bridged(3, 0.2, &pr).unwrap().is_some());
        assert!(tr.bridged(3, 0.3, &pr).unwrap().is_some());
        assert_eq!(tr.track(3).unwrap().state, TrackState::Bridged);
        // Third bridge in a row: lost.
        assert!(tr.bridged(3, 0.4, &pr).unwrap().is_none());
        assert_eq!(tr.track(3).unwrap().state, TrackState::Lost);
        assert!(tr.ids().is_empty());
        tr.prune();
        assert!(tr.track(3).is_none());
        // A far jump restarts the track (output = the raw detection, no dragging).
        tr.detected(3, 1.0, &q).unwrap();
        let far = q.map(|p| [p[0] + 300.0, p[1]]);
        let out = tr.detected(3, 1.033, &far).unwrap();
        assert_eq!(out, far);
        assert!(tr.bridged(99, 1.0, &q).is_err());
        // An orientation misread (labels turned by one corner) on a live track is turned back.
        let mut tr = Tracker::new(TrackParams { smooth: false, ..Default::default() }).unwrap();
        tr.detected(5, 0.0, &q).unwrap();
        let turned = [q[1], q[2], q[3], q[0]];
        let out = tr.detected(5, 0.033, &turned).unwrap();
        assert_eq!(out, q);
        assert_eq!(tr.track(5).unwrap().reoriented, 1);
        assert_eq!(tr.track(5).unwrap().raw, q);
    }
}
