//! Camera pose of a planar target (handout section 3.1, eq. 12–17), done better than the handout:
//!
//! * [`pose_from_homography`]: B = ±λ K⁻¹H with λ as eq. 16, the sign chosen so the target lies in
//!   front of the camera (t_z > 0, valid in any axis convention), and [r1 r2 r1×r2] projected onto
//!   the nearest rotation (SVD).
//! * [`pose_from_homography_handout`]: the handout literally (det(B) sign rule, r3 = r1×r2, no
//!   orthogonalisation), kept for comparison.
//! * [`estimate_pose`]: undistort → homography → the two solutions of the planar ambiguity (IPPE,
//!   Collins & Bartoli 2014) → Levenberg–Marquardt of both on the pixel reprojection error through
//!   the distortion model (if both end in one minimum, once more from the mirror of that minimum) →
//!   best = the lower-error minimum; the other is returned as `alternative`.
//!
//! World frame (the handout's): origin at the tag's top-left corner, x towards its top-right corner,
//! y towards its bottom-left corner, z into the tag (away from the camera). Camera frame: x right,
//! y down, z forward. `Xc = R Xw + t`.

// `!(x > y)` is deliberate throughout: it is also true for NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

use crate::camera::{nearest_rotation, rodrigues, skew, validate_k, Camera};
use crate::error::{degenerate, Result};
use crate::homography::{estimate_homography, levenberg_marquardt, HomographyParams};
use nalgebra::{Matrix2, Matrix3, SMatrix, SVector, Vector2, Vector3};

/// A camera pose: world (tag) → camera, `Xc = R Xw + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Pose {
    /// Rotation, world → camera.
    pub r: Matrix3<f64>,
    /// Translation: the world origin (the tag's top-left corner) in camera coordinates.
    pub t: Vector3<f64>,
    /// RMS reprojection error in pixels, sqrt(mean ‖observed − projected‖²), when computed from points.
    pub reprojection_error: Option<f64>,
}

/// Options of [`estimate_pose`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseParams {
    /// Levenberg–Marquardt refinement of both ambiguity solutions on the reprojection error (default true).
    pub refine: bool,
    /// Iteration limit of each refinement (default 50).
    pub max_iterations: usize,
}

impl Default for PoseParams {
    fn default() -> Self {
        PoseParams { refine: true, max_iterations: 50 }
    }
}

/// Both solutions of the planar pose ambiguity: `best` has the lower reprojection error. The
/// `alternative` is the other local minimum of the reprojection error when there is one (refined like
/// `best`, more than 0.5° of rotation away from it); where the error has a single minimum it is the
/// best-fitting unrefined mirror solution, with its (larger) error. Without refinement: the two IPPE
/// solutions. `None` only if the mirror solution puts points behind the camera.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseEstimate {
    /// The solution with the lower reprojection error.
    pub best: Pose,
    /// The other solution of the planar ambiguity (see above).
    pub alternative: Option<Pose>,
}

/// The log-likelihood ratio of `best` over `alternative` under independent Gaussian noise of standard
/// deviation `sigma[i]` (px, per coordinate) on image point i: Σ (‖r_alt,i‖² − ‖r_best,i‖²) / (2σᵢ²), r the
/// reprojection residuals (through the distortion model). Large: the data rule the alternative out;
/// near 0: the two poses explain the points equally well (a coin toss). σ comes from the detector's
/// edge fits ([`crate::refine::Refined::sigma`]); a σ below 1e-3 px is taken as 1e-3.
pub fn ambiguity_llr(
    image_points: &[[f64; 2]],
    object_points: &[[f64; 2]],
    camera: &Camera,
    best: &Pose,
    alternative: &Pose,
    sigma: &[f64],
) -> Result<f64> {
    if image_points.len() != object_points.len() || sigma.len() != image_points.len() {
        return degenerate(format!(
            "{} image points, {} object points and {} sigmas: they must match",
            image_points.len(),
            object_points.len(),
            sigma.len()
        ));
    }
    if sigma.iter().any(|s| !(*s >= 0.0) || !s.is_finite()) {
        return degenerate("corner sigmas must be finite and non-negative");
    }
    let mut llr = 0.0;
    for ((q, o), s) in image_points.iter().zip(object_points).zip(sigma) {
        let sq = |p: &Pose| {
            let u = camera.project(&p.r, &p.t, &[o[0], o[1], 0.0]);
            (u[0] - q[0]).powi(2) + (u[1] - q[1]).powi(2)
        };
        llr += (sq(alternative) - sq(best)) / (2.0 * s.max(1e-3).powi(2));
    }
    Ok(llr)
}

/// A pose is flagged ambiguous when the log-likelihood ratio of its best solution over the alternative
/// ([`ambiguity_llr`]) is below this: the corners, at their own measured noise, do not rule the
/// alternative out at odds of e^10. Why 10 and not a "coin toss" 1–3: the edge-fit σ underestimates the
/// true corner error on small noisy tags (0.036 vs 0.053 px median on `hard`), and the flag must catch the
/// poses that are really off. Chosen on 5 synthetic sets of 150 frames (see docs/detect.md, "Ambiguous
/// poses"): it flags 50 of the 57 poses more than 5° off, and 2% of `standard`'s poses.
pub const AMBIGUITY_LLR: f64 = 10.0;

/// The tag's corners in the handout's world frame (z = 0 implied): TL (0,0), TR (side,0),
/// BR (side,side), BL (0,side).
pub fn tag_object_points(side: f64) -> [[f64; 2]; 4] {
    [[0.0, 0.0], [side, 0.0], [side, side], [0.0, side]]
}

fn check_h(h: &Matrix3<f64>) -> Result<()> {
    if h.iter().any(|v| !v.is_finite()) {
        return degenerate("homography has non-finite entries");
    }
    Ok(())
}

/// K⁻¹H, its column norms and λ of eq. 16; errors for a singular H.
fn scaled_b(h: &Matrix3<f64>, k: &Matrix3<f64>) -> Result<(Matrix3<f64>, f64)> {
    check_h(h)?;
    let k = validate_k(k)?;
    let kinv = match k.try_inverse() {
        Some(ki) => ki,
        None => return degenerate("camera matrix K is singular"),
    };
    let b = kinv * h;
    let n1 = b.column(0).norm();
    let n2 = b.column(1).norm();
    let sc = b.norm();
    if !(sc > 0.0) || !(n1 > 1e-12 * sc) || !(n2 > 1e-12 * sc) {
        return degenerate("homography is degenerate: a column of K⁻¹H is zero (the plane is seen edge-on)");
    }
    let bn = b / sc;
    if !(bn.determinant().abs() > 1e-12) {
        return degenerate("homography is singular: the plane passes through the camera centre (seen edge-on)");
    }
    Ok((b, 2.0 / (n1 + n2)))
}

/// The pose of the plane z = 0 from the homography H (plane (x, y) → pixels) and intrinsics K (any
/// upper-triangular K, skew allowed): B = s λ K⁻¹H with λ = 2 / (‖K⁻¹h1‖ + ‖K⁻¹h2‖) (eq. 16) and the
/// sign s making t_z > 0 (the plane's origin in front of the camera); R = the rotation nearest to
/// [b1, b2, b1×b2]; t = b3. `reprojection_error` is `None`.
pub fn pose_from_homography(h: &Matrix3<f64>, k: &Matrix3<f64>) -> Result<Pose> {
    let (b, lambda) = scaled_b(h, k)?;
    let tz = b[(2, 2)];
    if !(tz.abs() > 1e-12 * b.column(2).norm()) {
        return degenerate("homography puts the plane's origin in the camera plane (t_z = 0)");
    }
    let s = if tz > 0.0 { lambda } else { -lambda };
    let r1: Vector3<f64> = b.column(0) * s;
    let r2: Vector3<f64> = b.column(1) * s;
    let r3 = r1.cross(&r2);
    let m = Matrix3::from_columns(&[r1, r2, r3]);
    let r = match nearest_rotation(&m) {
        Some(r) => r,
        None => return degenerate("homography does not give a rotation (numerical failure)"),
    };
    Ok(Pose { r, t: b.column(2) * s, reprojection_error: None })
}

/// The handout's method literally (eq. 14–17): B = λ K⁻¹H, negated if det(K⁻¹H) < 0, λ from eq. 16,
/// r1 = b1, r2 = b2, r3 = r1×r2, t = b3 — no orthogonalisation, so R is only approximately a rotation
/// on noisy input. The det rule puts the plane in front of the camera only when the world z axis
/// points away from the camera (the handout's frame); compare [`pose_from_homography`].
pub fn pose_from_homography_handout(h: &Matrix3<f64>, k: &Matrix3<f64>) -> Result<Pose> {
    let (b, lambda) = scaled_b(h, k)?;
    let s = if b.determinant() < 0.0 { -lambda } else { lambda };
    let r1: Vector3<f64> = b.column(0) * s;
    let r2: Vector3<f64> = b.column(1) * s;
    let r3 = r1.cross(&r2);
    Ok(Pose { r: Matrix3::from_columns(&[r1, r2, r3]), t: b.column(2) * s, reprojection_error: None })
}

/// Sum of squared pixel reprojection errors; `None` if a point is at or behind the camera.
fn reproj_cost(cam: &Camera, r: &Matrix3<f64>, t: &Vector3<f64>, img: &[[f64; 2]], obj: &[[f64; 2]]) -> Option<f64> {
    let mut c = 0.0;
    for (p, o) in img.iter().zip(obj) {
        let xc = r * Vector3::new(o[0], o[1], 0.0) + t;
        if !(xc[2] > 0.0) {
            return None;
        }
        let q = cam.project_camera_point(&xc);
        c += (q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2);
    }
    if c.is_finite() {
        Some(c)
    } else {
        None
    }
}

type PoseState = (Matrix3<f64>, Vector3<f64>);

/// The projection of the object point `o` (on z = 0) under the pose (R, t) and its Jacobian with respect
/// to the local update R ← exp([δω]×) R, t ← t + δt (δω in the camera frame), in that order.
fn project_with_pose_jacobian(
    cam: &Camera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    o: &[f64; 2],
) -> Option<([f64; 2], SMatrix<f64, 2, 6>)> {
    let rp = r * Vector3::new(o[0], o[1], 0.0);
    let (q, jx) = cam.project_camera_point_with_jacobian(&(rp + t))?;
    // d Xc / d δω = −[R p]×, d Xc / d δt = I.
    let jw = jx * (-skew(&rp));
    let mut j = SMatrix::<f64, 2, 6>::zeros();
    j.fixed_view_mut::<2, 3>(0, 0).copy_from(&jw);
    j.fixed_view_mut::<2, 3>(0, 3).copy_from(&jx);
    Some((q, j))
}

/// The covariance of a pose fitted to the object points `obj` (on z = 0) whose images carry independent
/// noise of `sigma_px` per coordinate: σ² (JᵀJ)⁻¹, J the Jacobian of the projections with respect to the
/// local update R ← exp([δω]×) R, t ← t + δt (rows and columns: δω in the camera frame, then δt). The
/// first-order (Cramér–Rao) bound the refinement reaches; it is anisotropic — a tag is located far better
/// in its image plane than in depth or in its out-of-plane tilt. None when a point is behind the camera
/// or the points do not fix the pose.
pub fn pose_covariance(
    cam: &Camera,
    r: &Matrix3<f64>,
    t: &Vector3<f64>,
    obj: &[[f64; 2]],
    sigma_px: f64,
) -> Option<SMatrix<f64, 6, 6>> {
    let mut jtj = SMatrix::<f64, 6, 6>::zeros();
    for o in obj {
        let (_, j) = project_with_pose_jacobian(cam, r, t, o)?;
        jtj += j.transpose() * j;
    }
    let inv = jtj.try_inverse()?;
    inv.iter().all(|v| v.is_finite()).then(|| inv * (sigma_px * sigma_px))
}

/// LM over (R, t) with the local update R ← exp([δω]×) R, t ← t + δt.
fn refine_pose(cam: &Camera, start: PoseState, img: &[[f64; 2]], obj: &[[f64; 2]], iters: usize) -> PoseState {
    let lin = |s: &PoseState| -> Option<(f64, SMatrix<f64, 6, 6>, SVector<f64, 6>)> {
        let (r, t) = s;
        let mut jtj = SMatrix::<f64, 6, 6>::zeros();
        let mut jtr = SVector::<f64, 6>::zeros();
        let mut c = 0.0;
        for (p, o) in img.iter().zip(obj) {
            let (q, j) = project_with_pose_jacobian(cam, r, t, o)?;
            let e = Vector2::new(q[0] - p[0], q[1] - p[1]);
            c += e.norm_squared();
            jtj += j.transpose() * j;
            jtr += j.transpose() * e;
        }
        if c.is_finite() {
            Some((c, jtj, jtr))
        } else {
            None
        }
    };
    let cost = |s: &PoseState| reproj_cost(cam, &s.0, &s.1, img, obj);
    let retract = |s: &PoseState, d: &SVector<f64, 6>| -> PoseState {
        let dw = Vector3::new(d[0], d[1], d[2]);
        (rodrigues(&dw) * s.0, s.1 + Vector3::new(d[3], d[4], d[5]))
    };
    levenberg_marquardt(start, lin, cost, retract, iters)
}

/// Levenberg–Marquardt refinement of the pose of a planar target from a given start (e.g. the previous
/// frame's pose, or the other branch of the ambiguity): object points (x, y) on z = 0, image points in
/// pixels as observed (distorted; the camera's distortion model is applied, as in [`estimate_pose`]).
/// The one pose refinement of the crate: [`estimate_pose`] and the tracker both use it. Errors: fewer
/// than 3 or unmatched points, non-finite input, a start that puts a point behind the camera.
pub fn refine_pose_from(
    image_points: &[[f64; 2]],
    object_points: &[[f64; 2]],
    camera: &Camera,
    start: &Pose,
    max_iterations: usize,
) -> Result<Pose> {
    let n = image_points.len();
    if n < 3 || object_points.len() != n {
        return degenerate(format!(
            "pose refinement needs at least 3 matching points, got {} image and {} object points",
            n,
            object_points.len()
        ));
    }
    if image_points.iter().chain(object_points).any(|p| !p[0].is_finite() || !p[1].is_finite())
        || start.r.iter().chain(start.t.iter()).any(|v| !v.is_finite())
    {
        return degenerate("pose refinement: points and the start pose must be finite");
    }
    let camera = Camera::new(camera.k, camera.dist)?;
    let r0 = nearest_rotation(&start.r).ok_or_else(|| crate::Error::Degenerate("start R is not a rotation".into()))?;
    if reproj_cost(&camera, &r0, &start.t, image_points, object_points).is_none() {
        return degenerate("pose refinement: the start pose puts the target behind the camera");
    }
    let (r, t) = refine_pose(&camera, (r0, start.t), image_points, object_points, max_iterations.max(1));
    let c = reproj_cost(&camera, &r, &t, image_points, object_points)
        .ok_or_else(|| crate::Error::Degenerate("pose refinement left the target behind the camera".into()))?;
    Ok(Pose { r, t, reprojection_error: Some((c / n as f64).sqrt()) })
}

/// Least-squares translation for a known rotation, from normalised (undistorted) image points.
fn translation_for(r: &Matrix3<f64>, xn: &[[f64; 2]], obj: &[[f64; 2]]) -> Option<Vector3<f64>> {
    let mut ata = Matrix3::<f64>::zeros();
    let mut atb = Vector3::<f64>::zeros();
    for (x, o) in xn.iter().zip(obj) {
        let rp = r * Vector3::new(o[0], o[1], 0.0);
        let rows = [
            (Vector3::new(1.0, 0.0, -x[0]), x[0] * rp[2] - rp[0]),
            (Vector3::new(0.0, 1.0, -x[1]), x[1] * rp[2] - rp[1]),
        ];
        for (a, b) in rows.iter() {
            ata += a * a.transpose();
            atb += a * *b;
        }
    }
    let t = ata.try_inverse()? * atb;
    if t.iter().all(|v| v.is_finite()) {
        Some(t)
    } else {
        None
    }
}

/// IPPE: the two rotations consistent with the homography's first-order behaviour at the object
/// centroid (hn: object plane → normalised image coordinates).
fn ippe_rotations(hn: &Matrix3<f64>, centroid: [f64; 2]) -> Option<[Matrix3<f64>; 2]> {
    let (cx, cy) = (centroid[0], centroid[1]);
    let w = hn[(2, 0)] * cx + hn[(2, 1)] * cy + hn[(2, 2)];
    if !(w.abs() > 1e-300) {
        return None;
    }
    let u = (hn[(0, 0)] * cx + hn[(0, 1)] * cy + hn[(0, 2)]) / w;
    let v = (hn[(1, 0)] * cx + hn[(1, 1)] * cy + hn[(1, 2)]) / w;
    // Jacobian of the homography at the centroid.
    let j = Matrix2::new(
        (hn[(0, 0)] - u * hn[(2, 0)]) / w,
        (hn[(0, 1)] - u * hn[(2, 1)]) / w,
        (hn[(1, 0)] - v * hn[(2, 0)]) / w,
        (hn[(1, 1)] - v * hn[(2, 1)]) / w,
    );
    // Rv: the rotation taking the optical axis to the line of sight through (u, v).
    let p = Vector3::new(u, v, 1.0).normalize();
    let axis = Vector3::new(-p[1], p[0], 0.0);
    let sn = axis.norm();
    let rv = if sn < 1e-14 { Matrix3::identity() } else { rodrigues(&(axis / sn * sn.atan2(p[2]))) };
    // B = [I2 | −v] Rv[:, 0:2]
    let b = Matrix2::new(
        rv[(0, 0)] - u * rv[(2, 0)],
        rv[(0, 1)] - u * rv[(2, 1)],
        rv[(1, 0)] - v * rv[(2, 0)],
        rv[(1, 1)] - v * rv[(2, 1)],
    );
    let a = b.try_inverse()? * j;
    let gamma = a.svd(false, false).singular_values.max();
    if !(gamma > 0.0) || !gamma.is_finite() {
        return None;
    }
    let r22 = a / gamma;
    let bb = Matrix2::identity() - r22.transpose() * r22;
    let b1 = bb[(0, 0)].max(0.0).sqrt();
    let b2 = if bb[(0, 1)] >= 0.0 { 1.0 } else { -1.0 } * bb[(1, 1)].max(0.0).sqrt();
    let mk = |sg: f64| -> Option<Matrix3<f64>> {
        let c1 = Vector3::new(r22[(0, 0)], r22[(1, 0)], sg * b1);
        let c2 = Vector3::new(r22[(0, 1)], r22[(1, 1)], sg * b2);
        let m = Matrix3::from_columns(&[c1, c2, c1.cross(&c2)]);
        nearest_rotation(&(rv * m))
    };
    Some([mk(1.0)?, mk(-1.0)?])
}

/// Rotation angle between two rotations (radians).
pub fn rotation_angle(a: &Matrix3<f64>, b: &Matrix3<f64>) -> f64 {
    let c = (((a.transpose() * b).trace() - 1.0) * 0.5).clamp(-1.0, 1.0);
    c.acos()
}

/// The pose of a planar target (object points (x, y) on z = 0, N >= 4) from its image points (pixels,
/// as observed, i.e. distorted). Both solutions of the planar ambiguity are computed (IPPE) and (with
/// `refine`) refined on the pixel reprojection error; when both refinements end in the same minimum,
/// the mirror of that minimum (tag normal reflected about the line of sight) is refined too, so a
/// second minimum is not missed. `best` is the minimum with the lower RMS error.
pub fn estimate_pose(
    image_points: &[[f64; 2]],
    object_points: &[[f64; 2]],
    camera: &Camera,
    params: &PoseParams,
) -> Result<PoseEstimate> {
    let n = image_points.len();
    if n != object_points.len() {
        return degenerate(format!("image_points has {} points but object_points has {}", n, object_points.len()));
    }
    if n < 4 {
        return degenerate(format!("pose estimation needs at least 4 points, got {n}"));
    }
    for (i, p) in image_points.iter().enumerate() {
        if !p[0].is_finite() || !p[1].is_finite() {
            return degenerate(format!("image point {i} is not finite ({}, {})", p[0], p[1]));
        }
    }
    for (i, p) in object_points.iter().enumerate() {
        if !p[0].is_finite() || !p[1].is_finite() {
            return degenerate(format!("object point {i} is not finite ({}, {})", p[0], p[1]));
        }
    }
    // Re-validate the camera (its fields are public).
    let camera = Camera::new(camera.k, camera.dist)?;
    let xn: Vec<[f64; 2]> = image_points.iter().map(|&p| camera.undistort_normalized(p)).collect();
    let hp = HomographyParams::default();
    let hn = estimate_homography(object_points, &xn, &hp).map_err(|e| match e {
        crate::Error::Degenerate(m) => crate::Error::Degenerate(
            m.replace("src point", "object point")
                .replace("dst point", "image point")
                .replace("all src", "all object")
                .replace("all dst", "all image"),
        ),
        other => other,
    })?;
    let mut centroid = [0.0, 0.0];
    for o in object_points {
        centroid[0] += o[0] / n as f64;
        centroid[1] += o[1] / n as f64;
    }
    // The two branches of the ambiguity, both from IPPE (exact on noise-free data). The homography
    // pose is only a fallback: on small, tilted, far tags it lies between the two branches, and both
    // refinements started from it and from one IPPE branch can end in the same minimum (the other,
    // possibly lower, minimum is then missed).
    let mut starts: Vec<PoseState> = ippe_rotations(&hn, centroid)
        .map(|rs| rs.iter().filter_map(|r| translation_for(r, &xn, object_points).map(|t| (*r, t))).collect())
        .unwrap_or_default();
    if starts.len() < 2 {
        let h_pose = pose_from_homography(&hn, &Matrix3::identity())?;
        let h = (h_pose.r, h_pose.t);
        starts = std::iter::once(h).chain(mirror_pose(&h, centroid)).collect();
    }
    let eval = |s: &PoseState| -> Option<Pose> {
        let c = reproj_cost(&camera, &s.0, &s.1, image_points, object_points)?;
        Some(Pose { r: s.0, t: s.1, reprojection_error: Some((c / n as f64).sqrt()) })
    };
    let err = |p: &Pose| p.reprojection_error.unwrap_or(f64::INFINITY);
    let lowest = |ps: &[Pose]| -> Option<usize> { (0..ps.len()).min_by(|&a, &b| err(&ps[a]).total_cmp(&err(&ps[b]))) };
    let mut unrefined: Vec<Pose> = starts.iter().filter_map(eval).collect();
    if !params.refine {
        let Some(i) = lowest(&unrefined) else {
            return degenerate("no pose puts all points in front of the camera");
        };
        let best = unrefined.swap_remove(i);
        return Ok(PoseEstimate { best, alternative: unrefined.into_iter().next() });
    }
    let refine = |s: &PoseState| refine_pose(&camera, *s, image_points, object_points, params.max_iterations);
    let mut minima: Vec<Pose> = starts.iter().filter_map(|s| eval(&refine(s))).collect();
    let distinct = |a: &Pose, b: &Pose| rotation_angle(&a.r, &b.r) >= SAME_MINIMUM_RAD;
    // Both refinements in one basin: start once more from the mirror of the refined best pose (the tag
    // normal reflected about the line of sight to its centre), which lies in the other basin if any.
    if let Some(i) = lowest(&minima) {
        let b = minima[i];
        if !minima.iter().any(|m| distinct(m, &b)) {
            if let Some(m) = mirror_pose(&(b.r, b.t), centroid) {
                unrefined.extend(eval(&m));
                minima.extend(eval(&refine(&m)));
            }
        }
    }
    let Some(i) = lowest(&minima) else {
        return degenerate("no pose puts all points in front of the camera");
    };
    let best = minima.swap_remove(i);
    // The alternative: the other local minimum when there is one; otherwise (a single minimum: near,
    // strongly perspective views) the best-fitting unrefined mirror solution, whose larger error says
    // how unlikely it is, so that a tracker always gets a distinct second candidate.
    let others: Vec<Pose> = minima.into_iter().filter(|m| distinct(m, &best)).collect();
    let alternative = match lowest(&others) {
        Some(j) => Some(others[j]),
        None => {
            let far: Vec<Pose> = unrefined.iter().copied().filter(|m| distinct(m, &best)).collect();
            match lowest(&far) {
                Some(j) => Some(far[j]),
                None => unrefined
                    .iter()
                    .copied()
                    .max_by(|a, b| rotation_angle(&a.r, &best.r).total_cmp(&rotation_angle(&b.r, &best.r))),
            }
        }
    };
    Ok(PoseEstimate { best, alternative })
}

/// Refined solutions closer than this (radians, 0.5°) are the same local minimum.
const SAME_MINIMUM_RAD: f64 = 0.5 * std::f64::consts::PI / 180.0;

/// The other branch of the planar ambiguity for a pose: the tag normal reflected about the line of
/// sight l to the object centroid c, R' = (I − 2llᵀ) R diag(1, 1, −1) (= IPPE's second rotation for
/// IPPE's first), with the centroid kept in place. `None` if the centroid is at the camera centre.
fn mirror_pose(s: &PoseState, centroid: [f64; 2]) -> Option<PoseState> {
    let c = Vector3::new(centroid[0], centroid[1], 0.0);
    let cc = s.0 * c + s.1;
    let d = cc.norm();
    if !(d > 0.0) || !d.is_finite() {
        return None;
    }
    let l = cc / d;
    let r =
        (Matrix3::identity() - 2.0 * l * l.transpose()) * s.0 * Matrix3::from_diagonal(&Vector3::new(1.0, 1.0, -1.0));
    let r = nearest_rotation(&r)?; // exact up to rounding; keeps R orthonormal
    Some((r, cc - r * c))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::{rvec_from_matrix, Distortion};
    use crate::homography::homography_4pt;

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

    use crate::testutil::Rng;

    fn true_pose() -> (Matrix3<f64>, Vector3<f64>) {
        (rodrigues(&Vector3::new(0.5, -0.3, 0.2)), Vector3::new(-0.3, 0.1, 4.0))
    }

    fn project_all(cam: &Camera, r: &Matrix3<f64>, t: &Vector3<f64>, obj: &[[f64; 2]]) -> Vec<[f64; 2]> {
        obj.iter().map(|o| cam.project(r, t, &[o[0], o[1], 0.0])).collect()
    }

    #[test]
    fn homography_pose_exact() {
        let (r, t) = true_pose();
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        let img = project_all(&cam, &r, &t, &obj);
        let h = homography_4pt(&obj, &[img[0], img[1], img[2], img[3]]).unwrap();
        for f in [pose_from_homography, pose_from_homography_handout] {
            let p = f(&h, &k_skew()).unwrap();
            assert!((p.r - r).abs().max() < 1e-9, "{}", p.r);
            assert!((p.t - t).abs().max() < 1e-9);
        }
        // Scale and sign of H do not matter for the fixed method.
        for s in [-3.0, 0.01, 1e4] {
            let p = pose_from_homography(&(h * s), &k_skew()).unwrap();
            assert!((p.r - r).abs().max() < 1e-9 && (p.t - t).abs().max() < 1e-9);
        }
    }

    #[test]
    fn det_rule_vs_tz_in_both_axis_conventions() {
        let (r, t) = true_pose();
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        let img = project_all(&cam, &r, &t, &obj);
        let img4 = [img[0], img[1], img[2], img[3]];
        // Handout frame (z into the tag): both rules agree, t_z > 0.
        let h = homography_4pt(&obj, &img4).unwrap();
        assert!(pose_from_homography_handout(&h, &k_skew()).unwrap().t[2] > 0.0);
        assert!(pose_from_homography(&h, &k_skew()).unwrap().t[2] > 0.0);
        // y up, z out of the tag (towards the camera): same image, mirrored object y.
        let obj_up = [[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]];
        let h2 = homography_4pt(&obj_up, &img4).unwrap();
        let handout = pose_from_homography_handout(&h2, &k_skew()).unwrap();
        assert!(handout.t[2] < 0.0, "the det rule puts the tag behind the camera here");
        let fixed = pose_from_homography(&h2, &k_skew()).unwrap();
        assert!(fixed.t[2] > 0.0);
        // ... and the fixed pose reproduces the image.
        let back = project_all(&cam, &fixed.r, &fixed.t, &obj_up);
        for (a, b) in back.iter().zip(img.iter()) {
            assert!((a[0] - b[0]).abs() < 1e-6 && (a[1] - b[1]).abs() < 1e-6);
        }
    }

    #[test]
    fn handout_r_not_orthonormal_on_noise_fixed_is() {
        let (r, t) = true_pose();
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        let mut img = project_all(&cam, &r, &t, &obj);
        img[1][0] += 2.0;
        img[3][1] -= 2.0;
        let h = homography_4pt(&obj, &[img[0], img[1], img[2], img[3]]).unwrap();
        let ho = pose_from_homography_handout(&h, &k_skew()).unwrap();
        assert!((ho.r.transpose() * ho.r - Matrix3::identity()).abs().max() > 1e-4);
        let fx = pose_from_homography(&h, &k_skew()).unwrap();
        assert!((fx.r.transpose() * fx.r - Matrix3::identity()).abs().max() < 1e-12);
        assert!((fx.r.determinant() - 1.0).abs() < 1e-12);
    }

    #[test]
    fn pose_covariance_matches_the_scatter_of_refitted_poses() {
        // A small tilted tag (about 60 px): its four corners with 0.2 px of noise, refitted 2000 times; the
        // scatter of the rotation (as the left update exp([δω]×) from the truth) and the translation is
        // what pose_covariance predicts, anisotropy included.
        let cam = Camera::new(k_skew(), None).unwrap();
        let r = rodrigues(&Vector3::new(0.6, -0.3, 0.2));
        let t = Vector3::new(0.3, -0.2, 12.0);
        let obj = tag_object_points(1.0);
        let clean = project_all(&cam, &r, &t, &obj);
        let sigma = 0.2;
        let cov = pose_covariance(&cam, &r, &t, &obj, sigma).unwrap();
        let mut rng = Rng(11);
        let n = 2000;
        let mut scatter = SMatrix::<f64, 6, 6>::zeros();
        for _ in 0..n {
            let img: Vec<[f64; 2]> =
                clean.iter().map(|p| [p[0] + sigma * rng.normal(), p[1] + sigma * rng.normal()]).collect();
            let est = refine_pose_from(&img, &obj, &cam, &Pose { r, t, reprojection_error: None }, 50).unwrap();
            let d = est.r * r.transpose(); // exp([δω]×)
            let w = nalgebra::Rotation3::from_matrix_unchecked(d).scaled_axis();
            let e = SVector::<f64, 6>::from([w[0], w[1], w[2], est.t[0] - t[0], est.t[1] - t[1], est.t[2] - t[2]]);
            scatter += e * e.transpose() / n as f64;
        }
        for i in 0..6 {
            let ratio = scatter[(i, i)] / cov[(i, i)];
            assert!((0.85..1.15).contains(&ratio), "component {i}: scatter/predicted = {ratio}");
        }
        // Anisotropic: the out-of-plane tilt and the depth are far less certain than the in-plane angle.
        let rot = cov.fixed_view::<3, 3>(0, 0).into_owned();
        let n_axis = r * Vector3::z(); // the tag's normal in the camera frame
        let in_plane = (n_axis.transpose() * rot * n_axis)[0];
        let eig = rot.symmetric_eigenvalues();
        assert!(eig.max() > 3.0 * in_plane, "tilt variance {} vs in-plane {in_plane}", eig.max());
        assert!(cov[(5, 5)] > 10.0 * cov[(3, 3)]);
    }

    #[test]
    fn estimate_pose_exact_noisy_and_distorted() {
        let (r, t) = true_pose();
        let d = Distortion { k1: -0.25, k2: 0.08, p1: 0.001, p2: -0.0015, k3: 0.0 };
        for dist in [None, Some(d)] {
            let cam = Camera::new(k_skew(), dist).unwrap();
            let obj = tag_object_points(1.0);
            let img = project_all(&cam, &r, &t, &obj);
            let est = estimate_pose(&img, &obj, &cam, &PoseParams::default()).unwrap();
            assert!((est.best.r - r).abs().max() < 1e-8, "{:?}", dist);
            assert!((est.best.t - t).abs().max() < 1e-8);
            assert!(est.best.reprojection_error.unwrap() < 1e-6);
            let alt = est.alternative.unwrap();
            assert!(rotation_angle(&alt.r, &r) > 1e-3, "the alternative is a different pose");
            assert!(alt.reprojection_error.unwrap() >= est.best.reprojection_error.unwrap());
        }
        // Noisy, many points: close to the truth, refinement lowers the error.
        let cam = Camera::new(k_skew(), None).unwrap();
        let mut rng = Rng(3);
        let obj: Vec<[f64; 2]> = (0..40).map(|_| [rng.uniform(), rng.uniform()]).collect();
        let img: Vec<[f64; 2]> = project_all(&cam, &r, &t, &obj)
            .iter()
            .map(|p| [p[0] + 0.5 * rng.normal(), p[1] + 0.5 * rng.normal()])
            .collect();
        let plain = estimate_pose(&img, &obj, &cam, &PoseParams { refine: false, ..Default::default() }).unwrap();
        let refined = estimate_pose(&img, &obj, &cam, &PoseParams::default()).unwrap();
        assert!(refined.best.reprojection_error.unwrap() <= plain.best.reprojection_error.unwrap());
        assert!(rotation_angle(&refined.best.r, &r).to_degrees() < 1.0);
        assert!((refined.best.t - t).norm() < 0.05);
        let e = refined.best.reprojection_error.unwrap();
        assert!(e > 0.3 && e < 0.8, "RMS error {e} should be about the noise level");
    }

    #[test]
    fn ambiguity_both_solutions_fit_a_small_far_tag() {
        // A small, far, nearly fronto-parallel tag: the two solutions have similar errors.
        let r = rodrigues(&Vector3::new(0.15, 0.1, 0.0));
        let t = Vector3::new(0.0, 0.0, 30.0);
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        let img = project_all(&cam, &r, &t, &obj);
        let est = estimate_pose(&img, &obj, &cam, &PoseParams::default()).unwrap();
        let alt = est.alternative.unwrap();
        assert!(rotation_angle(&alt.r, &est.best.r).to_degrees() > 5.0);
        assert!(alt.reprojection_error.unwrap() < 0.2);
        // Both put the tag in front, with the same centre distance.
        assert!(alt.t[2] > 0.0);
        assert!(rvec_from_matrix(&est.best.r).iter().all(|v| v.is_finite()));
    }

    #[test]
    fn regression_tag0_frame_495_both_branches() {
        // Tag0.mp4 frame 495 (real K with skew): both solutions used to be one pose (RMS 0.527 / 0.528 px)
        // while the previous frame's branch has a lower minimum, 0.517 px.
        let cam = Camera::new(k_skew(), None).unwrap();
        let img = [[1044.17, 670.78], [1099.65, 703.62], [1079.05, 744.77], [1023.32, 712.03]];
        let obj = tag_object_points(1.0);
        let est = estimate_pose(&img, &obj, &cam, &PoseParams::default()).unwrap();
        let alt = est.alternative.unwrap();
        let (eb, ea) = (est.best.reprojection_error.unwrap(), alt.reprojection_error.unwrap());
        assert!(eb <= 0.517 + 1e-3 && eb < ea && ea < 0.53, "{eb} {ea}");
        assert!(rotation_angle(&est.best.r, &alt.r).to_degrees() > 10.0);
        let prev = rodrigues(&Vector3::new(-0.834, -0.201, 0.506));
        assert!(rotation_angle(&est.best.r, &prev).to_degrees() < 1.0);
        // Both are local minima: refining either (or the previous frame's rotation) again stays put.
        for (start, sol) in [((est.best.r, est.best.t), est.best), ((alt.r, alt.t), alt), ((prev, alt.t), est.best)] {
            let s = refine_pose(&cam, start, &img, &obj, 200);
            let c = reproj_cost(&cam, &s.0, &s.1, &img, &obj).unwrap();
            let e = sol.reprojection_error.unwrap();
            assert!((c / 4.0).sqrt() >= e - 1e-12);
            assert!(rotation_angle(&s.0, &sol.r) < 1e-5);
        }
    }

    #[test]
    fn mirror_pose_is_the_ippe_second_rotation() {
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        for (rv, t) in [
            (Vector3::new(0.5, -0.3, 0.2), Vector3::new(-0.3, 0.1, 4.0)),
            (Vector3::new(0.9, 0.4, -1.0), Vector3::new(1.0, -2.0, 25.0)),
        ] {
            let r = rodrigues(&rv);
            let img = project_all(&cam, &r, &t, &obj);
            let xn: Vec<[f64; 2]> = img.iter().map(|&p| cam.undistort_normalized(p)).collect();
            let hn = homography_4pt(&obj, &[xn[0], xn[1], xn[2], xn[3]]).unwrap();
            let rs = ippe_rotations(&hn, [0.5, 0.5]).unwrap();
            let (i, j) = if rotation_angle(&rs[0], &r) < rotation_angle(&rs[1], &r) { (0, 1) } else { (1, 0) };
            assert!(rotation_angle(&rs[i], &r) < 1e-9);
            let (rm, tm) = mirror_pose(&(r, t), [0.5, 0.5]).unwrap();
            assert!(rotation_angle(&rm, &rs[j]) < 1e-7, "{}", rotation_angle(&rm, &rs[j]));
            assert!((rm.determinant() - 1.0).abs() < 1e-12);
            // Same centre, normal reflected about the line of sight, and an involution.
            let c = Vector3::new(0.5, 0.5, 0.0);
            assert!((rm * c + tm - (r * c + t)).norm() < 1e-12);
            let back = mirror_pose(&(rm, tm), [0.5, 0.5]).unwrap();
            assert!(rotation_angle(&back.0, &r) < 1e-7 && (back.1 - t).norm() < 1e-9);
        }
    }

    #[test]
    fn pose_degenerate_inputs() {
        let cam = Camera::new(k_skew(), None).unwrap();
        let obj = tag_object_points(1.0);
        let msg = |r: Result<PoseEstimate>| r.unwrap_err().to_string();
        let img = [[100.0, 100.0], [200.0, 100.0], [200.0, 200.0], [100.0, 200.0]];
        assert!(
            msg(estimate_pose(&img[..3], &obj[..3], &cam, &PoseParams::default())).contains("at least 4 points, got 3")
        );
        assert!(msg(estimate_pose(&img, &obj[..3], &cam, &PoseParams::default())).contains("but object_points has 3"));
        let col = [[100.0, 100.0], [200.0, 200.0], [300.0, 300.0], [100.0, 200.0]];
        assert!(msg(estimate_pose(&col, &obj, &cam, &PoseParams::default()))
            .contains("image points 0, 1 and 2 are collinear"));
        let mut nan = img;
        nan[0][0] = f64::NAN;
        assert!(msg(estimate_pose(&nan, &obj, &cam, &PoseParams::default())).contains("image point 0 is not finite"));
        let e = pose_from_homography(&Matrix3::zeros(), &k_skew()).unwrap_err().to_string();
        assert!(e.contains("degenerate"), "{e}");
        let sing = Matrix3::new(1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0);
        assert!(pose_from_homography(&sing, &k_skew()).unwrap_err().to_string().contains("singular"));
        let mut kb = k_skew();
        kb[(0, 0)] = 0.0;
        assert!(pose_from_homography(&Matrix3::identity(), &kb).unwrap_err().to_string().contains("fx"));
        let mut hn = Matrix3::identity();
        hn[(1, 1)] = f64::INFINITY;
        assert!(pose_from_homography(&hn, &k_skew()).unwrap_err().to_string().contains("non-finite"));
    }

    #[test]
    fn refine_pose_from_finds_the_nearby_minimum_with_distortion() {
        use nalgebra::Rotation3;
        let dist = Distortion::from_coeffs([-0.2, 0.05, 0.001, -0.002, 0.0]);
        for d in [None, Some(dist)] {
            let cam = Camera::new(Matrix3::new(800.0, 1.5, 320.0, 0.0, 790.0, 240.0, 0.0, 0.0, 1.0), d).unwrap();
            let obj = [[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]];
            let r_true = Rotation3::from_scaled_axis(Vector3::new(0.4, -0.2, 0.1)).into_inner();
            let t_true = Vector3::new(-0.3, -0.4, 6.0);
            let img: Vec<[f64; 2]> = obj.iter().map(|o| cam.project(&r_true, &t_true, &[o[0], o[1], 0.0])).collect();
            let r0 = Rotation3::from_scaled_axis(Vector3::new(0.3, -0.1, 0.15)).into_inner();
            let start = Pose { r: r0, t: t_true + Vector3::new(0.1, 0.0, 0.3), reprojection_error: None };
            let p = refine_pose_from(&img, &obj, &cam, &start, 50).unwrap();
            assert!(p.reprojection_error.unwrap() < 1e-6, "{p:?}");
            assert!(rotation_angle(&p.r, &r_true) < 1e-6 && (p.t - t_true).norm() < 1e-6);
            assert!(refine_pose_from(&img[..2], &obj[..2], &cam, &start, 10).is_err());
            let behind = Pose { t: -t_true, ..start };
            assert!(refine_pose_from(&img, &obj, &cam, &behind, 10).is_err());
        }
    }
}
