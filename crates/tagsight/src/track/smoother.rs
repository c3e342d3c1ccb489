//! The offline pose smoother: a whole track's poses, decided and smoothed with both past and future.
//!
//! 1. **The branch over the track.** Each frame offers its pose solutions (the two of the planar
//!    ambiguity, each with its log-likelihood from the corners). A Viterbi pass picks the sequence of
//!    solutions that maximises the sum of their log-likelihoods minus the cost of the rotation changes
//!    between consecutive frames (Gaussian in the angle, `change_deg` per frame at one σ): a frame whose
//!    corners alone prefer the wrong branch is outvoted by its neighbours, and a track that started on
//!    the wrong branch is corrected from the frames after — the planar ambiguity decided over the track.
//! 2. **Forward–backward smoothing.** On the chosen sequence, a constant-velocity Kalman filter run
//!    forward and a Rauch–Tung–Striebel pass backward, on the rotation (a sign-continuous unit quaternion,
//!    renormalised) and the translation, with each frame's measurement noise the covariance of its pose
//!    given its corners' noise (`pose::pose_covariance`: a small or tilted tag's pose is uncertain out of
//!    its plane far more than in it) and the motion's acceleration as process noise. A frame whose innovation
//!    is past `outlier_sigma` is dropped from the second pass (a bridged frame that slipped, a misread
//!    corner) and gets the smoothed pose of its neighbours.
//!
//! The smoother has no lag: each pose uses the frames on both sides of it.

use super::*;
use crate::camera::{skew, Camera};
use crate::pose::{pose_covariance, Pose};
use nalgebra::{SMatrix, UnitQuaternion, Vector3, Vector4};

crate::params! {
    /// Parameters of [`smooth_track`].
    #[derive(Copy)]
    pub struct SmootherParams {
        /// The rotation change between consecutive frames (degrees at 30 fps, scaled with the time step)
        /// taken as one σ of the motion when the branch is chosen: a hand-held camera turns a few degrees
        /// a frame at most; the two solutions of the ambiguity differ by tens.
        change_deg: f64 = 3.0,
        /// Process noise of the rotation: the angular acceleration at one σ (rad/s²).
        rot_accel: f64 = 20.0,
        /// Process noise of the translation: the acceleration at one σ, relative to the distance (1/s²).
        trans_accel: f64 = 4.0,
        /// The corner noise (px, per coordinate) a frame's pose covariance is computed from, where it is
        /// larger than the frame's own: larger than the corners' σ of the edge fits (0.01–0.1 px) because
        /// a detector's corners also carry biases that move with the view (blur, clipping), which the
        /// smoother must not take for motion. Chosen on the hand-held clip seed 1 of bench/bench_session.py
        /// (0.05 / 0.1 / 0.2 / 0.4 / 0.8 px: rotation error p95 0.39 / 0.32 / 0.29 / 0.27 / 0.27°, jitter
        /// p95 0.33 / 0.27 / 0.19 / 0.14 / 0.14°), checked on seed 2 (p95 0.26°, raw 0.32°; jitter 0.31°).
        pose_noise_px: f64 = 0.4,
        /// How many σ of the innovation make a frame an outlier (dropped from the second pass).
        outlier_sigma: f64 = 4.0,
    }
}

/// One frame of a track for [`smooth_track`].
#[derive(Clone, Debug, PartialEq)]
pub struct TrackSample {
    /// Time (s).
    pub t: f64,
    /// The pose solutions with their log-likelihoods (only differences matter; 0 for all when unknown).
    pub candidates: Vec<(Pose, f64)>,
    /// The corners' noise (px; None: unknown).
    pub corner_sigma: Option<f64>,
}

/// A scalar constant-velocity Kalman filter + RTS smoother over measurements `z` (None: no measurement)
/// with variances `r`, acceleration noise `q[i]` (per s², for the step into frame i), times `t`. Returns the smoothed values and the
/// normalised innovations of the forward pass (None where there was no measurement).
fn rts(t: &[f64], z: &[Option<f64>], r: &[f64], q: &[f64]) -> (Vec<f64>, Vec<Option<f64>>) {
    let n = t.len();
    let mut xs = vec![[0.0; 2]; n]; // filtered state (value, rate)
    let mut ps = vec![[[0.0; 2]; 2]; n];
    let mut xp = vec![[0.0; 2]; n]; // predicted
    let mut pp = vec![[[0.0; 2]; 2]; n];
    let mut innov = vec![None; n];
    let first = z.iter().position(|v| v.is_some()).unwrap_or(0);
    let mut x = [z[first].unwrap_or(0.0), 0.0];
    let mut p = [[1e6, 0.0], [0.0, 1e6]];
    for i in 0..n {
        let dt = if i == 0 { 0.0 } else { (t[i] - t[i - 1]).max(1e-6) };
        // Predict: x' = F x, P' = F P Fᵀ + Q (white acceleration).
        let xf = [x[0] + dt * x[1], x[1]];
        let (a, b, d) = (p[0][0], p[0][1], p[1][1]);
        let mut pf = [[a + 2.0 * dt * b + dt * dt * d, b + dt * d], [b + dt * d, d]];
        let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt, dt * dt * dt * dt);
        let q = q[i];
        pf[0][0] += q * q * dt4 / 4.0;
        pf[0][1] += q * q * dt3 / 2.0;
        pf[1][0] += q * q * dt3 / 2.0;
        pf[1][1] += q * q * dt2;
        xp[i] = xf;
        pp[i] = pf;
        x = xf;
        p = pf;
        if let Some(zi) = z[i] {
            let s = p[0][0] + r[i];
            let y = zi - x[0];
            innov[i] = Some(y / s.sqrt());
            let k = [p[0][0] / s, p[1][0] / s];
            x = [x[0] + k[0] * y, x[1] + k[1] * y];
            p = [
                [(1.0 - k[0]) * p[0][0], (1.0 - k[0]) * p[0][1]],
                [p[1][0] - k[1] * p[0][0], p[1][1] - k[1] * p[0][1]],
            ];
        }
        xs[i] = x;
        ps[i] = p;
    }
    // Backward (RTS): x_s = x + C (x_s,next − x_pred,next), C = P Fᵀ P_pred,next⁻¹.
    let mut out = vec![0.0; n];
    let mut xn = xs[n - 1];
    out[n - 1] = xn[0];
    for i in (0..n - 1).rev() {
        let dt = (t[i + 1] - t[i]).max(1e-6);
        let p = ps[i];
        let pf = pp[i + 1];
        // P Fᵀ
        let pft = [[p[0][0] + dt * p[0][1], p[0][1]], [p[1][0] + dt * p[1][1], p[1][1]]];
        let det = pf[0][0] * pf[1][1] - pf[0][1] * pf[1][0];
        if det.abs() < 1e-300 {
            out[i] = xs[i][0];
            xn = xs[i];
            continue;
        }
        let inv = [[pf[1][1] / det, -pf[0][1] / det], [-pf[1][0] / det, pf[0][0] / det]];
        let c = [
            [pft[0][0] * inv[0][0] + pft[0][1] * inv[1][0], pft[0][0] * inv[0][1] + pft[0][1] * inv[1][1]],
            [pft[1][0] * inv[0][0] + pft[1][1] * inv[1][0], pft[1][0] * inv[0][1] + pft[1][1] * inv[1][1]],
        ];
        let dx = [xn[0] - xp[i + 1][0], xn[1] - xp[i + 1][1]];
        let x = [xs[i][0] + c[0][0] * dx[0] + c[0][1] * dx[1], xs[i][1] + c[1][0] * dx[0] + c[1][1] * dx[1]];
        out[i] = x[0];
        xn = x;
    }
    (out, innov)
}

/// Smooths one track (see the module documentation). `samples` in time order; a frame with no candidate
/// gets the pose interpolated by the smoother from its neighbours. Returns one pose per sample, or an error
/// when no sample has a pose or the times are not increasing.
pub fn smooth_track(samples: &[TrackSample], camera: &Camera, side: f64, p: &SmootherParams) -> Result<Vec<Pose>> {
    let n = samples.len();
    if n == 0 || samples.iter().all(|s| s.candidates.is_empty()) {
        return invalid("smooth_track: no pose to smooth");
    }
    if samples.windows(2).any(|w| !(w[1].t > w[0].t)) || samples.iter().any(|s| !s.t.is_finite()) {
        return invalid("smooth_track: times must be finite and increasing");
    }
    // 1. Viterbi over the candidates.
    let idx: Vec<usize> = (0..n).filter(|&i| !samples[i].candidates.is_empty()).collect();
    let mut score: Vec<Vec<f64>> = Vec::with_capacity(idx.len());
    let mut back: Vec<Vec<usize>> = Vec::with_capacity(idx.len());
    for (m, &i) in idx.iter().enumerate() {
        let c = &samples[i].candidates;
        let mut sc = vec![0.0; c.len()];
        let mut bk = vec![0; c.len()];
        for (a, (pa, la)) in c.iter().enumerate() {
            if m == 0 {
                sc[a] = *la;
                continue;
            }
            let j = idx[m - 1];
            let frames = ((samples[i].t - samples[j].t) * 30.0).max(1.0);
            let s = (p.change_deg.to_radians() * frames).max(1e-6);
            let (mut best, mut arg) = (f64::NEG_INFINITY, 0);
            for (b, (pb, _)) in samples[j].candidates.iter().enumerate() {
                let ang = rotation_angle(&pa.r, &pb.r);
                let v = score[m - 1][b] - ang * ang / (2.0 * s * s);
                if v > best {
                    best = v;
                    arg = b;
                }
            }
            sc[a] = best + la;
            bk[a] = arg;
        }
        score.push(sc);
        back.push(bk);
    }
    let mut choice = vec![0usize; idx.len()];
    let last = score.len() - 1;
    choice[last] = (0..score[last].len()).max_by(|&a, &b| score[last][a].total_cmp(&score[last][b])).unwrap_or(0);
    for m in (1..idx.len()).rev() {
        choice[m - 1] = back[m][choice[m]];
    }
    let mut chosen: Vec<Option<Pose>> = vec![None; n];
    for (m, &i) in idx.iter().enumerate() {
        chosen[i] = Some(samples[i].candidates[choice[m]].0);
    }

    // 2. Forward–backward smoothing, twice: the second pass without the outliers of the first.
    let t: Vec<f64> = samples.iter().map(|s| s.t).collect();
    let mut q_prev: Option<Vector4<f64>> = None;
    let quats: Vec<Option<Vector4<f64>>> = chosen
        .iter()
        .map(|c| {
            c.as_ref().map(|pose| {
                let q = UnitQuaternion::from_matrix(&pose.r);
                let mut v = Vector4::new(q.w, q.i, q.j, q.k);
                if let Some(prev) = q_prev {
                    if v.dot(&prev) < 0.0 {
                        v = -v;
                    }
                }
                q_prev = Some(v);
                v
            })
        })
        .collect();
    // Measurement noise: each frame's pose covariance from its corners (σ² (JᵀJ)⁻¹ at the chosen pose,
    // `pose::pose_covariance`), taken to the quaternion's components: a left update exp([δω]×) moves
    // q = (w, u) by δq = ½ (0, δω) ⊗ q = ½ [−uᵀ; w I − [u]×] δω. Per component its variance (the
    // diagonal; each component is smoothed on its own), and the translation's likewise.
    let obj = crate::pose::tag_object_points(side);
    let mut var_q = vec![Vector4::repeat(f64::INFINITY); n];
    let mut var_t = vec![Vector3::repeat(f64::INFINITY); n];
    for i in 0..n {
        let (Some(c), Some(q)) = (chosen[i], quats[i]) else { continue };
        let sc = samples[i].corner_sigma.unwrap_or(p.pose_noise_px).max(p.pose_noise_px);
        let Some(cov) = pose_covariance(camera, &c.r, &c.t, &obj, sc) else { continue };
        let (w, u) = (q[0], Vector3::new(q[1], q[2], q[3]));
        let mut m = SMatrix::<f64, 4, 3>::zeros();
        m.fixed_view_mut::<1, 3>(0, 0).copy_from(&(-0.5 * u.transpose()));
        m.fixed_view_mut::<3, 3>(1, 0).copy_from(&(0.5 * (Matrix3::identity() * w - skew(&u))));
        let cq = m * cov.fixed_view::<3, 3>(0, 0) * m.transpose();
        var_q[i] = Vector4::new(cq[(0, 0)], cq[(1, 1)], cq[(2, 2)], cq[(3, 3)]);
        var_t[i] = Vector3::new(cov[(3, 3)], cov[(4, 4)], cov[(5, 5)]);
    }
    let dist_ref = chosen.iter().flatten().map(|p| p.t.norm()).sum::<f64>() / chosen.iter().flatten().count() as f64;
    // The quaternion's components curve even at a constant angular velocity ω (|q̈| = ω²/4), so the
    // rotation's process noise is the acceleration's plus that curvature, from the measured rotation speed
    // (the largest of the steps into and out of the frame).
    let mut speed = vec![0.0f64; n];
    let measured: Vec<usize> = (0..n).filter(|&i| chosen[i].is_some()).collect();
    for w in measured.windows(2) {
        let (a, b) = (w[0], w[1]);
        let (ra, rb) = (chosen[a].map(|p| p.r), chosen[b].map(|p| p.r));
        if let (Some(ra), Some(rb)) = (ra, rb) {
            let om = rotation_angle(&ra, &rb) / (t[b] - t[a]);
            for s in speed.iter_mut().take(b + 1).skip(a) {
                *s = s.max(om);
            }
        }
    }
    let q_rot: Vec<f64> = speed.iter().map(|om| 0.5 * p.rot_accel + om * om / 4.0).collect();
    // t = −R·C turns with the camera: the same curvature, ω²·|t|.
    let q_trans: Vec<f64> = speed.iter().map(|om| (p.trans_accel + om * om) * dist_ref).collect();
    let mut keep = vec![true; n];
    let mut out_q = vec![Vector4::zeros(); n];
    let mut out_t = vec![Vector3::zeros(); n];
    for pass in 0..2 {
        let mut outlier = vec![false; n];
        for k in 0..4 {
            let z: Vec<Option<f64>> = (0..n).map(|i| if keep[i] { quats[i].map(|q| q[k]) } else { None }).collect();
            let r: Vec<f64> = var_q.iter().map(|v| v[k]).collect();
            let (s, inn) = rts(&t, &z, &r, &q_rot);
            for i in 0..n {
                out_q[i][k] = s[i];
                if inn[i].is_some_and(|v| v.abs() > p.outlier_sigma) {
                    outlier[i] = true;
                }
            }
        }
        for k in 0..3 {
            let z: Vec<Option<f64>> = (0..n).map(|i| if keep[i] { chosen[i].map(|c| c.t[k]) } else { None }).collect();
            let r: Vec<f64> = var_t.iter().map(|v| v[k]).collect();
            let (s, inn) = rts(&t, &z, &r, &q_trans);
            for i in 0..n {
                out_t[i][k] = s[i];
                if inn[i].is_some_and(|v| v.abs() > p.outlier_sigma) {
                    outlier[i] = true;
                }
            }
        }
        if pass == 0 {
            let kept = (0..n).filter(|&i| chosen[i].is_some() && !outlier[i]).count();
            if kept == 0 {
                break;
            }
            keep = outlier.iter().map(|o| !o).collect();
        }
    }
    Ok((0..n)
        .map(|i| {
            let q = out_q[i];
            let uq = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(q[0], q[1], q[2], q[3]));
            Pose { r: uq.to_rotation_matrix().into_inner(), t: out_t[i], reprojection_error: None }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::camera::rodrigues;

    fn pose(rx: f64, ry: f64, tz: f64) -> Pose {
        Pose { r: rodrigues(&Vector3::new(rx, ry, 0.0)), t: Vector3::new(0.0, 0.0, tz), reprojection_error: None }
    }

    #[test]
    fn the_branch_is_decided_over_the_track_and_noise_is_smoothed() {
        // A slow turn; each frame offers the truth (with noise) and a mirror 40° away; on three frames the
        // mirror looks more likely on its own.
        let mut state: u64 = 7;
        let mut r = || {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        };
        let n = 60;
        let truth: Vec<Pose> = (0..n).map(|i| pose(0.3 + 0.004 * i as f64, 0.1, 5.0)).collect();
        let samples: Vec<TrackSample> = (0..n)
            .map(|i| {
                let tp = truth[i];
                let noisy = Pose { r: tp.r * rodrigues(&Vector3::new(0.01 * r(), 0.01 * r(), 0.0)), ..tp };
                let mirror = pose(-0.3 - 0.004 * i as f64, 0.1, 5.0);
                let fooled = [10, 11, 40].contains(&i);
                let (la, lb) = if fooled { (0.0, 3.0) } else { (3.0, 0.0) };
                let mut c = vec![(noisy, la), (mirror, lb)];
                if i == 30 {
                    c.clear(); // a gap
                }
                TrackSample { t: i as f64 / 30.0, candidates: c, corner_sigma: Some(0.2) }
            })
            .collect();
        let cam = Camera::new(Matrix3::new(600.0, 0.0, 320.0, 0.0, 600.0, 240.0, 0.0, 0.0, 1.0), None).unwrap();
        let out = smooth_track(&samples, &cam, 1.0, &SmootherParams::default()).unwrap();
        let raw_err: f64 = (0..n)
            .filter(|&i| i != 30)
            .map(|i| rotation_angle(&samples[i].candidates[0].0.r, &truth[i].r))
            .sum::<f64>()
            / (n - 1) as f64;
        let sm_err: f64 = (0..n).map(|i| rotation_angle(&out[i].r, &truth[i].r)).sum::<f64>() / n as f64;
        for i in 0..n {
            assert!(rotation_angle(&out[i].r, &truth[i].r) < 0.01, "frame {i}: on the wrong branch or off");
        }
        assert!(sm_err < 0.7 * raw_err, "smoothed {sm_err} vs raw {raw_err}");
        assert!(smooth_track(&[], &cam, 1.0, &SmootherParams::default()).is_err());
    }
}
