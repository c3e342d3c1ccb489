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
fn normal_cdf_pdf(z: f64) -> (f64, f64) {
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

/// One side's cross-profile: bin `j` holds the mean of the samples at `s = s0 + j·h` (px along the
/// inward normal from the current outer line), with its sample count as its weight; `b`, `bc`: where
/// the border's inner edge and the ring's inner edge are (px, from the geometry).
#[derive(Clone, Debug)]
pub(crate) struct SideProfile {
    pub s0: f64,
    pub h: f64,
    pub y: Vec<f64>,
    pub wt: Vec<f64>,
    pub b: f64,
    pub bc: f64,
    /// How far the inner edges move per unit of outer-edge move (1 − their depth in tag sides, the
    /// opposite side held): the border's width follows the edge being fitted.
    pub kb: f64,
    pub kc: f64,
}

/// The fitted model of one side: [e, w, σ, A, G, C, u] and the standard error of `e`.
#[derive(Clone, Copy, Debug)]
pub(crate) struct SideFit {
    pub p: [f64; 7],
    pub se_e: f64,
}

const NP: usize = 7;

/// The model's value at `s` and its gradient with respect to the parameters.
#[inline]
fn model(p: &[f64; NP], pr: &SideProfile, s: f64) -> (f64, [f64; NP]) {
    let [e, w, sg, a, g, c, u] = *p;
    let e1 = esf(s - e, w, sg);
    let e2 = esf(s - pr.b - pr.kb * e, w, sg);
    let e3 = esf(s - pr.bc - pr.kc * e, w, sg);
    let k = 1.0 - u;
    let x = 1.0 - e1[0] + e2[0] - k * e3[0];
    let v = a + g * x;
    let mut grad = [0.0; NP];
    if v >= c {
        grad[5] = 1.0;
        return (c, grad);
    }
    // ∂E(s − e)/∂e = −E'.
    grad[0] = g * (e1[1] - pr.kb * e2[1] + k * pr.kc * e3[1]);
    grad[1] = g * (-e1[2] + e2[2] - k * e3[2]);
    grad[2] = g * (-e1[3] + e2[3] - k * e3[3]);
    grad[3] = 1.0;
    grad[4] = x;
    grad[6] = g * e3[0];
    (v, grad)
}

fn cost(p: &[f64; NP], pr: &SideProfile) -> f64 {
    let mut c = 0.0;
    for (j, (&y, &wt)) in pr.y.iter().zip(&pr.wt).enumerate() {
        if wt > 0.0 {
            let (v, _) = model(p, pr, pr.s0 + j as f64 * pr.h);
            c += wt * (y - v) * (y - v);
        }
    }
    c
}

fn clamp_params(p: &mut [f64; NP]) {
    p[1] = p[1].abs();
    p[2] = p[2].clamp(0.2, 20.0);
    p[4] = p[4].max(1.0);
    p[6] = p[6].clamp(0.0, 1.0);
}

/// Fits the model to `pr` from the start `p0` (Levenberg–Marquardt, at most `iters` steps). `None` when
/// the fit does not converge to finite values.
pub(crate) fn fit_side(pr: &SideProfile, p0: [f64; NP], iters: usize) -> Option<SideFit> {
    use nalgebra::{SMatrix, SVector};
    let mut p = p0;
    clamp_params(&mut p);
    let mut cur = cost(&p, pr);
    let mut lambda = 1e-3;
    let n_bins = pr.wt.iter().filter(|&&w| w > 0.0).count();
    if n_bins <= NP + 2 {
        return None;
    }
    let mut jtj = SMatrix::<f64, NP, NP>::zeros();
    for _ in 0..iters {
        jtj = SMatrix::<f64, NP, NP>::zeros();
        let mut jtr = SVector::<f64, NP>::zeros();
        for (j, (&y, &wt)) in pr.y.iter().zip(&pr.wt).enumerate() {
            if wt <= 0.0 {
                continue;
            }
            let (v, gr) = model(&p, pr, pr.s0 + j as f64 * pr.h);
            let r = y - v;
            for a in 0..NP {
                if gr[a] == 0.0 {
                    continue;
                }
                jtr[a] += wt * gr[a] * r;
                for bb in a..NP {
                    jtj[(a, bb)] += wt * gr[a] * gr[bb];
                }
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
            // clipping, u when the ID edge is barely in the window) is held instead of thrown far off.
            let floor = 1e-4 * (0..NP).map(|a| jtj[(a, a)]).fold(0.0, f64::max);
            for a in 0..NP {
                m[(a, a)] += lambda * jtj[(a, a)].max(floor) + 1e-9 * (1.0 + jtj[(a, a)]);
            }
            let Some(step) = m.cholesky().map(|ch| ch.solve(&jtr)) else {
                if std::env::var("TS_DBG2").is_ok() {
                    eprintln!("cholesky failed {jtj}");
                }
                lambda *= 10.0;
                continue;
            };
            // A trust region: at most 1 px for the geometry and the blur, 0.25 for u, per step.
            let big =
                [step[0].abs(), step[1].abs(), step[2].abs(), 4.0 * step[6].abs()].into_iter().fold(0.0, f64::max);
            let scale = if big > 1.0 { 1.0 / big } else { 1.0 };
            let mut q = p;
            for a in 0..NP {
                q[a] += scale * step[a];
            }
            clamp_params(&mut q);
            let c = cost(&q, pr);
            if c.is_finite() && c <= cur {
                let done = (q[0] - p[0]).abs() < 1e-4 && cur - c <= 1e-9 * cur.max(1e-12);
                p = q;
                cur = c;
                lambda = (lambda / 3.0).max(1e-7);
                improved = true;
                if done {
                    return finish(p, cur, n_bins, &jtj);
                }
                break;
            }
            if std::env::var("TS_DBG2").is_ok() {
                eprintln!("reject lambda {lambda:e} cur {cur} trial {c} step {:?}", step.as_slice());
            }
            lambda *= 4.0;
        }
        if !improved {
            break;
        }
    }
    finish(p, cur, n_bins, &jtj)
}

fn finish(p: [f64; NP], cost: f64, n_bins: usize, jtj: &nalgebra::SMatrix<f64, NP, NP>) -> Option<SideFit> {
    if p.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let s2 = cost / (n_bins - NP) as f64;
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

    /// A clipped, motion-blurred profile rendered from the model itself is fitted back to its edge from a
    /// start 1 px off (the centroid's bias there).
    #[test]
    fn recovers_clipped_blurred_edge() {
        let truth = [0.0, 9.0, 0.6, 45.0, 330.0, 255.0, 0.3];
        let (b, bc) = (16.0, 24.0);
        let h = 0.25;
        let s0 = -6.0;
        let n = ((bc + 4.0 - s0) / h) as usize;
        let mut pr = SideProfile { s0, h, wt: vec![1.0; n], y: vec![], b, bc, kb: 0.75, kc: 0.625 };
        pr.y = (0..n).map(|j| model(&truth, &pr, s0 + j as f64 * h).0).collect();
        let f = fit_side(&pr, [-1.0, 6.0, 0.8, 50.0, 260.0, 250.0, 0.5], 60).expect("fit");
        assert!(f.p[0].abs() < 1e-3, "{:?}", f.p);
    }
}
