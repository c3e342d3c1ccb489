//! The bridging aligner (see the module doc of [`crate::track`]).

use super::*;
use nalgebra::{SMatrix, SVector};

// ------------------------------------------------------------------------------------------------
// Bridging aligner
// ------------------------------------------------------------------------------------------------

crate::params! {
    /// Parameters of [`align`].
    #[derive(Copy)]
    pub struct AlignParams {
        /// Margin around the tag square included in the template, in tag sides: the tag's plane around
        /// it — the paper and the floor or table it lies on — is aligned with it, so the track follows the
        /// plane when the tag itself is too blurred or small to read. On Tag0's 16-frame gap (frames
        /// 502–517, a 45 px tag in a blur streak) 0.25 and 1.0 lose the tag within 3–6 frames (NCC < 0.5);
        /// 1.5 follows it through, 1.1 px off the detection where it is read again.
        margin: f64 = 1.5,
        /// Samples per side of the canonical template at full resolution (at most).
        template_size: usize = 192,
        /// Pyramid levels; 0 = automatic (coarsest level keeps the template at least ~24 px).
        levels: usize = 0,
        /// Iterations per level (at most).
        max_iters: usize = 40,
        /// Convergence: stop a level when no template corner moves more than this (level pixels).
        eps: f64 = 0.01,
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

/// Gray pyramid of the region [x0, x1) x [y0, y1) of `img` (clamped to the image), from level `first`
/// (each of its pixels the mean of a 2^first x 2^first block, the same as halving `first` times) to
/// `levels - 1`; element k of the result is level `first + k`. Levels finer than the finest one the
/// template samples are never built: on a 200 px tag with its 1.5-side margin that is 15x fewer pixels
/// than starting from full resolution.
fn roi_pyramid(img: &ImageView, bbox: [f64; 4], levels: usize, first: usize) -> Option<Vec<Level>> {
    let f = 1usize << first;
    let x0 = bbox[0].floor().max(0.0) as usize;
    let y0 = bbox[1].floor().max(0.0) as usize;
    let x1 = (bbox[2].ceil().max(0.0) as usize + 1).min(img.width);
    let y1 = (bbox[3].ceil().max(0.0) as usize + 1).min(img.height);
    if x1 < x0 + 4 * f || y1 < y0 + 4 * f {
        return None;
    }
    let (w, h) = ((x1 - x0) / f, (y1 - y0) / f);
    let mut data = vec![0f32; w * h];
    let c = img.channels;
    let norm = 1.0 / (f * f) as f32;
    let mut acc = vec![0f32; w];
    for y in 0..h {
        acc.fill(0.0);
        for yy in 0..f {
            let row = &img.row(y0 + y * f + yy)[x0 * c..(x0 + w * f) * c];
            if c < 3 {
                for (a, blk) in acc.iter_mut().zip(row.chunks_exact(f * c)) {
                    *a += blk.iter().step_by(c).map(|v| *v as u32).sum::<u32>() as f32;
                }
            } else {
                for (a, blk) in acc.iter_mut().zip(row.chunks_exact(f * c)) {
                    *a += blk
                        .chunks_exact(c)
                        .map(|p| 0.114 * p[0] as f32 + 0.587 * p[1] as f32 + 0.299 * p[2] as f32)
                        .sum::<f32>();
                }
            }
        }
        for (d, a) in data[y * w..(y + 1) * w].iter_mut().zip(&acc) {
            *d = a * norm;
        }
    }
    // Bilinear interpolation of sharp (anti-aliased) edges is phase-dependent, which biases the
    // alignment towards the pixel grid; a slight prefilter removes it: a [1 2 1]/4 binomial blur
    // (separable) at full resolution, the block mean itself at coarser levels (blurring those too made
    // the corners 12% worse on a hand-held clip with truth: 0.055 px median instead of 0.049).
    let data = if first == 0 { blur121(&data, w, h) } else { data };
    let s = 1.0 / f as f64;
    let mut out = vec![Level { data, w, h, x0: x0 as f64, y0: y0 as f64, s }];
    for _ in first + 1..levels {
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
    // The finest level used: the one where the template samples the image about once per pixel (finer
    // levels would make the template skip pixels and alias on sharp edges).
    let mut finest = 0;
    while finest + 1 < levels && extent / f64::powi(2.0, finest as i32) > 1.25 * p.template_size as f64 {
        finest += 1;
    }
    let pyr_prev = roi_pyramid(prev, bb_prev, levels, finest).ok_or_else(too_small)?;
    let pyr_next = roi_pyramid(next, bb_next, levels, finest).ok_or_else(too_small)?;
    // Indexed by level from here: element 0 of a pyramid is level `finest`.
    let levels = finest + pyr_prev.len().min(pyr_next.len());

    // The warp being estimated: unit tag square → full-res new image.
    let mut h_cur = h_init;
    let mut iterations = 0;
    let mut converged = false;
    let mut final_tpl: Option<Template> = None;
    for l in (finest..levels).rev() {
        let (lp, ln) = (&pyr_prev[l - finest], &pyr_next[l - finest]);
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
        // The inverse-compositional Hessian is the template's own: summed once over all samples, less
        // the few that fall outside the new frame in an iteration (same result as summing the valid
        // ones, a fraction of the work: an 8x8 outer product per sample was most of an iteration).
        let mut hess_all = SMatrix::<f64, 8, 8>::zeros();
        for s in &sd {
            hess_all.ger(1.0, s, s, 1.0);
        }
        let to_level = ln.full_to_level();
        converged = false;
        for _ in 0..p.max_iters {
            iterations += 1;
            let w_new = to_level * h_cur * cu;
            let (warped, cnt) = warp_samples(ln, &w_new, &tpl);
            if cnt < tpl.c.len() / 3 || cnt < 16 {
                break;
            }
            let mut hess = hess_all;
            let mut b = SVector::<f64, 8>::zeros();
            let outside = tpl.c.len() - cnt;
            for ((s, t), w) in sd.iter().zip(&tpl.t).zip(&warped) {
                if w.is_finite() {
                    b.axpy(w - t, s, 1.0);
                } else if 2 * outside <= cnt {
                    hess.ger(-1.0, s, s, 1.0);
                }
            }
            if 2 * outside > cnt {
                // Mostly outside: sum the valid samples instead (subtracting most of the sum loses digits).
                hess.fill(0.0);
                for (s, w) in sd.iter().zip(&warped) {
                    if w.is_finite() {
                        hess.ger(1.0, s, s, 1.0);
                    }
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
    let w_new = pyr_next[0].full_to_level() * h_cur * cu;
    let (warped, cnt) = warp_samples(&pyr_next[0], &w_new, &tpl);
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
