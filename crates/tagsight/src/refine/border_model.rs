//! The forward model of one border side's cross-profile (see the module doc of [`super`]).
//!
//! Along the inward normal of a side, from the paper into the tag, the ideal reflectance is
//! paper (1) → black border (0, from the outer edge at `e` to the inner edge at `e + b`) → white ring
//! (1, to `e + bc`) → the ID cells behind the ring (an unknown level `u`: the span averages two cells).
//! The image is that profile convolved with the side's edge-spread function — a box of width `w` (the
//! projection of linear motion blur onto this side's normal: its length times |cos| of the angle between
//! them, so each side sees its own width and the direction shows) convolved with a Gaussian `σ`
//! (defocus, the pixel's own area, bilinear sampling) — then through a monotone tone response: linear
//! from ink `A` with gain `G`, clipped at `C` (a saturated sensor; `C` is fitted, not assumed 255, so
//! noise or a tone curve after the clip are allowed for). Seven parameters, fitted by Levenberg–Marquardt
//! on the side's profile with analytic derivatives; `b` and `bc` come from the tag's geometry (2 and 3
//! cells in, from the current quad) and are not free, which is what makes the clipped edges
//! identifiable: the visible (unclipped) foot of each clipped ramp and the known border width fix the
//! blur width, and with it where the hidden top of the ramp is.

/// Φ(z) and φ(z) of the standard normal with one `exp`: Abramowitz & Stegun 7.1.26 for erf
/// (|error| ≤ 1.5·10⁻⁷), whose `exp(−x²)` at x = z/√2 is √(2π)·φ(z).
#[inline]
pub(super) fn normal_cdf_pdf(z: f64) -> (f64, f64) {
    const P: f64 = 0.327_591_1;
    const A: [f64; 5] = [0.254_829_592, -0.284_496_736, 1.421_413_741, -1.453_152_027, 1.061_405_429];
    let x = z.abs() * std::f64::consts::FRAC_1_SQRT_2;
    let t = 1.0 / (1.0 + P * x);
    let g = (-0.5 * z * z).exp();
    let poly = t * (A[0] + t * (A[1] + t * (A[2] + t * (A[3] + t * A[4]))));
    let half_erfc = 0.5 * poly * g;
    let cdf = if z >= 0.0 { 1.0 - half_erfc } else { half_erfc };
    (cdf, g * 0.398_942_280_401_432_7)
}

/// The edge-spread function of box(w) ⊗ Gaussian(σ) at `d` (0 → 1 across the edge) and its derivatives
/// with respect to `d`, `w` and `σ`.
#[inline]
fn esf(d: f64, w: f64, s: f64) -> [f64; 4] {
    if w < 0.05 * s {
        let z = d / s;
        let (c, p) = normal_cdf_pdf(z);
        return [c, p / s, 0.0, -z * p / s];
    }
    // E = σ (G1(z₊) − G1(z₋)) / w with G1(z) = zΦ(z) + φ(z), z± = (d ± w/2)/σ; G1' = Φ, ∂(σ G1(a/σ))/∂σ = φ.
    let (zp, zm) = ((d + 0.5 * w) / s, (d - 0.5 * w) / s);
    let (cp, pp) = normal_cdf_pdf(zp);
    let (cm, pm) = normal_cdf_pdf(zm);
    let e = s * (zp * cp + pp - zm * cm - pm) / w;
    [e, (cp - cm) / w, (0.5 * (cp + cm) - e) / w, (pp - pm) / w]
}

/// Most rows a side's profile is read along (each has its own ID-cell level).
pub(crate) const MAX_ROWS: usize = 8;
/// The shared parameters: e, w, σ, A, G, C; then one `u` per row.
const NS: usize = 6;
const NP: usize = NS + MAX_ROWS;

/// One row of a side's cross-profile: samples at `s = s0 + j·h` (px along the inward normal from the
/// current outer line; `NaN` where off the image); `b`, `bc`: where the border's inner edge and the ring's
/// inner edge cross this row (px, from the geometry).
#[derive(Clone, Debug)]
pub(crate) struct Row {
    pub y: Vec<f64>,
    pub b: f64,
    pub bc: f64,
}

/// One side's cross-profile: its rows, all sampled at the same `s0 + j·h`.
#[derive(Clone, Debug)]
pub(crate) struct SideProfile {
    pub s0: f64,
    pub h: f64,
    pub rows: Vec<Row>,
    /// How far the inner edges move per unit of outer-edge move (1 − their depth in tag sides, the
    /// opposite side held): the border's width follows the edge being fitted.
    pub kb: f64,
    pub kc: f64,
}

/// The fitted model of one side: [e, w, σ, A, G, C, u₀, u₁, …] and the standard error of `e`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SideFit {
    pub p: [f64; NP],
    pub se_e: f64,
}

impl SideFit {
    /// A start for the next fit of the same side: these parameters, the edge at the (moved) line.
    pub fn restart(&self) -> [f64; NP] {
        let mut p = self.p;
        p[0] = 0.0;
        p
    }
}

/// A first start: ink `a`, clip `c`, box width `w`; the gain a little above the visible contrast.
pub(crate) fn start(a: f64, c: f64, w: f64) -> [f64; NP] {
    let mut p = [0.5; NP];
    p[..NS].copy_from_slice(&[0.0, w, 0.6, a, 1.2 * (c - a).max(10.0), c]);
    p
}

/// The model's value at `s` on row `r` (index `k`) and its gradient with respect to the parameters
/// (only the shared ones and this row's `u` are non-zero; `gk` is this row's `u` slot's derivative).
#[inline]
fn model(p: &[f64; NP], pr: &SideProfile, r: &Row, k: usize, s: f64) -> (f64, [f64; NS], f64) {
    let [e, w, sg, a, g, c] = [p[0], p[1], p[2], p[3], p[4], p[5]];
    let u = p[NS + k];
    let e1 = esf(s - e, w, sg);
    let e2 = esf(s - r.b - pr.kb * e, w, sg);
    let e3 = esf(s - r.bc - pr.kc * e, w, sg);
    let q = 1.0 - u;
    let x = 1.0 - e1[0] + e2[0] - q * e3[0];
    let v = a + g * x;
    let mut grad = [0.0; NS];
    if v >= c {
        grad[5] = 1.0;
        return (c, grad, 0.0);
    }
    // ∂E(s − e)/∂e = −E'.
    grad[0] = g * (e1[1] - pr.kb * e2[1] + q * pr.kc * e3[1]);
    grad[1] = g * (-e1[2] + e2[2] - q * e3[2]);
    grad[2] = g * (-e1[3] + e2[3] - q * e3[3]);
    grad[3] = 1.0;
    grad[4] = x;
    (v, grad, g * e3[0])
}

fn cost(p: &[f64; NP], pr: &SideProfile) -> f64 {
    let mut c = 0.0;
    for (k, r) in pr.rows.iter().enumerate() {
        for (j, &y) in r.y.iter().enumerate() {
            if y.is_finite() {
                let (v, _, _) = model(p, pr, r, k, pr.s0 + j as f64 * pr.h);
                c += (y - v) * (y - v);
            }
        }
    }
    c
}

fn clamp_params(p: &mut [f64; NP]) {
    p[1] = p[1].abs();
    p[2] = p[2].clamp(0.2, 20.0);
    p[4] = p[4].max(1.0);
    for u in &mut p[NS..] {
        *u = u.clamp(0.0, 1.0);
    }
}

/// Fits the model to `pr` from the start `p0` (Levenberg–Marquardt, at most `iters` steps). `None` when
/// the fit does not converge to finite values or there are too few samples.
pub(crate) fn fit_side(pr: &SideProfile, p0: [f64; NP], iters: usize) -> Option<SideFit> {
    use nalgebra::{SMatrix, SVector};
    let np = NS + pr.rows.len();
    if pr.rows.is_empty() || pr.rows.len() > MAX_ROWS {
        return None;
    }
    let mut p = p0;
    clamp_params(&mut p);
    let mut cur = cost(&p, pr);
    let mut lambda = 1e-3;
    let n: usize = pr.rows.iter().map(|r| r.y.iter().filter(|y| y.is_finite()).count()).sum();
    if n <= np + 2 {
        return None;
    }
    let mut jtj = SMatrix::<f64, NP, NP>::zeros();
    for _ in 0..iters {
        jtj = SMatrix::<f64, NP, NP>::zeros();
        let mut jtr = SVector::<f64, NP>::zeros();
        for (k, r) in pr.rows.iter().enumerate() {
            let ku = NS + k;
            for (j, &y) in r.y.iter().enumerate() {
                if !y.is_finite() {
                    continue;
                }
                let (v, gr, gu) = model(&p, pr, r, k, pr.s0 + j as f64 * pr.h);
                let res = y - v;
                for a in 0..NS {
                    if gr[a] == 0.0 {
                        continue;
                    }
                    jtr[a] += gr[a] * res;
                    for bb in a..NS {
                        jtj[(a, bb)] += gr[a] * gr[bb];
                    }
                    jtj[(a, ku)] += gr[a] * gu;
                }
                jtr[ku] += gu * res;
                jtj[(ku, ku)] += gu * gu;
            }
        }
        for a in 0..NP {
            for bb in 0..a {
                jtj[(a, bb)] = jtj[(bb, a)];
            }
        }
        let mut improved = false;
        for _ in 0..16 {
            let mut m = jtj;
            // Marquardt's scaling, with a floor so that a parameter the data say little about (C without
            // clipping, a row's u when its ID edge is barely in the window) is held instead of thrown off.
            let floor = 1e-4 * (0..NP).map(|a| jtj[(a, a)]).fold(0.0, f64::max);
            for a in 0..NP {
                m[(a, a)] += lambda * jtj[(a, a)].max(floor) + 1e-9 * (1.0 + jtj[(a, a)]);
            }
            let Some(step) = m.cholesky().map(|ch| ch.solve(&jtr)) else {
                lambda *= 10.0;
                continue;
            };
            // A trust region: at most 1 px for the geometry and the blur, 0.25 for a u, per step.
            let mut big = [step[0].abs(), step[1].abs(), step[2].abs()].into_iter().fold(0.0, f64::max);
            for a in NS..np {
                big = big.max(4.0 * step[a].abs());
            }
            let scale = if big > 1.0 { 1.0 / big } else { 1.0 };
            let mut q = p;
            for a in 0..np {
                q[a] += scale * step[a];
            }
            clamp_params(&mut q);
            let c = cost(&q, pr);
            if c.is_finite() && c <= cur {
                // Converged when the step moves the edge by less than a thousandth of a pixel (a tenth of
                // the best corner accuracy measured, 0.01 px) — the cost's own decrease then is noise.
                let done = (q[0] - p[0]).abs() < 1e-3 && (q[1] - p[1]).abs() < 1e-3;
                p = q;
                cur = c;
                lambda = (lambda / 3.0).max(1e-7);
                improved = true;
                if done {
                    return finish(p, cur, n, np, &jtj);
                }
                break;
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    finish(p, cur, n, np, &jtj)
}

fn finish(p: [f64; NP], cost: f64, n: usize, np: usize, jtj: &nalgebra::SMatrix<f64, NP, NP>) -> Option<SideFit> {
    if p.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let s2 = cost / (n - np) as f64;
    let mut m = *jtj;
    for a in 0..NP {
        m[(a, a)] += 1e-9 * (1.0 + m[(a, a)]);
    }
    let var_e = m.try_inverse().map(|inv| inv[(0, 0)]).unwrap_or(f64::INFINITY);
    let se_e = (s2 * var_e.max(0.0)).sqrt();
    Some(SideFit { p, se_e: if se_e.is_finite() { se_e } else { f64::INFINITY } })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normal_cdf_matches_known_values() {
        for (z, c) in [(0.0, 0.5), (1.0, 0.841_344_746), (-1.96, 0.024_997_895), (3.0, 0.998_650_102)] {
            assert!((normal_cdf_pdf(z).0 - c).abs() < 2e-7, "{z}");
        }
    }

    #[test]
    fn esf_derivatives_match_differences() {
        for &(d, w, s) in &[(0.3, 4.0, 0.7), (-2.1, 9.0, 0.5), (0.4, 0.01, 0.8), (1.0, 1.5, 1.2)] {
            let e = esf(d, w, s);
            let h = 1e-5;
            let num = [
                (esf(d + h, w, s)[0] - esf(d - h, w, s)[0]) / (2.0 * h),
                (esf(d, w + h, s)[0] - esf(d, w - h, s)[0]) / (2.0 * h),
                (esf(d, w, s + h)[0] - esf(d, w, s - h)[0]) / (2.0 * h),
            ];
            for k in 0..3 {
                if w < 0.05 * s && k == 1 {
                    continue;
                }
                assert!((e[k + 1] - num[k]).abs() < 1e-3, "{d} {w} {s} k={k}: {} vs {}", e[k + 1], num[k]);
            }
        }
    }

    /// A clipped, motion-blurred profile rendered from the model itself (two rows, one with a black ID
    /// cell behind the ring, one with a white) is fitted back to its edge from a start 1 px off (the
    /// centroid's bias there).
    #[test]
    fn recovers_clipped_blurred_edge() {
        let mut truth = start(45.0, 255.0, 9.0);
        truth[..NS].copy_from_slice(&[0.0, 9.0, 0.6, 45.0, 330.0, 255.0]);
        truth[NS] = 0.0;
        truth[NS + 1] = 1.0;
        let (h, s0) = (0.5, -6.0);
        let n = ((28.0 - s0) / h) as usize;
        let mut pr = SideProfile { s0, h, rows: vec![], kb: 0.75, kc: 0.625 };
        for (k, (b, bc)) in [(16.0, 24.0), (16.4, 24.6)].into_iter().enumerate() {
            let row = Row { y: vec![], b, bc };
            let y = (0..n).map(|j| model(&truth, &pr, &row, k, s0 + j as f64 * h).0).collect();
            pr.rows.push(Row { y, ..row });
        }
        let mut p0 = start(50.0, 250.0, 6.0);
        p0[0] = -1.0;
        let f = fit_side(&pr, p0, 80).expect("fit");
        assert!(f.p[0].abs() < 1e-3, "{:?}", f.p);
    }
}
