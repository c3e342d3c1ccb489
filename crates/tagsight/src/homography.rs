//! Plane-to-plane homographies (handout section 2, eq. 1–9), done carefully:
//!
//! * **4 points** ([`homography_4pt`]): the exact solution in closed form, as the map between two
//!   projective bases (no SVD), on Hartley-normalised points; ~50 ns.
//! * **N > 4 points** ([`estimate_homography`]): the normalised DLT (the right singular vector of the
//!   smallest singular value of A, handout eq. 8–9) as a start, then Levenberg–Marquardt on the
//!   geometric reprojection error Σ‖dst − H(src)‖² (in dst units).
//! * `normalize: false` is the handout literally: the DLT on raw coordinates (badly conditioned in
//!   pixel units; kept for comparison).
//! * Results are scaled so that H[2,2] = 1. If h33 ≈ 0 (the src origin maps to infinity, so h33 = 1 is
//!   impossible) H is instead scaled to unit Frobenius norm with its largest-magnitude entry positive.
//!
//! Degenerate input (fewer than 4 points, non-finite values, coincident points, 3 of 4 collinear, all
//! points collinear) is an [`Error::Degenerate`](crate::Error) naming the problem; nothing panics.

// `!(x > y)` is deliberate throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::error::{degenerate, Result};
use nalgebra::{DMatrix, Matrix3, SMatrix, SVector};
use rayon::prelude::*;

/// Options of [`estimate_homography`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct HomographyParams {
    /// Hartley's isotropic normalisation of both point sets before solving (default true). False is the
    /// handout's raw DLT.
    pub normalize: bool,
    /// N > 4: refine the DLT by Levenberg–Marquardt on the reprojection error (default true).
    pub refine: bool,
    /// Iteration limit of the refinement (default 50).
    pub max_iterations: usize,
}

impl Default for HomographyParams {
    fn default() -> Self {
        HomographyParams { normalize: true, refine: true, max_iterations: 50 }
    }
}

/// Applies H to a point: the Euclidean point of H [x, y, 1]ᵀ, or `None` when it maps to (or near)
/// infinity (|w| ≤ 1e-12) or the result is not finite. The one home of this map: the detector, the
/// tracker, the renderer and the bindings all call it.
#[inline]
pub fn apply(h: &Matrix3<f64>, p: [f64; 2]) -> Option<[f64; 2]> {
    let w = h[(2, 0)] * p[0] + h[(2, 1)] * p[1] + h[(2, 2)];
    if !(w.abs() > 1e-12) {
        return None;
    }
    let q =
        [(h[(0, 0)] * p[0] + h[(0, 1)] * p[1] + h[(0, 2)]) / w, (h[(1, 0)] * p[0] + h[(1, 1)] * p[1] + h[(1, 2)]) / w];
    (q[0].is_finite() && q[1].is_finite()).then_some(q)
}

/// [`apply`] without the checks, for inner loops whose points are known to map to finite points
/// (±inf/NaN when they do not).
#[inline]
pub(crate) fn apply_unchecked(h: &Matrix3<f64>, p: [f64; 2]) -> [f64; 2] {
    let w = h[(2, 0)] * p[0] + h[(2, 1)] * p[1] + h[(2, 2)];
    [(h[(0, 0)] * p[0] + h[(0, 1)] * p[1] + h[(0, 2)]) / w, (h[(1, 0)] * p[0] + h[(1, 1)] * p[1] + h[(1, 2)]) / w]
}

/// The unit tag square's corners in the order of the conventions: TL (0,0), TR (1,0), BR (1,1), BL (0,1).
pub const UNIT_SQUARE: [[f64; 2]; 4] = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];

/// The homography mapping the unit square ([`UNIT_SQUARE`]: TL, TR, BR, BL) onto the quad `q` (same
/// order), H[2,2] = 1, in closed form (Heckbert 1989: the square's projective map, no solve). `None`
/// for a degenerate quad (three corners collinear, non-finite corners, or a singular map). The one home
/// of the unit-square homography: every tag's H comes from here.
pub fn square_to_quad(q: &[[f64; 2]; 4]) -> Option<Matrix3<f64>> {
    let [[x0, y0], [x1, y1], [x2, y2], [x3, y3]] = *q;
    let sx = x0 - x1 + x2 - x3;
    let sy = y0 - y1 + y2 - y3;
    let (dx1, dx2, dy1, dy2) = (x1 - x2, x3 - x2, y1 - y2, y3 - y2);
    let den = dx1 * dy2 - dx2 * dy1;
    // Relative to the quad's extent, so the test does not depend on the units of the coordinates.
    let scale = (dx1.abs() + dx2.abs()) * (dy1.abs() + dy2.abs());
    if !(den.abs() > 1e-12 * scale.max(1e-300)) || !den.is_finite() {
        return None;
    }
    let g = (sx * dy2 - dx2 * sy) / den;
    let h = (dx1 * sy - sx * dy1) / den;
    let m = Matrix3::new(x1 - x0 + g * x1, x3 - x0 + h * x3, x0, y1 - y0 + g * y1, y3 - y0 + h * y3, y0, g, h, 1.0);
    (m.iter().all(|v| v.is_finite()) && m.determinant().abs() > 0.0).then_some(m)
}

/// The image of the unit square's corners under `h` (TL, TR, BR, BL), `None` if one maps to infinity.
pub fn quad_of(h: &Matrix3<f64>) -> Option<[[f64; 2]; 4]> {
    Some([apply(h, UNIT_SQUARE[0])?, apply(h, UNIT_SQUARE[1])?, apply(h, UNIT_SQUARE[2])?, apply(h, UNIT_SQUARE[3])?])
}

/// Hartley normalisation of a point set: `T` with T p = s (p − c), mean distance √2 from the origin.
#[derive(Debug, Clone, Copy)]
struct Norm {
    cx: f64,
    cy: f64,
    s: f64,
}

impl Norm {
    fn of(pts: &[[f64; 2]], what: &str) -> Result<Norm> {
        let n = pts.len() as f64;
        let (mut cx, mut cy) = (0.0, 0.0);
        for p in pts {
            cx += p[0];
            cy += p[1];
        }
        cx /= n;
        cy /= n;
        let mut d = 0.0;
        for p in pts {
            d += ((p[0] - cx).powi(2) + (p[1] - cy).powi(2)).sqrt();
        }
        d /= n;
        let scale = cx.abs().max(cy.abs()).max(d);
        if !(d > 1e-12 * scale) || !d.is_finite() {
            return degenerate(format!("{what} points all coincide"));
        }
        Ok(Norm { cx, cy, s: std::f64::consts::SQRT_2 / d })
    }
    fn identity() -> Norm {
        Norm { cx: 0.0, cy: 0.0, s: 1.0 }
    }
    #[inline]
    fn apply(&self, p: [f64; 2]) -> [f64; 2] {
        [(p[0] - self.cx) * self.s, (p[1] - self.cy) * self.s]
    }
    fn matrix(&self) -> Matrix3<f64> {
        Matrix3::new(self.s, 0.0, -self.s * self.cx, 0.0, self.s, -self.s * self.cy, 0.0, 0.0, 1.0)
    }
    /// T_self⁻¹ · hn · T_src without general matrix products (both T are a scale and a shift).
    #[inline]
    fn denormalize(&self, hn: &Matrix3<f64>, src: &Norm) -> Matrix3<f64> {
        // M = hn · T_src: columns 0 and 1 scaled by s, column 2 shifted.
        let mut m = *hn;
        for r in 0..3 {
            let (a, b) = (hn[(r, 0)] * src.s, hn[(r, 1)] * src.s);
            m[(r, 2)] = hn[(r, 2)] - a * src.cx - b * src.cy;
            m[(r, 0)] = a;
            m[(r, 1)] = b;
        }
        // T_self⁻¹ · M: rows 0 and 1 divided by s and shifted by the centre times row 2.
        let is = 1.0 / self.s;
        for c in 0..3 {
            let w = m[(2, c)];
            m[(0, c)] = m[(0, c)] * is + self.cx * w;
            m[(1, c)] = m[(1, c)] * is + self.cy * w;
        }
        m
    }
    fn inverse_matrix(&self) -> Matrix3<f64> {
        let is = 1.0 / self.s;
        Matrix3::new(is, 0.0, self.cx, 0.0, is, self.cy, 0.0, 0.0, 1.0)
    }
}

fn check_finite(pts: &[[f64; 2]], what: &str) -> Result<()> {
    for (i, p) in pts.iter().enumerate() {
        if !p[0].is_finite() || !p[1].is_finite() {
            return degenerate(format!("{what} point {i} is not finite ({}, {})", p[0], p[1]));
        }
    }
    Ok(())
}

fn check_coincident(pts: &[[f64; 2]], nrm: &Norm, what: &str) -> Result<()> {
    // In normalised units (mean distance √2) two points closer than 1e-9 are the same point.
    let n = pts.len();
    if n > 64 {
        return Ok(()); // the rank test of the DLT catches what matters; avoid O(N²) here
    }
    for i in 0..n {
        let a = nrm.apply(pts[i]);
        for j in i + 1..n {
            let b = nrm.apply(pts[j]);
            if ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() < 1e-9 {
                return degenerate(format!("{what} points {i} and {j} coincide"));
            }
        }
    }
    Ok(())
}

/// Twice the signed area of triangle (a, b, c).
#[inline]
fn cross3(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    (b[0] - a[0]) * (c[1] - a[1]) - (b[1] - a[1]) * (c[0] - a[0])
}

/// Relative collinearity threshold in normalised units (areas ~1 for a healthy quadrilateral).
const COLLINEAR_EPS: f64 = 1e-9;

/// Scales H so that H[2,2] = 1 (or unit norm if h33 ≈ 0, see the module doc).
fn finish(h: Matrix3<f64>) -> Result<Matrix3<f64>> {
    let nrm = h.norm();
    if !nrm.is_finite() || nrm == 0.0 {
        return degenerate("homography is not determined by these points (numerical failure)");
    }
    let h33 = h[(2, 2)];
    let out = if h33.abs() > 1e-12 * nrm {
        h / h33
    } else {
        let mut imax = 0;
        for i in 1..9 {
            if h[i].abs() > h[imax].abs() {
                imax = i;
            }
        }
        let s = if h[imax] < 0.0 { -1.0 } else { 1.0 };
        h * (s / nrm)
    };
    if out.iter().any(|v| !v.is_finite()) {
        return degenerate("homography is not determined by these points (numerical failure)");
    }
    Ok(out)
}

/// A rank-deficient H maps the plane to a line or a point. Checked on H between normalised point
/// sets, where a healthy H is well scaled.
fn check_nonsingular(hn: &Matrix3<f64>) -> Result<()> {
    let sc = hn.norm();
    if !(hn.determinant().abs() > 1e-12 * sc * sc * sc) {
        return degenerate("points are degenerate: the homography is singular (collinear points)");
    }
    Ok(())
}

/// The 4-point exact homography mapping `src[i]` to `dst[i]`, in closed form: H = M_dst M_src⁻¹ where
/// M maps the canonical projective basis to the 4 points. Both point sets are Hartley-normalised
/// first; the result has H[2,2] = 1. Errors: non-finite values, coincident points, 3 of 4 collinear.
pub fn homography_4pt(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Result<Matrix3<f64>> {
    check_finite(src, "src")?;
    check_finite(dst, "dst")?;
    let ns = Norm::of(src, "src")?;
    let nd = Norm::of(dst, "dst")?;
    let s: [[f64; 2]; 4] = [ns.apply(src[0]), ns.apply(src[1]), ns.apply(src[2]), ns.apply(src[3])];
    let d: [[f64; 2]; 4] = [nd.apply(dst[0]), nd.apply(dst[1]), nd.apply(dst[2]), nd.apply(dst[3])];
    let ms = basis(&s, &src[..], &ns, "src")?;
    let md = basis(&d, &dst[..], &nd, "dst")?;
    // H_n = M_d · M_s⁻¹ up to scale; M_s⁻¹ ∝ adj(M_s).
    let adj_s = adjugate(&ms);
    let hn = md * adj_s;
    check_nonsingular(&hn)?;
    finish(nd.denormalize(&hn, &ns))
}

/// The matrix [λ1 p1, λ2 p2, λ3 p3] (homogeneous columns) with Σλi pi = p4, up to scale; checks the
/// four triples for collinearity (their determinants are the λ's numerators).
#[inline]
fn basis(p: &[[f64; 2]; 4], raw: &[[f64; 2]], nrm: &Norm, what: &str) -> Result<Matrix3<f64>> {
    // Triangle areas of the 4 triples (in normalised units).
    let d123 = cross3(p[0], p[1], p[2]);
    let d423 = cross3(p[3], p[1], p[2]); // λ1 ∝ det[p4 p2 p3]
    let d143 = cross3(p[0], p[3], p[2]); // λ2 ∝ det[p1 p4 p3]
    let d124 = cross3(p[0], p[1], p[3]); // λ3 ∝ det[p1 p2 p4]
    let tri = [(d123, [0, 1, 2]), (d423, [1, 2, 3]), (d143, [0, 2, 3]), (d124, [0, 1, 3])];
    for (a, idx) in tri.iter() {
        if a.abs() < COLLINEAR_EPS || !a.is_finite() {
            check_coincident(raw, nrm, what)?;
            return degenerate(format!("{what} points {}, {} and {} are collinear", idx[0], idx[1], idx[2]));
        }
    }
    let l = [d423 / d123, d143 / d123, d124 / d123];
    Ok(Matrix3::new(
        l[0] * p[0][0],
        l[1] * p[1][0],
        l[2] * p[2][0],
        l[0] * p[0][1],
        l[1] * p[1][1],
        l[2] * p[2][1],
        l[0],
        l[1],
        l[2],
    ))
}

#[inline]
fn adjugate(m: &Matrix3<f64>) -> Matrix3<f64> {
    let c0 = m.column(0).into_owned();
    let c1 = m.column(1).into_owned();
    let c2 = m.column(2).into_owned();
    // adj(M) rows are the cross products of column pairs.
    let r0 = c1.cross(&c2);
    let r1 = c2.cross(&c0);
    let r2 = c0.cross(&c1);
    Matrix3::new(r0[0], r0[1], r0[2], r1[0], r1[1], r1[2], r2[0], r2[1], r2[2])
}

/// Validates a general point set for estimation and returns its normalisation.
fn check_set(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Result<()> {
    if src.len() != dst.len() {
        return degenerate(format!("src has {} points but dst has {}", src.len(), dst.len()));
    }
    if src.len() < 4 {
        return degenerate(format!("a homography needs at least 4 point pairs, got {}", src.len()));
    }
    check_finite(src, "src")?;
    check_finite(dst, "dst")?;
    Ok(())
}

/// Fails if all points of a set lie on one line (normalised units).
fn check_not_all_collinear(pts: &[[f64; 2]], nrm: &Norm, what: &str) -> Result<()> {
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for p in pts {
        let q = nrm.apply(*p);
        // The normalised set is centred.
        sxx += q[0] * q[0];
        sxy += q[0] * q[1];
        syy += q[1] * q[1];
    }
    let n = pts.len() as f64;
    let (a, b, c) = (sxx / n, sxy / n, syy / n);
    let disc = (((a - c) * 0.5).powi(2) + b * b).sqrt();
    let lmin = 0.5 * (a + c) - disc;
    if lmin < 1e-14 {
        return degenerate(format!("all {what} points are collinear"));
    }
    Ok(())
}

/// The DLT (handout eq. 5–9) on the given (possibly normalised) points: the right singular vector of
/// the smallest singular value of A, reshaped row-major. The 2N×9 matrix is padded with zero rows to
/// at least 9 rows so that the SVD has all nine right singular vectors.
fn dlt(src: &[[f64; 2]], dst: &[[f64; 2]], check_rank: bool) -> Result<Matrix3<f64>> {
    if check_rank {
        return dlt_normal(src, dst);
    }
    // Zero rows pad A to 9 rows so that the thin SVD has all nine right singular vectors.
    let a = dlt_padded(src, dst, 9);
    let svd = a.svd(false, true);
    let vt = match svd.v_t {
        Some(v) => v,
        None => return degenerate("homography is not determined by these points (SVD failed)"),
    };
    let sv = &svd.singular_values;
    let mut order: Vec<usize> = (0..sv.len()).collect();
    order.sort_by(|&i, &j| sv[i].partial_cmp(&sv[j]).unwrap_or(std::cmp::Ordering::Equal));
    let imin = order[0];
    // Rank test: the second smallest singular value must be clearly non-zero (else the solution is
    // not unique: fewer than 4 points in general position). Only meaningful on normalised points: the
    // raw matrix of pixel coordinates can be this ill-conditioned without being degenerate.
    let smax = sv[order[sv.len() - 1]];
    if check_rank && !(sv[order[1]] > 1e-12 * smax) {
        return degenerate("points do not determine a homography: fewer than 4 of them in general position (collinear or coincident points)");
    }
    let h = vt.row(imin);
    Ok(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]))
}

/// The DLT on Hartley-normalised points through the 9x9 matrix AᵀA (accumulated, no 2N×9 matrix):
/// its eigenvector of the smallest eigenvalue is A's right singular vector of the smallest singular
/// value. Squaring the condition number is harmless here: normalised, cond(A) is ~10.
fn dlt_normal(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Result<Matrix3<f64>> {
    let mut ata = SMatrix::<f64, 9, 9>::zeros();
    for (s, d) in src.iter().zip(dst) {
        let [r1, r2] = a_rows(*s, *d).map(SVector::<f64, 9>::from);
        ata.syger(1.0, &r1, &r1, 1.0);
        ata.syger(1.0, &r2, &r2, 1.0);
    }
    // syger fills the lower triangle only.
    for i in 0..9 {
        for j in i + 1..9 {
            ata[(i, j)] = ata[(j, i)];
        }
    }
    if ata.iter().any(|v| !v.is_finite()) {
        return degenerate("homography is not determined by these points (numerical failure)");
    }
    let eig = ata.symmetric_eigen();
    let ev = &eig.eigenvalues;
    let mut order: [usize; 9] = [0, 1, 2, 3, 4, 5, 6, 7, 8];
    order.sort_by(|&i, &j| ev[i].partial_cmp(&ev[j]).unwrap_or(std::cmp::Ordering::Equal));
    let lmax = ev[order[8]];
    // Rank test on σ² = eigenvalues: σ8/σ1 below 1e-7 means fewer than 4 points in general position.
    if !(ev[order[1]] > 1e-14 * lmax) {
        return degenerate("points do not determine a homography: fewer than 4 of them in general position (collinear or coincident points)");
    }
    let h = eig.eigenvectors.column(order[0]);
    Ok(Matrix3::new(h[0], h[1], h[2], h[3], h[4], h[5], h[6], h[7], h[8]))
}

/// Estimates the homography mapping `src[i]` to `dst[i]` from N >= 4 correspondences.
///
/// N = 4 with `normalize`: the exact closed form ([`homography_4pt`]). N > 4 (or `normalize: false`):
/// the DLT; with `refine`, then Levenberg–Marquardt on Σ‖dst − H(src)‖², started from the DLT and
/// never returning a worse cost than its start. H[2,2] = 1.
pub fn estimate_homography(src: &[[f64; 2]], dst: &[[f64; 2]], params: &HomographyParams) -> Result<Matrix3<f64>> {
    check_set(src, dst)?;
    if !params.normalize {
        // The handout literally: raw coordinates.
        let ns = Norm::of(src, "src")?;
        let nd = Norm::of(dst, "dst")?;
        check_coincident(src, &ns, "src")?;
        check_coincident(dst, &nd, "dst")?;
        if src.len() == 4 {
            check_triples(src, &ns, "src")?;
            check_triples(dst, &nd, "dst")?;
        } else {
            check_not_all_collinear(src, &ns, "src")?;
            check_not_all_collinear(dst, &nd, "dst")?;
        }
        let h = finish(dlt(src, dst, false)?)?;
        check_nonsingular(&(nd.matrix() * h * ns.inverse_matrix()))?;
        if params.refine && src.len() > 4 {
            return refine_homography(src, dst, &h, &Norm::identity(), &Norm::identity(), params.max_iterations);
        }
        return Ok(h);
    }
    if src.len() == 4 {
        let s = [src[0], src[1], src[2], src[3]];
        let d = [dst[0], dst[1], dst[2], dst[3]];
        return homography_4pt(&s, &d);
    }
    let ns = Norm::of(src, "src")?;
    let nd = Norm::of(dst, "dst")?;
    check_coincident(src, &ns, "src")?;
    check_coincident(dst, &nd, "dst")?;
    check_not_all_collinear(src, &ns, "src")?;
    check_not_all_collinear(dst, &nd, "dst")?;
    let sn: Vec<[f64; 2]> = src.iter().map(|&p| ns.apply(p)).collect();
    let dn: Vec<[f64; 2]> = dst.iter().map(|&p| nd.apply(p)).collect();
    let hn = finish(dlt(&sn, &dn, true)?)?;
    check_nonsingular(&hn)?;
    let hn = if params.refine { refine_normalized(&sn, &dn, &hn, params.max_iterations) } else { hn };
    finish(nd.inverse_matrix() * hn * ns.matrix())
}

fn check_triples(p: &[[f64; 2]], nrm: &Norm, what: &str) -> Result<()> {
    let q = [nrm.apply(p[0]), nrm.apply(p[1]), nrm.apply(p[2]), nrm.apply(p[3])];
    for idx in [[0, 1, 2], [1, 2, 3], [0, 2, 3], [0, 1, 3]] {
        if cross3(q[idx[0]], q[idx[1]], q[idx[2]]).abs() < COLLINEAR_EPS {
            return degenerate(format!("{what} points {}, {} and {} are collinear", idx[0], idx[1], idx[2]));
        }
    }
    Ok(())
}

/// Refines H (in the frames given by the normalisations) — wrapper used by the raw path.
fn refine_homography(
    src: &[[f64; 2]],
    dst: &[[f64; 2]],
    h: &Matrix3<f64>,
    ns: &Norm,
    nd: &Norm,
    iters: usize,
) -> Result<Matrix3<f64>> {
    let sn: Vec<[f64; 2]> = src.iter().map(|&p| ns.apply(p)).collect();
    let dn: Vec<[f64; 2]> = dst.iter().map(|&p| nd.apply(p)).collect();
    let hn = finish(nd.matrix() * h * ns.inverse_matrix())?;
    let hn = refine_normalized(&sn, &dn, &hn, iters);
    finish(nd.inverse_matrix() * hn * ns.matrix())
}

/// Sum of squared transfer errors Σ‖dst − H(src)‖².
pub fn transfer_error(h: &Matrix3<f64>, src: &[[f64; 2]], dst: &[[f64; 2]]) -> f64 {
    src.iter()
        .zip(dst)
        .map(|(s, d)| {
            let p = apply_unchecked(h, *s);
            (p[0] - d[0]).powi(2) + (p[1] - d[1]).powi(2)
        })
        .sum()
}

/// LM on the 8 free entries of a homography with h33 = 1, minimising Σ‖dst − H(src)‖². Isotropic
/// normalisation scales all dst residuals by the same factor, so the minimiser is that of the
/// pixel-unit problem. Returns `h` unchanged if h33 ≈ 0 or nothing improves.
fn refine_normalized(src: &[[f64; 2]], dst: &[[f64; 2]], h: &Matrix3<f64>, iters: usize) -> Matrix3<f64> {
    if h[(2, 2)].abs() < 1e-8 * h.norm() {
        return *h;
    }
    let h = h / h[(2, 2)];
    let x0 = SVector::<f64, 8>::from_iterator(h.iter().copied().take(8));
    // nalgebra stores column-major: x0 = [h11, h21, h31, h12, h22, h32, h13, h23].
    let to_h = |x: &SVector<f64, 8>| Matrix3::new(x[0], x[3], x[6], x[1], x[4], x[7], x[2], x[5], 1.0);
    let cost = |x: &SVector<f64, 8>| {
        let c = transfer_error(&to_h(x), src, dst);
        if c.is_finite() {
            Some(c)
        } else {
            None
        }
    };
    let lin = |x: &SVector<f64, 8>| {
        let hh = to_h(x);
        let mut jtj = SMatrix::<f64, 8, 8>::zeros();
        let mut jtr = SVector::<f64, 8>::zeros();
        let mut c = 0.0;
        for (s, d) in src.iter().zip(dst) {
            let (px, py) = (s[0], s[1]);
            let w = hh[(2, 0)] * px + hh[(2, 1)] * py + 1.0;
            if w.abs() < 1e-300 {
                return None;
            }
            let iw = 1.0 / w;
            let u = (hh[(0, 0)] * px + hh[(0, 1)] * py + hh[(0, 2)]) * iw;
            let v = (hh[(1, 0)] * px + hh[(1, 1)] * py + hh[(1, 2)]) * iw;
            let (eu, ev) = (u - d[0], v - d[1]);
            c += eu * eu + ev * ev;
            // Column-major parameter order: h11 h21 h31 h12 h22 h32 h13 h23.
            let ju = SVector::<f64, 8>::from([px * iw, 0.0, -u * px * iw, py * iw, 0.0, -u * py * iw, iw, 0.0]);
            let jv = SVector::<f64, 8>::from([0.0, px * iw, -v * px * iw, 0.0, py * iw, -v * py * iw, 0.0, iw]);
            jtj += ju * ju.transpose() + jv * jv.transpose();
            jtr += ju * eu + jv * ev;
        }
        if c.is_finite() {
            Some((c, jtj, jtr))
        } else {
            None
        }
    };
    let x = levenberg_marquardt(x0, lin, cost, |x, d| x + d, iters);
    to_h(&x)
}

/// A small dense Levenberg–Marquardt (Marquardt's diagonal scaling) over a state `S` with a `P`-dim
/// local parameterisation. `linearize(s)` returns (cost, JᵀJ, Jᵀe) for residuals e (cost = Σe²);
/// `cost(s)` the cost alone; `retract(s, δ)` the state moved by δ. Never returns a state with a higher
/// cost than the start.
pub(crate) fn levenberg_marquardt<S: Clone, const P: usize>(
    start: S,
    linearize: impl Fn(&S) -> Option<(f64, SMatrix<f64, P, P>, SVector<f64, P>)>,
    cost: impl Fn(&S) -> Option<f64>,
    retract: impl Fn(&S, &SVector<f64, P>) -> S,
    max_iterations: usize,
) -> S {
    let mut s = start;
    let Some((mut c, mut jtj, mut jtr)) = linearize(&s) else {
        return s;
    };
    let mut mu = 1e-3;
    let mut it = 0;
    while it < max_iterations {
        it += 1;
        if c <= 1e-30 || jtr.amax() <= 1e-15 * (1.0 + c) {
            break;
        }
        let mut improved = false;
        for _ in 0..12 {
            let mut a = jtj;
            for i in 0..P {
                a[(i, i)] += mu * jtj[(i, i)].max(1e-12);
            }
            let step = match a.cholesky() {
                Some(ch) => ch.solve(&(-jtr)),
                None => {
                    mu *= 10.0;
                    continue;
                }
            };
            if step.amax() < 1e-13 {
                return s; // converged: the step is below double precision of the parameters
            }
            let cand = retract(&s, &step);
            match cost(&cand) {
                Some(cc) if cc < c => {
                    let rel = (c - cc) / c.max(1e-300);
                    s = cand;
                    mu = (mu * 0.3).max(1e-12);
                    improved = true;
                    match linearize(&s) {
                        Some((c2, j2, r2)) => {
                            c = c2;
                            jtj = j2;
                            jtr = r2;
                        }
                        None => return s,
                    }
                    if rel < 1e-14 {
                        return s;
                    }
                    break;
                }
                Some(cc) if cc <= c * (1.0 + 1e-15) && mu < 1e-2 => {
                    return s; // an undamped step no longer changes the cost: at the minimum
                }
                _ => mu *= 10.0,
            }
        }
        if !improved {
            break;
        }
    }
    s
}

/// Many homographies at once, written straight into `out`: item b maps points `b*n_per .. (b+1)*n_per`
/// of `src` to the same points of `dst` (both flat `[x0, y0, x1, y1, …]`), and its H goes row-major into
/// `out[9*b .. 9*b + 9]` (NaN for an item that has none). Rayon-parallel over blocks of items, with no
/// allocation per item on the 4-point paths. Returns the first failed item (lowest index) and its
/// error, if any; a degenerate item does not stop the others. Shapes that do not fit (odd lengths,
/// `src`/`dst`/`out` disagreeing, `n_per` < 4) are one error.
pub fn estimate_homographies(
    src: &[f64],
    dst: &[f64],
    n_per: usize,
    params: &HomographyParams,
    out: &mut [f64],
) -> Result<Option<(usize, crate::Error)>> {
    if n_per < 4 {
        return degenerate(format!("a homography needs at least 4 point pairs, got {n_per}"));
    }
    let per = 2 * n_per;
    if src.len() != dst.len() || !src.len().is_multiple_of(per) || out.len() != src.len() / per * 9 {
        return degenerate(format!(
            "batch shapes do not match: src has {} values, dst {}, out {}, points per homography {n_per}",
            src.len(),
            dst.len(),
            out.len()
        ));
    }
    // Blocks large enough that rayon's scheduling is noise next to the work (4-point items take ~50 ns).
    let block = if n_per == 4 { 2048 } else { 32 };
    let p = *params;
    let first = out
        .par_chunks_mut(9 * block)
        .enumerate()
        .map(|(k, o)| {
            let mut first: Option<(usize, crate::Error)> = None;
            for (j, h_out) in o.chunks_exact_mut(9).enumerate() {
                let b = k * block + j;
                let (s, d) = (&src[b * per..(b + 1) * per], &dst[b * per..(b + 1) * per]);
                match one_of_batch(s, d, &p) {
                    Ok(h) => {
                        for r in 0..3 {
                            for c in 0..3 {
                                h_out[3 * r + c] = h[(r, c)];
                            }
                        }
                    }
                    Err(e) => {
                        h_out.fill(f64::NAN);
                        if first.is_none() {
                            first = Some((b, e));
                        }
                    }
                }
            }
            first
        })
        .reduce(|| None, |a, b| if a.is_some() { a } else { b });
    Ok(first)
}

/// One item of [`estimate_homographies`] from its flat coordinates.
#[inline]
fn one_of_batch(s: &[f64], d: &[f64], p: &HomographyParams) -> Result<Matrix3<f64>> {
    if s.len() == 8 {
        let q = |v: &[f64]| [[v[0], v[1]], [v[2], v[3]], [v[4], v[5]], [v[6], v[7]]];
        let (s4, d4) = (q(s), q(d));
        return if p.normalize { homography_4pt(&s4, &d4) } else { dlt_literal_4pt(&s4, &d4) };
    }
    let sp: Vec<[f64; 2]> = s.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    let dp: Vec<[f64; 2]> = d.chunks_exact(2).map(|c| [c[0], c[1]]).collect();
    estimate_homography(&sp, &dp, p)
}

/// The handout's DLT on raw coordinates for exactly 4 points, without the SVD: the 8x9 matrix A has
/// rank 8 for 4 points in general position, so its null vector — what the SVD's last right singular
/// vector is — is also the solution of the 8x8 system with one entry of h fixed. We fix h33 = 1 (LU with
/// partial pivoting, raw pixel coordinates as the handout has them) and fall back to the SVD when that
/// system is singular (h33 = 0: the src origin maps to infinity). Same checks as
/// [`estimate_homography`] with `normalize: false`.
pub fn dlt_literal_4pt(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Result<Matrix3<f64>> {
    check_finite(src, "src")?;
    check_finite(dst, "dst")?;
    let ns = Norm::of(src, "src")?;
    let nd = Norm::of(dst, "dst")?;
    check_coincident(src, &ns, "src")?;
    check_coincident(dst, &nd, "dst")?;
    check_triples(src, &ns, "src")?;
    check_triples(dst, &nd, "dst")?;
    let h = match solve_h33_one(src, dst) {
        Some(x) => Matrix3::new(x[0], x[1], x[2], x[3], x[4], x[5], x[6], x[7], 1.0),
        None => dlt(&src[..], &dst[..], false)?,
    };
    let h = finish(h)?;
    check_nonsingular(&(nd.matrix() * h * ns.inverse_matrix()))?;
    Ok(h)
}

/// The two rows of the handout's A (eq. 7) for the correspondence (x, y) → (u, v):
/// (x, y, 1, 0, 0, 0, −ux, −uy, −u) and (0, 0, 0, x, y, 1, −vx, −vy, −v). The one home of A.
#[inline]
fn a_rows(s: [f64; 2], d: [f64; 2]) -> [[f64; 9]; 2] {
    let (x, y, u, v) = (s[0], s[1], d[0], d[1]);
    [[x, y, 1.0, 0.0, 0.0, 0.0, -u * x, -u * y, -u], [0.0, 0.0, 0.0, x, y, 1.0, -v * x, -v * y, -v]]
}

/// The 8x8 system A[:, :8] h = −A[:, 8] (h33 = 1) by Gaussian elimination with partial pivoting on
/// the stack; `None` when a pivot vanishes next to the row scale (h33 = 0, or degenerate points).
fn solve_h33_one(src: &[[f64; 2]; 4], dst: &[[f64; 2]; 4]) -> Option<[f64; 8]> {
    let mut m = [[0.0f64; 9]; 8];
    for i in 0..4 {
        let [r0, r1] = a_rows(src[i], dst[i]);
        m[2 * i] = r0;
        m[2 * i + 1] = r1;
    }
    let scale = m.iter().flatten().fold(0.0f64, |a, v| a.max(v.abs()));
    for col in 0..8 {
        let mut piv = col;
        for r in col + 1..8 {
            if m[r][col].abs() > m[piv][col].abs() {
                piv = r;
            }
        }
        if !(m[piv][col].abs() > 1e-14 * scale) {
            return None;
        }
        m.swap(col, piv);
        let inv = 1.0 / m[col][col];
        for r in col + 1..8 {
            let f = m[r][col] * inv;
            let pivot_row = m[col];
            for c in col..9 {
                m[r][c] -= f * pivot_row[c];
            }
        }
    }
    // Back substitution; column 8 holds A's last column, so h_i = −(m[i][8] + Σ m[i][j] h_j) / m[i][i].
    let mut h = [0.0f64; 8];
    for i in (0..8).rev() {
        let mut acc = m[i][8];
        for j in i + 1..8 {
            acc += m[i][j] * h[j];
        }
        h[i] = -acc / m[i][i];
    }
    h.iter().all(|v| v.is_finite()).then_some(h)
}

/// A with at least `rows` rows (zero rows below the 2N of the correspondences).
fn dlt_padded(src: &[[f64; 2]], dst: &[[f64; 2]], rows: usize) -> DMatrix<f64> {
    let mut a = DMatrix::<f64>::zeros(rows.max(2 * src.len()), 9);
    for (i, (s, d)) in src.iter().zip(dst).enumerate() {
        for (k, row) in a_rows(*s, *d).iter().enumerate() {
            for c in 0..9 {
                a[(2 * i + k, c)] = row[c];
            }
        }
    }
    a
}

/// The handout's DLT matrix A (eq. 7) for N correspondences, 2N x 9 row-major: the rows the SVD of
/// the DLT works on (public for teaching and for tests of conditioning).
pub fn dlt_matrix(src: &[[f64; 2]], dst: &[[f64; 2]]) -> Result<DMatrix<f64>> {
    if src.len() != dst.len() {
        return degenerate(format!("src has {} points but dst has {}", src.len(), dst.len()));
    }
    Ok(dlt_padded(src, dst, 2 * src.len()))
}

/// Hartley's isotropic normalisation of a point set (centroid to the origin, mean distance √2): the
/// normalised points and the 3x3 matrix T that maps the originals to them.
pub fn hartley_normalize(pts: &[[f64; 2]]) -> Result<(Vec<[f64; 2]>, Matrix3<f64>)> {
    check_finite(pts, "points")?;
    if pts.is_empty() {
        return degenerate("no points to normalise");
    }
    let n = Norm::of(pts, "points")?;
    Ok((pts.iter().map(|&p| n.apply(p)).collect(), n.matrix()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h_true() -> Matrix3<f64> {
        Matrix3::new(120.0, 15.0, 640.0, -8.0, 130.0, 360.0, 0.02, -0.03, 1.0)
    }
    fn square() -> [[f64; 2]; 4] {
        [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]]
    }
    fn map4(h: &Matrix3<f64>, s: &[[f64; 2]; 4]) -> [[f64; 2]; 4] {
        [apply_unchecked(h, s[0]), apply_unchecked(h, s[1]), apply_unchecked(h, s[2]), apply_unchecked(h, s[3])]
    }

    use crate::testutil::Rng;

    #[test]
    fn four_point_exact() {
        let h = h_true();
        let d = map4(&h, &square());
        let e = homography_4pt(&square(), &d).unwrap();
        assert!((e - h).abs().max() < 1e-9 * h.abs().max(), "{e} vs {h}");
        assert_eq!(e[(2, 2)], 1.0);
        // Same through the general entry point, and the raw DLT (handout) agrees on exact data.
        let e2 = estimate_homography(&square(), &d, &HomographyParams::default()).unwrap();
        assert!((e2 - h).abs().max() < 1e-9 * h.abs().max());
        let raw =
            estimate_homography(&square(), &d, &HomographyParams { normalize: false, ..Default::default() }).unwrap();
        assert!((raw - h).abs().max() < 1e-6 * h.abs().max());
    }

    #[test]
    fn many_points_exact_and_noisy() {
        let h = h_true();
        let mut rng = Rng(12345);
        let src: Vec<[f64; 2]> = (0..30).map(|_| [rng.uniform() * 2.0 - 0.5, rng.uniform() * 2.0 - 0.5]).collect();
        let dst: Vec<[f64; 2]> = src.iter().map(|&p| apply_unchecked(&h, p)).collect();
        let e = estimate_homography(&src, &dst, &HomographyParams::default()).unwrap();
        assert!(transfer_error(&e, &src, &dst) < 1e-16);
        let noisy: Vec<[f64; 2]> = dst.iter().map(|p| [p[0] + rng.normal(), p[1] + rng.normal()]).collect();
        let dlt_only =
            estimate_homography(&src, &noisy, &HomographyParams { refine: false, ..Default::default() }).unwrap();
        let lm = estimate_homography(&src, &noisy, &HomographyParams::default()).unwrap();
        let (c0, c1) = (transfer_error(&dlt_only, &src, &noisy), transfer_error(&lm, &src, &noisy));
        assert!(c1 <= c0, "LM {c1} worse than DLT {c0}");
        // The minimum: the gradient vanishes (a small step in any entry does not decrease the cost).
        for i in 0..8 {
            for s in [-1.0, 1.0] {
                let mut hh = lm;
                hh[i] += s * 1e-7 * lm[i].abs().max(1e-6);
                assert!(transfer_error(&hh, &src, &noisy) >= c1 * (1.0 - 1e-9));
            }
        }
    }

    #[test]
    fn scale_and_order_invariance() {
        let h = h_true();
        let d = map4(&h, &square());
        let a = homography_4pt(&square(), &d).unwrap();
        // Point order: a permutation of the correspondences gives the same H.
        let perm = [2, 0, 3, 1];
        let sp = [square()[perm[0]], square()[perm[1]], square()[perm[2]], square()[perm[3]]];
        let dp = [d[perm[0]], d[perm[1]], d[perm[2]], d[perm[3]]];
        let b = homography_4pt(&sp, &dp).unwrap();
        assert!((a - b).abs().max() < 1e-9 * a.abs().max());
        // Inverse: dst → src gives H⁻¹.
        let inv = homography_4pt(&d, &square()).unwrap();
        let prod = inv * a;
        assert!((prod / prod[(2, 2)] - Matrix3::identity()).abs().max() < 1e-9);
    }

    #[test]
    fn h33_zero_is_handled() {
        // A homography with h33 = 0: the src origin maps to infinity.
        let h = Matrix3::new(1.0, 0.2, 3.0, 0.1, 1.0, 2.0, 0.5, 0.5, 0.0);
        let src = [[1.0, 0.0], [2.0, 0.5], [1.5, 2.0], [0.3, 1.0]];
        let d = map4(&h, &src);
        let e = homography_4pt(&src, &d).unwrap();
        assert!((e.norm() - 1.0).abs() < 1e-12);
        let hn = h / h.norm();
        assert!((e - hn).abs().max() < 1e-9, "{e} vs {hn}");
        for p in src.iter() {
            let (q, r) = (apply_unchecked(&e, *p), apply_unchecked(&h, *p));
            assert!((q[0] - r[0]).abs() < 1e-9 && (q[1] - r[1]).abs() < 1e-9);
        }
    }

    #[test]
    fn degenerate_inputs() {
        let sq = square();
        let d = map4(&h_true(), &sq);
        let msg = |r: Result<Matrix3<f64>>| r.unwrap_err().to_string();
        let col = [[0.0, 0.0], [1.0, 1.0], [2.0, 2.0], [0.0, 1.0]];
        assert!(msg(homography_4pt(&col, &d)).contains("src points 0, 1 and 2 are collinear"));
        assert!(msg(homography_4pt(&sq, &col)).contains("dst points 0, 1 and 2 are collinear"));
        let coin = [[0.0, 0.0], [0.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
        assert!(msg(homography_4pt(&coin, &d)).contains("src points 0 and 1 coincide"));
        let same = [[3.0, 3.0]; 4];
        assert!(msg(homography_4pt(&same, &d)).contains("src points all coincide"));
        let mut nan = sq;
        nan[2][1] = f64::NAN;
        assert!(msg(homography_4pt(&nan, &d)).contains("src point 2 is not finite"));
        let p = HomographyParams::default();
        assert!(msg(estimate_homography(&sq[..3], &d[..3], &p)).contains("at least 4 point pairs, got 3"));
        assert!(msg(estimate_homography(&sq, &d[..3], &p)).contains("src has 4 points but dst has 3"));
        let line: Vec<[f64; 2]> = (0..6).map(|i| [i as f64, 2.0 * i as f64 + 1.0]).collect();
        let dl: Vec<[f64; 2]> = (0..6).map(|i| [i as f64, (i * i) as f64]).collect();
        assert!(msg(estimate_homography(&line, &dl, &p)).contains("all src points are collinear"));
        // 5 points where 4 coincide: rank test.
        let s5 = [[0.0, 0.0], [1.0, 0.0], [1.0, 0.0], [1.0, 0.0], [0.0, 1.0]];
        assert!(msg(estimate_homography(&s5, &s5, &p)).contains("coincide"));
        let raw = HomographyParams { normalize: false, ..p };
        assert!(msg(estimate_homography(&col, &d, &raw)).contains("collinear"));
    }

    #[test]
    fn batch_matches_single_and_reports_per_item() {
        let mut rng = Rng(99);
        let mut src = Vec::new();
        let mut dst = Vec::new();
        for _ in 0..2000 {
            let h = Matrix3::new(
                100.0 + rng.uniform() * 50.0,
                rng.uniform() * 10.0,
                300.0,
                rng.uniform() * 10.0,
                100.0 + rng.uniform() * 50.0,
                200.0,
                rng.uniform() * 0.01,
                rng.uniform() * 0.01,
                1.0,
            );
            let d = map4(&h, &square());
            src.extend_from_slice(&square());
            dst.extend_from_slice(&d);
        }
        // Make item 7 degenerate.
        dst[7 * 4 + 1] = dst[7 * 4];
        let flat = |v: &[[f64; 2]]| v.iter().flat_map(|p| [p[0], p[1]]).collect::<Vec<f64>>();
        let (fs, fd) = (flat(&src), flat(&dst));
        let mut out = vec![0.0; 2000 * 9];
        let first = estimate_homographies(&fs, &fd, 4, &HomographyParams::default(), &mut out).unwrap();
        for b in 0..2000 {
            let s = [src[4 * b], src[4 * b + 1], src[4 * b + 2], src[4 * b + 3]];
            let d = [dst[4 * b], dst[4 * b + 1], dst[4 * b + 2], dst[4 * b + 3]];
            let o = &out[9 * b..9 * b + 9];
            match homography_4pt(&s, &d) {
                Ok(h) => assert!((0..9).all(|i| o[i] == h[(i / 3, i % 3)]), "item {b}"),
                Err(_) => assert!(o.iter().all(|v| v.is_nan()) && b == 7),
            }
        }
        let (b, e) = first.expect("item 7 is degenerate");
        assert_eq!(b, 7);
        assert!(e.to_string().contains("coincide"), "{e}");
        let mut short = vec![0.0; 9];
        let bad = estimate_homographies(&fs[..10], &fd[..10], 4, &HomographyParams::default(), &mut short);
        assert!(bad.unwrap_err().to_string().contains("batch shapes do not match"));
        // The literal (raw-coordinate) path agrees with the normalised one on exact data.
        let raw = HomographyParams { normalize: false, ..Default::default() };
        let mut out_raw = vec![0.0; 2000 * 9];
        estimate_homographies(&fs, &fd, 4, &raw, &mut out_raw).unwrap();
        for b in (0..2000).filter(|&b| b != 7) {
            let (h, r) = (&out[9 * b..9 * b + 9], &out_raw[9 * b..9 * b + 9]);
            let scale = h.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(h.iter().zip(r).all(|(a, c)| (a - c).abs() < 1e-6 * scale), "item {b}: {h:?} vs {r:?}");
        }
    }

    #[test]
    fn literal_4pt_matches_the_svd_and_handles_h33_zero() {
        // On exact data the LU null vector is the SVD's (the handout's method) up to scale.
        let h = h_true();
        let d = map4(&h, &square());
        let lu = dlt_literal_4pt(&square(), &d).unwrap();
        let svd = finish(dlt(&square(), &d, false).unwrap()).unwrap();
        assert!((lu - svd).abs().max() < 1e-9 * h.abs().max(), "{lu} vs {svd}");
        // h33 = 0: the src origin maps to infinity; fixing h33 = 1 is impossible, the SVD takes over.
        let h0 = Matrix3::new(1.0, 0.0, 1.0, 0.0, 1.0, 1.0, 1.0, 1.0, 0.0);
        let src = [[0.5, 0.5], [2.0, 0.5], [2.0, 2.0], [0.5, 2.0]];
        let dst = map4(&h0, &src);
        let e = dlt_literal_4pt(&src, &dst).unwrap();
        for p in src {
            let (a, b) = (apply_unchecked(&e, p), apply_unchecked(&h0, p));
            assert!((a[0] - b[0]).abs() < 1e-9 && (a[1] - b[1]).abs() < 1e-9);
        }
        // The same degeneracy checks as the general path.
        let mut col = square();
        col[2] = [2.0, 0.0];
        assert!(dlt_literal_4pt(&col, &d).unwrap_err().to_string().contains("collinear"));
    }

    #[test]
    fn dlt_matrix_is_the_handouts_a() {
        let a = dlt_matrix(&[[2.0, 3.0]], &[[5.0, 7.0]]).unwrap();
        assert_eq!(a.nrows(), 2);
        let want = [2.0, 3.0, 1.0, 0.0, 0.0, 0.0, -10.0, -15.0, -5.0, 0.0, 0.0, 0.0, 2.0, 3.0, 1.0, -14.0, -21.0, -7.0];
        assert!((0..18).all(|i| a[(i / 9, i % 9)] == want[i]));
        let (n, t) = hartley_normalize(&[[0.0, 0.0], [2.0, 0.0], [2.0, 2.0], [0.0, 2.0]]).unwrap();
        let mean: f64 = n.iter().map(|p| (p[0] * p[0] + p[1] * p[1]).sqrt()).sum::<f64>() / 4.0;
        assert!((mean - std::f64::consts::SQRT_2).abs() < 1e-12);
        assert!((apply_unchecked(&t, [2.0, 2.0])[0] - n[2][0]).abs() < 1e-12);
    }

    #[test]
    fn raw_dlt_worse_conditioned_in_pixels() {
        // Pixel-scale points with noise: the raw DLT's transfer error is not better than the normalised.
        let h = h_true();
        let mut rng = Rng(7);
        let src: Vec<[f64; 2]> = (0..20).map(|_| [rng.uniform() * 1000.0, rng.uniform() * 1000.0]).collect();
        let hs = h * Matrix3::new(0.001, 0.0, 0.0, 0.0, 0.001, 0.0, 0.0, 0.0, 1.0);
        let dst: Vec<[f64; 2]> = src
            .iter()
            .map(|&p| {
                let q = apply_unchecked(&hs, p);
                [q[0] + 0.5 * rng.normal(), q[1] + 0.5 * rng.normal()]
            })
            .collect();
        let nr = HomographyParams { refine: false, ..Default::default() };
        let raw =
            estimate_homography(&src, &dst, &HomographyParams { normalize: false, refine: false, max_iterations: 0 })
                .unwrap();
        let nrm = estimate_homography(&src, &dst, &nr).unwrap();
        assert!(transfer_error(&raw, &src, &dst) > transfer_error(&nrm, &src, &dst));
    }
}
