//! The pinhole camera of the handout (eq. 10–11, P = K[R|t]) with OpenCV's lens distortion model,
//! and rotation vectors (Rodrigues), compatible with `cv2.Rodrigues` / `cv2.projectPoints`.
//!
//! Frames: a world point `p` maps to camera coordinates `Xc = R p + t`; the camera looks along +z,
//! image x right, y down, pixel origin at the centre of the top-left pixel (OpenCV's convention).

// `!(x > y)` is deliberate throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::error::{degenerate, Result};
use nalgebra::{Matrix2, Matrix2x3, Matrix3, Matrix3x4, Vector2, Vector3};

/// OpenCV's distortion model (k1, k2, p1, p2, k3): radial `1 + k1 r² + k2 r⁴ + k3 r⁶` and tangential
/// terms, applied to normalised image coordinates (x/z, y/z).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Distortion {
    /// Radial coefficient of r².
    pub k1: f64,
    /// Radial coefficient of r⁴.
    pub k2: f64,
    /// First tangential coefficient.
    pub p1: f64,
    /// Second tangential coefficient.
    pub p2: f64,
    /// Radial coefficient of r⁶.
    pub k3: f64,
}

impl Distortion {
    /// From OpenCV's coefficient order `[k1, k2, p1, p2, k3]`.
    pub fn from_coeffs(c: [f64; 5]) -> Distortion {
        Distortion { k1: c[0], k2: c[1], p1: c[2], p2: c[3], k3: c[4] }
    }

    /// From a coefficient list as OpenCV gives it: `[k1, k2, p1, p2]` or `[k1, k2, p1, p2, k3]`; a longer
    /// list (OpenCV's rational, thin-prism and tilted models: 8, 12 or 14) is accepted only when every
    /// coefficient past the fifth is zero. `None` for all zeros (no distortion). The one validation of
    /// distortion coefficients: the bindings and every Python entry point call it.
    pub fn from_slice(c: &[f64]) -> Result<Option<Distortion>> {
        let n = c.len();
        if n < 4 || (n > 5 && c[5..].iter().any(|&v| v != 0.0)) {
            return degenerate(format!(
                "dist must hold OpenCV's (k1, k2, p1, p2[, k3]): 4 or 5 coefficients, got {n}{}",
                if n > 5 { " (the rational, thin-prism and tilted models are not supported)" } else { "" }
            ));
        }
        if let Some(v) = c.iter().find(|v| !v.is_finite()) {
            return degenerate(format!("dist coefficients must be finite, got {v}"));
        }
        let d = Distortion::from_coeffs([c[0], c[1], c[2], c[3], if n > 4 { c[4] } else { 0.0 }]);
        Ok((!d.is_zero()).then_some(d))
    }

    /// `[k1, k2, p1, p2, k3]`.
    pub fn coeffs(&self) -> [f64; 5] {
        [self.k1, self.k2, self.p1, self.p2, self.k3]
    }

    /// True when all coefficients are zero (no distortion).
    pub fn is_zero(&self) -> bool {
        self.coeffs().iter().all(|&c| c == 0.0)
    }

    /// Distorts a normalised point (x, y) → (xd, yd).
    #[inline]
    pub fn distort(&self, x: f64, y: f64) -> [f64; 2] {
        let r2 = x * x + y * y;
        let f = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        [
            x * f + 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x),
            y * f + self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y,
        ]
    }

    /// The distorted point and the 2x2 Jacobian d(xd, yd)/d(x, y).
    #[inline]
    pub fn distort_with_jacobian(&self, x: f64, y: f64) -> ([f64; 2], Matrix2<f64>) {
        let r2 = x * x + y * y;
        let f = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
        let df = self.k1 + r2 * (2.0 * self.k2 + 3.0 * self.k3 * r2);
        let d = self.distort(x, y);
        let j = Matrix2::new(
            f + 2.0 * x * x * df + 2.0 * self.p1 * y + 6.0 * self.p2 * x,
            2.0 * x * y * df + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            2.0 * x * y * df + 2.0 * self.p1 * x + 2.0 * self.p2 * y,
            f + 2.0 * y * y * df + 6.0 * self.p1 * y + 2.0 * self.p2 * x,
        );
        (d, j)
    }

    /// Inverts [`Distortion::distort`]: the normalised point whose distortion is (xd, yd). Newton's
    /// method from (xd, yd), with a fixed-point fallback (OpenCV's scheme) if a Newton step does not
    /// reduce the residual. Returns the best estimate found.
    pub fn undistort(&self, xd: f64, yd: f64) -> [f64; 2] {
        if self.is_zero() || !xd.is_finite() || !yd.is_finite() {
            return [xd, yd];
        }
        let resid = |p: [f64; 2]| {
            let d = self.distort(p[0], p[1]);
            [d[0] - xd, d[1] - yd]
        };
        let norm = |r: [f64; 2]| (r[0] * r[0] + r[1] * r[1]).sqrt();
        let mut p = [xd, yd];
        let mut r = resid(p);
        let mut rn = norm(r);
        for _ in 0..50 {
            if rn < 1e-15 {
                break;
            }
            let (_, j) = self.distort_with_jacobian(p[0], p[1]);
            let mut next = None;
            if let Some(ji) = j.try_inverse() {
                let step = ji * Vector2::new(r[0], r[1]);
                let q = [p[0] - step[0], p[1] - step[1]];
                let rq = resid(q);
                if norm(rq) < rn {
                    next = Some((q, rq));
                }
            }
            if next.is_none() {
                // Fixed-point step: x = (xd - tangential(x)) / radial(x).
                let (x, y) = (p[0], p[1]);
                let r2 = x * x + y * y;
                let f = 1.0 + r2 * (self.k1 + r2 * (self.k2 + r2 * self.k3));
                let dx = 2.0 * self.p1 * x * y + self.p2 * (r2 + 2.0 * x * x);
                let dy = self.p1 * (r2 + 2.0 * y * y) + 2.0 * self.p2 * x * y;
                if f.abs() > 1e-12 {
                    let q = [(xd - dx) / f, (yd - dy) / f];
                    let rq = resid(q);
                    if norm(rq) < rn {
                        next = Some((q, rq));
                    }
                }
            }
            match next {
                Some((q, rq)) => {
                    p = q;
                    r = rq;
                    rn = norm(r);
                }
                None => break,
            }
        }
        p
    }
}

/// A calibrated camera: intrinsic matrix K (upper triangular, K[2,2] = 1, skew allowed) and optional
/// lens distortion.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// Intrinsic matrix, K[2,2] = 1.
    pub k: Matrix3<f64>,
    /// Lens distortion (`None`: a pinhole).
    pub dist: Option<Distortion>,
}

/// Checks that K is a usable intrinsic matrix and returns it scaled so that K[2,2] = 1.
pub fn validate_k(k: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    if k.iter().any(|v| !v.is_finite()) {
        return degenerate("camera matrix K has non-finite entries");
    }
    let scale = k.abs().max();
    if !(k[(2, 2)] > 0.0) {
        return degenerate(format!("camera matrix K must have K[2,2] = 1 (got {})", k[(2, 2)]));
    }
    let tol = 1e-9 * scale.max(1.0);
    if k[(1, 0)].abs() > tol || k[(2, 0)].abs() > tol || k[(2, 1)].abs() > tol {
        return degenerate(format!(
            "camera matrix K must be upper triangular (K[1,0], K[2,0], K[2,1] = {}, {}, {}; expected 0)",
            k[(1, 0)],
            k[(2, 0)],
            k[(2, 1)]
        ));
    }
    let mut kk = *k / k[(2, 2)];
    kk[(1, 0)] = 0.0;
    kk[(2, 0)] = 0.0;
    kk[(2, 1)] = 0.0;
    kk[(2, 2)] = 1.0;
    if !(kk[(0, 0)] > 0.0) || !(kk[(1, 1)] > 0.0) {
        return degenerate(format!(
            "camera matrix K is singular or mirrored: focal lengths fx = {}, fy = {} must be > 0",
            kk[(0, 0)],
            kk[(1, 1)]
        ));
    }
    let fmax = kk[(0, 0)].max(kk[(1, 1)]);
    if kk[(0, 0)] < 1e-12 * fmax.max(1.0) || kk[(1, 1)] < 1e-12 * fmax.max(1.0) {
        return degenerate("camera matrix K is numerically singular (fx or fy ≈ 0)");
    }
    Ok(kk)
}

impl Camera {
    /// Validates K (finite, upper triangular, fx, fy > 0, K[2,2] > 0 — K is rescaled so K[2,2] = 1;
    /// skew allowed) and the distortion coefficients (finite). All-zero distortion is stored as `None`.
    pub fn new(k: Matrix3<f64>, dist: Option<Distortion>) -> Result<Camera> {
        let k = validate_k(&k)?;
        if let Some(d) = &dist {
            if d.coeffs().iter().any(|c| !c.is_finite()) {
                return degenerate("dist coefficients must be finite");
            }
        }
        let dist = dist.filter(|d| !d.is_zero());
        Ok(Camera { k, dist })
    }

    /// A guess of the camera for an unknown one, from the image size: f = 0.9·max(width, height) px
    /// (about a 58° horizontal field of view for a landscape frame, typical of phones and webcams), the
    /// principal point at the image centre ((w−1)/2, (h−1)/2 with pixel centres at integers), no skew,
    /// no distortion. The one home of the default camera (the AR pipeline without `--camera`, the
    /// synthetic presets).
    pub fn guess(width: usize, height: usize) -> Result<Camera> {
        if width == 0 || height == 0 {
            return crate::error::invalid(format!("cannot guess a camera for a {width}x{height} image"));
        }
        let f = 0.9 * width.max(height) as f64;
        let (cx, cy) = ((width as f64 - 1.0) / 2.0, (height as f64 - 1.0) / 2.0);
        Camera::new(Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0), None)
    }

    /// Parses a camera given as text: `"fx,fy,cx,cy"`, `"fx,fy,cx,cy,skew"` or the 9 entries of K row by
    /// row (commas, semicolons or white space between numbers). The one parser of camera specs (files are
    /// read by the Python package, which passes their K and dist to [`Camera::new`]).
    pub fn from_spec(spec: &str) -> Result<Camera> {
        let parts: Vec<&str> =
            spec.split(|c: char| c == ',' || c == ';' || c.is_whitespace()).filter(|p| !p.is_empty()).collect();
        let vals: Vec<f64> = match parts.iter().map(|p| p.parse::<f64>()).collect::<std::result::Result<_, _>>() {
            Ok(v) => v,
            Err(_) => {
                return crate::error::invalid(format!(
                    "camera {spec:?}: expected 'fx,fy,cx,cy' (4 numbers, optionally a 5th: skew) or a camera file"
                ))
            }
        };
        let k = match vals.len() {
            4 | 5 => Matrix3::new(vals[0], *vals.get(4).unwrap_or(&0.0), vals[2], 0.0, vals[1], vals[3], 0.0, 0.0, 1.0),
            9 => Matrix3::from_row_slice(&vals),
            n => {
                return crate::error::invalid(format!(
                    "camera {spec:?}: expected 4 numbers fx,fy,cx,cy (or 5 with skew, or 9: K row by row), got {n}"
                ))
            }
        };
        Camera::new(k, None).map_err(|e| match e {
            crate::Error::Degenerate(m) => crate::Error::Degenerate(format!("camera {spec:?}: {m}")),
            other => other,
        })
    }

    #[inline]
    /// Focal length along x, pixels.
    pub fn fx(&self) -> f64 {
        self.k[(0, 0)]
    }
    #[inline]
    /// Focal length along y, pixels.
    pub fn fy(&self) -> f64 {
        self.k[(1, 1)]
    }

    /// Normalised (distorted) coordinates → pixel: K [x, y, 1]ᵀ.
    #[inline]
    pub fn to_pixel(&self, x: f64, y: f64) -> [f64; 2] {
        let k = &self.k;
        [k[(0, 0)] * x + k[(0, 1)] * y + k[(0, 2)], k[(1, 1)] * y + k[(1, 2)]]
    }

    /// Pixel → normalised coordinates: K⁻¹ [u, v, 1]ᵀ (no undistortion).
    #[inline]
    pub fn to_normalized(&self, p: [f64; 2]) -> [f64; 2] {
        let k = &self.k;
        let y = (p[1] - k[(1, 2)]) / k[(1, 1)];
        let x = (p[0] - k[(0, 2)] - k[(0, 1)] * y) / k[(0, 0)];
        [x, y]
    }

    /// Projects a point given in camera coordinates. Points at or behind the camera plane (z <= 0)
    /// project to NaN.
    #[inline]
    pub fn project_camera_point(&self, xc: &Vector3<f64>) -> [f64; 2] {
        if !(xc[2] > 0.0) {
            return [f64::NAN, f64::NAN];
        }
        let (x, y) = (xc[0] / xc[2], xc[1] / xc[2]);
        let [xd, yd] = match &self.dist {
            Some(d) => d.distort(x, y),
            None => [x, y],
        };
        self.to_pixel(xd, yd)
    }

    /// The projection of a camera-frame point and its 2x3 Jacobian d(pixel)/d(Xc). `None` for z <= 0.
    pub fn project_camera_point_with_jacobian(&self, xc: &Vector3<f64>) -> Option<([f64; 2], Matrix2x3<f64>)> {
        if !(xc[2] > 0.0) {
            return None;
        }
        let iz = 1.0 / xc[2];
        let (x, y) = (xc[0] * iz, xc[1] * iz);
        let dn = Matrix2x3::new(iz, 0.0, -x * iz, 0.0, iz, -y * iz);
        let (d, jd) = match &self.dist {
            Some(dd) => dd.distort_with_jacobian(x, y),
            None => ([x, y], Matrix2::identity()),
        };
        let k = &self.k;
        let jk = Matrix2::new(k[(0, 0)], k[(0, 1)], 0.0, k[(1, 1)]);
        Some((self.to_pixel(d[0], d[1]), jk * jd * dn))
    }

    /// Projects a world point p with the pose (R, t): K · distort((R p + t) / z). NaN for points at
    /// or behind the camera plane.
    #[inline]
    pub fn project(&self, r: &Matrix3<f64>, t: &Vector3<f64>, p: &[f64; 3]) -> [f64; 2] {
        let xc = r * Vector3::new(p[0], p[1], p[2]) + t;
        self.project_camera_point(&xc)
    }

    /// Pixel (as observed, distorted) → ideal pixel (where an undistorted pinhole camera with the same K
    /// would see it), by iteratively inverting the distortion model.
    pub fn undistort_point(&self, p: [f64; 2]) -> [f64; 2] {
        match &self.dist {
            None => p,
            Some(d) => {
                let [xd, yd] = self.to_normalized(p);
                let [x, y] = d.undistort(xd, yd);
                self.to_pixel(x, y)
            }
        }
    }

    /// Pixel (observed) → undistorted normalised coordinates (x/z, y/z).
    pub fn undistort_normalized(&self, p: [f64; 2]) -> [f64; 2] {
        let [xd, yd] = self.to_normalized(p);
        match &self.dist {
            None => [xd, yd],
            Some(d) => d.undistort(xd, yd),
        }
    }
}

/// The skew-symmetric matrix [v]× with [v]× w = v × w.
#[inline]
pub fn skew(v: &Vector3<f64>) -> Matrix3<f64> {
    Matrix3::new(0.0, -v[2], v[1], v[2], 0.0, -v[0], -v[1], v[0], 0.0)
}

/// Rotation matrix of a rotation vector (axis · angle in radians), as `cv2.Rodrigues`.
/// Accurate for tiny angles (series expansion).
pub fn rodrigues(rvec: &Vector3<f64>) -> Matrix3<f64> {
    let th2 = rvec.norm_squared();
    let th = th2.sqrt();
    // a = sin θ / θ, b = (1 - cos θ) / θ²
    let (a, b) = if th < 1e-4 {
        (1.0 - th2 / 6.0 + th2 * th2 / 120.0, 0.5 - th2 / 24.0 + th2 * th2 / 720.0)
    } else {
        (th.sin() / th, (1.0 - th.cos()) / th2)
    };
    let s = skew(rvec);
    Matrix3::identity() + s * a + s * s * b
}

/// The nearest rotation matrix (Frobenius norm) to `m`: U Vᵀ of its SVD, with the sign fixed so that
/// det = +1. `None` if `m` is not finite.
pub fn nearest_rotation(m: &Matrix3<f64>) -> Option<Matrix3<f64>> {
    if m.iter().any(|v| !v.is_finite()) {
        return None;
    }
    let svd = m.svd(true, true);
    let u = svd.u?;
    let vt = svd.v_t?;
    let mut r = u * vt;
    if r.determinant() < 0.0 {
        // Flip the singular vector of the smallest singular value.
        let mut imin = 0;
        for i in 1..3 {
            if svd.singular_values[i] < svd.singular_values[imin] {
                imin = i;
            }
        }
        let mut d = Matrix3::identity();
        d[(imin, imin)] = -1.0;
        r = u * d * vt;
    }
    Some(r)
}

/// Rotation vector of a rotation matrix, as `cv2.Rodrigues` (angle in [0, π]). Robust near 0 (series)
/// and near π (axis from the symmetric part, sign from the antisymmetric part). A matrix that is not
/// exactly orthonormal is first projected onto the nearest rotation, as OpenCV does.
pub fn rvec_from_matrix(r: &Matrix3<f64>) -> Vector3<f64> {
    if r.iter().any(|v| !v.is_finite()) {
        return Vector3::new(f64::NAN, f64::NAN, f64::NAN);
    }
    let ortho_err = (r.transpose() * r - Matrix3::identity()).abs().max();
    let r = if ortho_err > 1e-12 || r.determinant() < 0.0 {
        match nearest_rotation(r) {
            Some(q) => q,
            None => return Vector3::new(f64::NAN, f64::NAN, f64::NAN),
        }
    } else {
        *r
    };
    // vee(R - Rᵀ) = 2 sin θ n
    let w = Vector3::new(r[(2, 1)] - r[(1, 2)], r[(0, 2)] - r[(2, 0)], r[(1, 0)] - r[(0, 1)]);
    let s = 0.5 * w.norm();
    let c = (0.5 * (r.trace() - 1.0)).clamp(-1.0, 1.0);
    let th = s.atan2(c);
    if c > -0.9 {
        // θ / (2 sin θ) · w, with the series θ/sinθ ≈ 1 + θ²/6 for small θ.
        let f = if s < 1e-6 { 0.5 * (1.0 + th * th / 6.0) } else { 0.5 * th / s };
        return w * f;
    }
    // Near π: R + Rᵀ = 2 cos θ I + 2 (1 - cos θ) n nᵀ.
    let sym = (r + r.transpose() - Matrix3::identity() * (2.0 * c)) / (2.0 * (1.0 - c));
    let mut i = 0;
    for j in 1..3 {
        if sym[(j, j)] > sym[(i, i)] {
            i = j;
        }
    }
    let mut n = Vector3::new(sym[(0, i)], sym[(1, i)], sym[(2, i)]);
    n /= n.norm();
    if n.dot(&w) < 0.0 {
        n = -n;
    }
    n * th
}

/// The projection matrix P = K [R | t] (handout eq. 11).
pub fn projection_matrix(k: &Matrix3<f64>, r: &Matrix3<f64>, t: &Vector3<f64>) -> Matrix3x4<f64> {
    let mut rt = Matrix3x4::zeros();
    rt.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    rt.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    k * rt
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k_skew() -> Matrix3<f64> {
        Matrix3::new(
            1406.08415449821,
            2.20679787308599,
            1014.13643417416,
            0.0,
            1417.99930662800,
            566.347754321696,
            0.0,
            0.0,
            1.0,
        )
    }

    #[test]
    fn camera_validation() {
        assert!(Camera::new(k_skew(), None).is_ok());
        let mut k = k_skew();
        k[(1, 0)] = 3.0;
        let e = Camera::new(k, None).unwrap_err().to_string();
        assert!(e.contains("upper triangular"), "{e}");
        let mut k = k_skew();
        k[(0, 0)] = -1.0;
        assert!(Camera::new(k, None).unwrap_err().to_string().contains("fx"));
        let mut k = k_skew();
        k[(1, 1)] = f64::NAN;
        assert!(Camera::new(k, None).unwrap_err().to_string().contains("non-finite"));
        let k2 = k_skew() * 2.0;
        let c = Camera::new(k2, None).unwrap();
        assert!((c.k - k_skew()).abs().max() < 1e-12);
        let d = Distortion { k1: f64::INFINITY, ..Default::default() };
        assert!(Camera::new(k_skew(), Some(d)).unwrap_err().to_string().contains("dist coefficients must be finite"));
        assert_eq!(Camera::new(k_skew(), Some(Distortion::default())).unwrap().dist, None);
    }

    #[test]
    fn rodrigues_round_trip_all_angles() {
        let axes = [Vector3::new(1.0, 0.0, 0.0), Vector3::new(0.3, -0.5, 0.8), Vector3::new(-1.0, 2.0, 0.5)];
        for a in axes.iter() {
            let n = a.normalize();
            for &th in
                &[0.0, 1e-12, 1e-7, 1e-3, 0.5, 2.0, 3.0, std::f64::consts::PI - 1e-6, std::f64::consts::PI - 1e-10]
            {
                let rv = n * th;
                let r = rodrigues(&rv);
                assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-14);
                assert!((r.determinant() - 1.0).abs() < 1e-14);
                let back = rvec_from_matrix(&r);
                assert!((back - rv).norm() < 1e-9, "th {th}: {back:?} vs {rv:?}");
            }
            // Exactly π: either sign of the axis is valid; the matrix must round-trip.
            let r = rodrigues(&(n * std::f64::consts::PI));
            let back = rvec_from_matrix(&r);
            assert!((back.norm() - std::f64::consts::PI).abs() < 1e-12);
            assert!((rodrigues(&back) - r).abs().max() < 1e-12);
        }
    }

    #[test]
    fn rodrigues_small_angle_matches_first_order() {
        let rv = Vector3::new(1e-9, -2e-9, 3e-9);
        let r = rodrigues(&rv);
        assert!((r - (Matrix3::identity() + skew(&rv))).abs().max() < 1e-17);
    }

    #[test]
    fn project_matches_pinhole_and_jacobian() {
        let d = Distortion { k1: -0.2, k2: 0.05, p1: 0.001, p2: -0.002, k3: 0.01 };
        let cam = Camera::new(k_skew(), Some(d)).unwrap();
        let r = rodrigues(&Vector3::new(0.2, -0.3, 0.1));
        let t = Vector3::new(0.1, -0.2, 3.0);
        let p = [0.3, 0.7, -0.2];
        let xc = r * Vector3::new(p[0], p[1], p[2]) + t;
        let (u, j) = cam.project_camera_point_with_jacobian(&xc).unwrap();
        assert_eq!(u, cam.project(&r, &t, &p));
        let h = 1e-6;
        for c in 0..3 {
            let mut a = xc;
            let mut b = xc;
            a[c] += h;
            b[c] -= h;
            let (pa, pb) = (cam.project_camera_point(&a), cam.project_camera_point(&b));
            for rr in 0..2 {
                let num = (pa[rr] - pb[rr]) / (2.0 * h);
                assert!((num - j[(rr, c)]).abs() < 1e-4 * j.abs().max(), "{num} vs {}", j[(rr, c)]);
            }
        }
        // Without distortion: plain K (x/z, y/z).
        let cam0 = Camera::new(k_skew(), None).unwrap();
        let q = cam0.project(&r, &t, &p);
        let k = k_skew();
        let h = k * xc;
        assert!((q[0] - h[0] / h[2]).abs() < 1e-9 && (q[1] - h[1] / h[2]).abs() < 1e-9);
        // Behind the camera: NaN.
        let behind = cam0.project(&Matrix3::identity(), &Vector3::new(0.0, 0.0, -1.0), &[0.0, 0.0, 0.0]);
        assert!(behind[0].is_nan() && behind[1].is_nan());
    }

    #[test]
    fn undistort_inverts_distort() {
        let d = Distortion { k1: -0.3, k2: 0.1, p1: 0.002, p2: -0.001, k3: -0.02 };
        let cam = Camera::new(k_skew(), Some(d)).unwrap();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.6, 0.4), (0.7, 0.5)] {
            let dp = d.distort(x, y);
            let u = d.undistort(dp[0], dp[1]);
            assert!((u[0] - x).abs() < 1e-12 && (u[1] - y).abs() < 1e-12, "{x},{y} -> {u:?}");
            let pix = cam.to_pixel(dp[0], dp[1]);
            let ideal = cam.undistort_point(pix);
            let want = cam.to_pixel(x, y);
            assert!((ideal[0] - want[0]).abs() < 1e-8 && (ideal[1] - want[1]).abs() < 1e-8);
        }
    }

    #[test]
    fn projection_matrix_equals_k_rt() {
        let r = rodrigues(&Vector3::new(0.1, 0.2, 0.3));
        let t = Vector3::new(1.0, 2.0, 5.0);
        let p = projection_matrix(&k_skew(), &r, &t);
        let x = Vector3::new(0.2, 0.4, 0.1);
        let hx = p * nalgebra::Vector4::new(x[0], x[1], x[2], 1.0);
        let cam = Camera::new(k_skew(), None).unwrap();
        let q = cam.project(&r, &t, &[x[0], x[1], x[2]]);
        assert!((hx[0] / hx[2] - q[0]).abs() < 1e-9 && (hx[1] / hx[2] - q[1]).abs() < 1e-9);
    }

    #[test]
    fn nearest_rotation_is_rotation() {
        let m = Matrix3::new(1.0, 0.1, 0.0, -0.05, 0.9, 0.2, 0.0, -0.1, 1.1);
        let r = nearest_rotation(&m).unwrap();
        assert!((r.transpose() * r - Matrix3::identity()).abs().max() < 1e-12);
        assert!((r.determinant() - 1.0).abs() < 1e-12);
        let refl = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, -1.0);
        assert!((nearest_rotation(&refl).unwrap().determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn camera_guess_and_specs() {
        let c = Camera::guess(1920, 1080).unwrap();
        assert_eq!(c.k, Matrix3::new(1728.0, 0.0, 959.5, 0.0, 1728.0, 539.5, 0.0, 0.0, 1.0));
        assert_eq!(Camera::guess(480, 640).unwrap().fx(), 576.0); // portrait: the long side
        assert!(Camera::guess(0, 10).is_err());
        let c = Camera::from_spec("1406.08, 1418.0 1014.14;566.35").unwrap();
        assert_eq!((c.fx(), c.fy(), c.k[(0, 2)], c.k[(1, 2)], c.k[(0, 1)]), (1406.08, 1418.0, 1014.14, 566.35, 0.0));
        assert_eq!(Camera::from_spec("800,810,320,240,2.5").unwrap().k[(0, 1)], 2.5);
        assert_eq!(Camera::from_spec("800 0 320 0 810 240 0 0 1").unwrap().fy(), 810.0);
        for bad in ["1,2,3", "a,b,c,d", "", "800,-810,320,240", "800,810,320,nan", "1,2,3,4,5,6"] {
            let e = Camera::from_spec(bad).unwrap_err().to_string();
            assert!(e.contains("camera"), "{bad}: {e}");
        }
    }

    #[test]
    fn distortion_lists() {
        assert_eq!(Distortion::from_slice(&[0.0; 5]).unwrap(), None);
        assert_eq!(Distortion::from_slice(&[0.1, 0.0, 0.0, 0.0]).unwrap().unwrap().k1, 0.1);
        assert_eq!(Distortion::from_slice(&[0.1, 0.2, 0.0, 0.0, 0.3, 0.0, 0.0, 0.0]).unwrap().unwrap().k3, 0.3);
        assert!(Distortion::from_slice(&[0.1, 0.2, 0.0, 0.0, 0.3, 0.1, 0.0, 0.0]).is_err());
        assert!(Distortion::from_slice(&[0.1, 0.2, 0.3]).is_err());
        assert!(Distortion::from_slice(&[0.1, f64::NAN, 0.0, 0.0]).is_err());
    }
}
