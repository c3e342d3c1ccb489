//! Frame-to-frame tracking of tags: jitter filtering, bridging detection drop-outs, and a stable choice
//! between the two poses of the planar ambiguity.
//!
//! * [`OneEuro`] — the One-Euro filter (Casiez, Roussel, Vogel, CHI 2012): a first-order low-pass whose
//!   cutoff rises with the signal's speed, so a still tag is smoothed hard and a moving one barely lags.
//!   Time-stamped (variable frame intervals are fine). Coordinates can be grouped into points that share
//!   one cutoff (from the point's speed, not per axis), and all points can share one cutoff (a quad then
//!   moves as a whole and is not distorted by unequal smoothing of its corners).
//! * [`align`] — the bridging aligner: the previous frame's appearance of the tag (the tag square plus a
//!   margin of its plane around it — paper and floor, 1.5 tag sides by default — resampled to a canonical
//!   square) is aligned to the new frame by
//!   inverse-compositional Lucas–Kanade on an 8-dof homography, coarse to fine over a pyramid built on the
//!   region of interest only, with zero-mean/unit-variance intensity normalisation (robust to exposure
//!   changes). It returns the new corners and the normalised cross-correlation of the aligned patches as a
//!   quality score, so that a poor alignment can be rejected.
//! * [`Tracker`] — one [`TagTrack`] per tag ID: state machine *detected → bridged (≤ N frames) → lost*,
//!   constant-velocity prediction of the corners (used to search near the previous position and to
//!   initialise the aligner), corner smoothing, and [`TagTrack::choose_pose`]: among the pose solutions
//!   whose reprojection errors are plausible, the one whose rotation is closest to the previous frame's.
//!
//! One file per concern: `one_euro.rs`, `align.rs`, `tracker.rs`; the small quad helpers they share are
//! here.

use crate::error::{invalid, Result};
use crate::homography::{apply, quad_of, square_to_quad};
use crate::image::ImageView;
use crate::pose::rotation_angle;
use nalgebra::Matrix3;

/// Four image points (x, y): TL, TR, BR, BL.
pub type Quad = [[f64; 2]; 4];

mod align;
mod one_euro;
mod session;
mod smoother;
mod tracker;
pub use align::*;
pub use one_euro::*;
pub use session::*;
pub use smoother::*;
pub use tracker::*;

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

use crate::quad::centre;

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The largest distance between corresponding corners of two quads.
fn max_corner_dist(a: &Quad, b: &Quad) -> f64 {
    (0..4).map(|i| dist(a[i], b[i])).fold(0.0, f64::max)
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
        // A margin the crop holds (the default's 1.5 tag sides reach past it).
        let p = AlignParams { margin: 0.25, ..Default::default() };
        let a = align(&crop.view(), &tag_c, &next.view(), &tag, &p).unwrap();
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
