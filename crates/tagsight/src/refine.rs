//! Stage 5 — subpixel corners from the full-resolution image.
//!
//! Each of the four edges is re-measured along its whole length: at samples spaced about one pixel
//! apart (away from the corners), the intensity profile across the edge is read by bilinear
//! interpolation and the edge is put at the centroid of its dark-to-light derivative (outwards, from
//! the black border to the white paper). A symmetric blur moves no centroid, and with pixel centres at
//! integer coordinates the bilinear profile of a box-sampled step is symmetric about the true edge, so
//! the estimate has no half-pixel bias. A robust total-least-squares line is fitted to the edge points,
//! the window is re-centred on that line and the measurement repeated; the corners are the
//! intersections of adjacent lines.
//!
//! **The border as a ruler.** A gradient centroid is unbiased only for a symmetric edge profile. When
//! the paper clips to white (over-exposure) the white side of every blurred edge is cut off, and the
//! centroid of what is left sits on the black side: the black border looks thinner from both sides by
//! the same δ — its outer edge moves inwards, its inner edge outwards (measured: 0.25 px at 1.6x
//! exposure without blur, 0.7 px with a σ = 0.8 px blur). The tag's geometry says where the inner edge
//! must be: 2 of 8 cells in, along cells 3–4 of every side (always white inside). [`ruler`] measures
//! those inner edges the same way, then finds the four per-side shifts δ for which the outer lines moved
//! out by δ and the inner lines moved in by δ agree with one homography; the corners follow.
//!
//! **The border's forward model.** The ruler needs the ring's two edges apart; once the blur is as wide
//! as the white ring (its shift past 0.12 of the ring), [`border_fit`] fits each side's cross-profile
//! instead — paper → black border → white ring → ID cells, blurred by the side's own edge-spread function
//! (box ⊗ Gaussian: motion blur's projection on that side) and passed through a tone response clipped at
//! a fitted level — with the inner edges placed by the quad's geometry ([`border_model`] has the model).
//! The corners it settles are unbiased under clipping and blur. It runs once a candidate has read as a
//! tag ([`model_corners`], called by the detector when [`Refined::blur_wide`]), so that the many
//! candidates that are not tags never pay for the fit. docs/detect.md, "The border's forward model", has
//! the measurements.

use crate::image::ImageView;
mod border_model;
pub mod pattern;
pub use pattern::{pattern_fit, Pattern, PatternFit};
crate::params! {
    /// Parameters of the refine stage.
    pub struct RefineParams {
        /// Half-width (px) of the first search window across each edge; should cover the error of the
        /// coarse corners (about the decimation factor).
        search_radius: f64 = 2.5,
        /// Number of measure-and-fit passes (>= 1).
        iterations: usize = 2,
        /// Sampling step across the edge (px).
        step: f64 = 0.25,
        /// Widest half-window (px) an edge is read in. A window that does not hold an edge's whole
        /// spread cannot place it (a motion-blurred edge's derivative is a plateau as wide as the streak,
        /// and a window inside it returns its own centre), so while the measured run reaches the window's
        /// ends the window grows, up to this. The detector caps it by the tag's geometry (1.5 cells of
        /// the course tag, one cell of the others: the next edge of the same sign is farther).
        max_radius: f64 = 24.0,
        /// Upper bound on samples per edge (a gated refinement's scout pass takes a quarter of it, see
        /// [`refine_gated`]).
        max_samples: usize = 64,
        /// Use the tag's own border as a ruler to undo the edge shift of clipping and blur (see
        /// [`ruler`]); off: the corners are where the edges' gradient centroids put them.
        ruler: bool = true,
        /// Where the blur is as wide as the white ring (the ruler's premise fails), fit the border's
        /// forward model ([`model_corners`]) to the corners of a tag that has read. Off by default: on the
        /// 1.6x-exposure, 12 px motion-blur renders it halves the corner error (median 0.157 -> 0.078 px,
        /// p90 1.07 -> 0.31; `overexposed_motion` p90 0.69 -> 0.26), but on Tag0.mp4, where nearly every
        /// frame is clipped and blurred, it makes the detector 2-3x slower (9-13 -> 24-27 ms per 1080p
        /// frame) and the corners' frame-to-frame jitter larger (see docs/detect.md).
        border_model: bool = false,
        /// The ruler's shifts are applied only when they exceed this many standard errors of their own
        /// estimate (from the scatter of the inner-edge points), so an unclipped tag keeps corners that
        /// the inner edges' noise would only blur.
        ruler_min_z: f64 = 3.0,
        /// Once a tag has read, fit its corners under the whole marker's forward model ([`pattern_fit`]:
        /// every cell known, every edge inside the tag a measurement). It halves (course tag) to quarters
        /// (tag36h11) the corner error of small blurred tags, for about 1 ms per fitted tag; `false`
        /// keeps the edges' corners, faster on frames of many small tags (docs/detect.md, "The pattern
        /// fit").
        pattern_fit: bool = true,
        /// The pattern fit runs only where the edges alone place the corners worse than this (px, the
        /// mean of [`Refined::sigma`]): sharper than that, the pattern has little to add.
        pattern_min_sigma: f64 = 0.02,
        /// The pattern fit's corners are taken only when its misfit ([`PatternFit::misfit`]: the edges'
        /// residual over the noise) is at most this: about 1 where the model holds. On the `hard` set
        /// every fit up to 2 improved the corners; on a rendered two-tag hand-held clip (streaks,
        /// clipped paper, H.264) 2 let 23 of 600 tags' corners get over 20% worse, 1.5 about half as
        /// many.
        pattern_max_misfit: f64 = 1.5,
        /// The pattern fit declines a tag when more than this fraction of the pixels on its white side
        /// read 255 (or on its black side 0): on clipped, streaked paper it was measured to move the
        /// corners away. Noise alone puts well under 1% of unclipped paper there.
        pattern_max_clipped: f64 = 0.1,
        /// At most this many of a tag's pixels near its pattern's edges are read by the pattern fit (a
        /// pseudo-random subsample of larger tags; the flat ones sparser still).
        pattern_max_pixels: usize = 1500,
    }
}

type P2 = [f64; 2];

/// A line n·p = c with unit normal n pointing from the black side to the white side.
#[derive(Clone, Copy, Debug)]
struct Line {
    n: P2,
    c: f64,
}

/// The corners of the quad whose sides are the lines `outer` (normals outwards) moved by `d[i]` along
/// their normals: corner i where side i - 1 meets side i.
fn shifted_corners(outer: &[Line], d: &[f64; 4]) -> Option<[P2; 4]> {
    let sh: Vec<Line> = (0..4).map(|i| Line { n: outer[i].n, c: outer[i].c + d[i] }).collect();
    let mut c = [[0.0; 2]; 4];
    for i in 0..4 {
        c[i] = intersect(&sh[(i + 3) % 4], &sh[i])?;
    }
    Some(c)
}

fn intersect(a: &Line, b: &Line) -> Option<P2> {
    let det = a.n[0] * b.n[1] - a.n[1] * b.n[0];
    if det.abs() < 1e-9 {
        return None;
    }
    Some([(a.c * b.n[1] - b.c * a.n[1]) / det, (a.n[0] * b.c - b.n[0] * a.c) / det])
}

/// Centroid of the dark-to-light derivative of the profile across the edge through `p` along `n`.
///
/// The profile is read over `±radius`; the edge is the contiguous run of positive derivative around
/// the strongest one (down to 10% of the peak), so the estimate does not depend on where the window
/// sits as long as it holds the whole run: other edges nearby (the border's inner edge has the
/// opposite sign) and wide blur profiles (motion blur makes a plateau) are handled alike. Returns the
/// offset along `n`, the run's total gradient (a weight) and the run's half-width.
pub(crate) fn edge_offset(img: &ImageView, p: P2, n: P2, radius: f64, step: f64) -> Option<(f64, f64)> {
    edge_run(img, p, n, radius, step).map(|(o, m, _)| (o, m))
}

/// How far (a fraction of the peak) the derivative must rise again after a valley for the valley to end
/// an edge's run (see [`edge_run_ends`]).
const LOBE_RISE: f64 = 1.0 / 3.0;

fn edge_run(img: &ImageView, p: P2, n: P2, radius: f64, step: f64) -> Option<(f64, f64, f64)> {
    edge_run_ends(img, p, n, radius, step).map(|(o, m, h, _, _)| (o, m, h))
}

/// [`edge_run`], also returning the profile's two ends (the value at `-radius`, on the black side, and at
/// `+radius`, on the white side): what the edge is between; and whether the run is cut by the window (it
/// reaches an end of the window with a derivative still over half its peak: the edge goes on past it, as
/// a motion-blurred ramp does; a glare tail's derivative there is a small fraction of the peak).
fn edge_run_ends(img: &ImageView, p: P2, n: P2, radius: f64, step: f64) -> Option<(f64, f64, f64, [f64; 2], bool)> {
    const MAX: usize = 160;
    let k = ((radius / step).ceil() as i32).min((MAX as i32 - 1) / 2);
    // The profile's buffers on the stack, zeroed on every call: the usual window (a search radius of a
    // few px, 25 samples) in small ones (zeroing 2 x 1280 bytes was 10% of the call).
    if k <= 15 {
        edge_run_in::<32>(img, p, n, k, step)
    } else {
        edge_run_in::<MAX>(img, p, n, k, step)
    }
}

/// [`edge_run_ends`] with `2k + 1 <= N` samples.
fn edge_run_in<const N: usize>(
    img: &ImageView,
    p: P2,
    n: P2,
    k: i32,
    step: f64,
) -> Option<(f64, f64, f64, [f64; 2], bool)> {
    let mut vals = [0.0f64; N];
    let nv = (2 * k + 1) as usize;
    // Both ends inside (then every sample between is): one check, then unchecked-fast bilinear.
    let s0 = -(k as f64) * step;
    let (x0, y0) = (p[0] + s0 * n[0], p[1] + s0 * n[1]);
    let (x1, y1) = (p[0] - s0 * n[0], p[1] - s0 * n[1]);
    if !crate::image::inside_for_bilinear(img, &[x0, x1], &[y0, y1]) {
        return None;
    }
    let (dx, dy) = (step * n[0], step * n[1]);
    for (i, v) in vals.iter_mut().enumerate().take(nv) {
        *v = crate::image::bilinear_inside(img, x0 + i as f64 * dx, y0 + i as f64 * dy);
    }
    if nv < 3 {
        return None;
    }
    let ng = nv - 1;
    let mut grads = [0.0f64; N];
    let mut peak = 0usize;
    for i in 0..ng {
        grads[i] = vals[i + 1] - vals[i];
        if grads[i] > grads[peak] {
            peak = i;
        }
    }
    let gmax = grads[peak];
    if gmax <= 0.0 {
        return None;
    }
    let floor = 0.1 * gmax;
    let (mut lo, mut hi) = (peak, peak);
    while lo > 0 && grads[lo - 1] > floor {
        lo -= 1;
    }
    while hi + 1 < ng && grads[hi + 1] > floor {
        hi += 1;
    }
    let cut = (lo == 0 && grads[0] > 0.5 * gmax) || (hi == ng - 1 && grads[ng - 1] > 0.5 * gmax);
    // Two edges of the same sign in the run (a one-cell white ring between the black border and a
    // brighter surface beyond it) make two lobes of the derivative, and the centroid of both would sit up
    // to a cell outwards. The run is cut at every valley the derivative falls into and rises from again
    // by a third of the peak; the edge is the first lobe from the black side that holds a third of the
    // run's rise (the border's outer edge is the first rise from black; a noise bump in the black holds
    // little), else the lobe of the peak. A blurred plateau (motion blur) is one lobe.
    let rise = LOBE_RISE * gmax;
    let total = vals[hi + 1] - vals[lo];
    let (mut start, mut top, mut valley) = (lo, lo, lo);
    let mut chosen: Option<(usize, usize)> = None;
    let mut of_peak = (lo, hi);
    for i in lo..=hi + 1 {
        let end_of_lobe = if i > hi {
            Some(hi)
        } else {
            if grads[i] > grads[top] {
                top = i;
            }
            if grads[i] < grads[valley] {
                valley = i;
            }
            (valley > top && grads[top] > grads[valley] + rise && grads[i] > grads[valley] + rise).then_some(valley)
        };
        let Some(end) = end_of_lobe else { continue };
        if (start..=end).contains(&peak) {
            of_peak = (start, end);
        }
        if chosen.is_none() && vals[end + 1] - vals[start] >= total / 3.0 {
            chosen = Some((start, end));
        }
        if i <= hi {
            (start, top, valley) = (end, i, i);
        }
    }
    let (mut lo, mut hi) = chosen.unwrap_or(of_peak);
    // One more interval on each side takes in the tails that fell below the floor (the closed form
    // below is exact whatever the run holds, so a flat extra interval adds nothing but its noise).
    lo = lo.saturating_sub(1);
    hi = (hi + 1).min(ng - 1);
    // Centroid of the derivative over [L, R] in closed form, by parts: (R·v(R) − L·v(L) − ∫v) / (v(R) − v(L)),
    // with the trapezoid rule for ∫v — exact for the piecewise-linear profile bilinear sampling gives,
    // so there is no bias from where the samples fall relative to the pixel grid.
    let pos = |i: usize| (i as f64 - k as f64) * step;
    let (l, r) = (lo, hi + 1);
    let mut integral = 0.0;
    for i in l..r {
        integral += 0.5 * (vals[i] + vals[i + 1]) * step;
    }
    let den = vals[r] - vals[l];
    let num = pos(r) * vals[r] - pos(l) * vals[l] - integral;
    let half = 0.5 * (hi - lo + 1) as f64 * step;
    (den > 0.0).then(|| (num / den, den, half, [vals[0], vals[nv - 1]], cut))
}

/// Robust TLS line through weighted points; normal oriented like `n_hint`.
fn fit_line(pts: &[(P2, f64)], n_hint: P2) -> Option<Line> {
    let mut w_sum = 0.0;
    let (mut mx, mut my) = (0.0, 0.0);
    for &(p, w) in pts {
        w_sum += w;
        mx += w * p[0];
        my += w * p[1];
    }
    if w_sum <= 0.0 || pts.len() < 2 {
        return None;
    }
    mx /= w_sum;
    my /= w_sum;
    let (mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0);
    for &(p, w) in pts {
        let (dx, dy) = (p[0] - mx, p[1] - my);
        sxx += w * dx * dx;
        sxy += w * dx * dy;
        syy += w * dy * dy;
    }
    // Normal = eigenvector of the smallest eigenvalue of the scatter matrix.
    let tr = sxx + syy;
    let det = sxx * syy - sxy * sxy;
    let disc = ((tr * tr / 4.0) - det).max(0.0).sqrt();
    let lmin = tr / 2.0 - disc;
    let (mut nx, mut ny) = if sxy.abs() > 1e-12 {
        (sxy, lmin - sxx)
    } else if sxx < syy {
        (1.0, 0.0)
    } else {
        (0.0, 1.0)
    };
    let norm = (nx * nx + ny * ny).sqrt();
    if norm == 0.0 {
        return None;
    }
    nx /= norm;
    ny /= norm;
    if nx * n_hint[0] + ny * n_hint[1] < 0.0 {
        nx = -nx;
        ny = -ny;
    }
    Some(Line { n: [nx, ny], c: nx * mx + ny * my })
}

/// How many places along an edge `len` px long [`measure_edge`] measures: one per pixel, 4 to
/// `max_samples`.
fn edge_samples(len: f64, params: &RefineParams) -> usize {
    (len.floor() as usize).clamp(4, params.max_samples)
}

/// Measures one edge from corner `a` to corner `b` (the black side on the right of a→b when walking
/// clockwise on screen, i.e. the outward normal is to the left in y-down coordinates).
#[allow(clippy::too_many_arguments)]
fn measure_edge(
    img: &ImageView,
    a: P2,
    b: P2,
    line: Option<Line>,
    radius: f64,
    step: f64,
    params: &RefineParams,
    keep: &dyn Fn(P2) -> bool,
    profile: &mut Profile,
) -> Option<(Line, f64, EdgeNoise, bool)> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let len = (dx * dx + dy * dy).sqrt();
    if len < 2.0 {
        return None;
    }
    let u = [dx / len, dy / len];
    // Clockwise on screen: outward normal is (u.y, -u.x).
    let n = match line {
        Some(l) => l.n,
        None => [u[1], -u[0]],
    };
    let n_samples = edge_samples(len, params);
    // Stay clear of the corners, where the other edge's gradient mixes in.
    let margin = (radius + 0.5).min(0.25 * len);
    let mut pts: Vec<(P2, f64)> = Vec::with_capacity(n_samples);
    let mut halves: Vec<f64> = Vec::with_capacity(n_samples);
    let mut n_cut = 0usize;
    let mut tried = 0usize;
    for i in 0..n_samples {
        let t = margin + (len - 2.0 * margin) * (i as f64 + 0.5) / n_samples as f64;
        let mut p = [a[0] + t * u[0], a[1] + t * u[1]];
        if !keep(p) {
            continue;
        }
        tried += 1;
        if let Some(l) = line {
            // Project onto the current line estimate.
            let d = l.n[0] * p[0] + l.n[1] * p[1] - l.c;
            p = [p[0] - d * l.n[0], p[1] - d * l.n[1]];
        }
        if let Some((off, mass, half, ends, cut)) = edge_run_ends(img, p, n, radius, step) {
            if !profile.admits(ends) {
                continue;
            }
            pts.push(([p[0] + off * n[0], p[1] + off * n[1]], mass));
            halves.push(half);
            n_cut += cut as usize;
        }
    }
    // A masked edge measured over too short a part of its length gives a poorly determined direction: at
    // least 40% of the places tried must measure, and those a quarter of the edge (a side cut by the
    // image's edge is at least half seen; a cover hides at most 0.6 of a side).
    if pts.len() < 3 || pts.len() * 5 < tried * 2 || tried * 4 < n_samples {
        return None;
    }
    let mut l = fit_line(&pts, n)?;
    // One round of outlier rejection: drop points farther than 3x the median residual (min 0.3 px).
    let mut res: Vec<f64> = pts.iter().map(|(p, _)| (l.n[0] * p[0] + l.n[1] * p[1] - l.c).abs()).collect();
    let mut sorted = res.clone();
    sorted.sort_unstable_by(|x, y| x.partial_cmp(y).unwrap());
    let med = sorted[sorted.len() / 2];
    let cut = (3.0 * med).max(0.3);
    let kept: Vec<(P2, f64)> = pts.iter().zip(res.iter_mut()).filter(|(_, r)| **r <= cut).map(|(p, _)| *p).collect();
    if kept.len() >= 3 && kept.len() < pts.len() {
        l = fit_line(&kept, n)?;
    }
    halves.sort_unstable_by(|x, y| x.partial_cmp(y).unwrap());
    let used = if kept.len() >= 3 && kept.len() < pts.len() { &kept } else { &pts };
    let cut = 2 * n_cut > pts.len();
    Some((l, halves[halves.len() / 2], EdgeNoise::of(&l, used), cut))
}

/// The profile check of [`refine_visible`]: an edge sample counts only when its profile runs from about
/// the tag's black to about its paper's white (under an occluder it runs from the occluder to the
/// occluder, or from the occluder to one of them). `levels` (black, white) are learnt from the first
/// pass's samples (their medians: most of the border is seen); `ends` collects them.
#[derive(Clone, Debug, Default)]
struct Profile {
    on: bool,
    levels: Option<[f64; 2]>,
    ends: Vec<[f64; 2]>,
}

impl Profile {
    fn admits(&mut self, ends: [f64; 2]) -> bool {
        if !self.on {
            return true;
        }
        match self.levels {
            None => {
                self.ends.push(ends);
                true
            }
            Some([b, w]) => {
                // Within 35% of the contrast of each level.
                let tol = 0.35 * (w - b);
                w - b > 0.0 && ends[0] <= b + tol && ends[1] >= w - tol
            }
        }
    }

    /// Learns the levels from the samples collected so far.
    fn learn(&mut self) {
        if !self.on || self.levels.is_some() || self.ends.len() < 8 {
            return;
        }
        let med = |k: usize, e: &mut Vec<[f64; 2]>| {
            e.sort_by(|a, b| a[k].total_cmp(&b[k]));
            e[e.len() / 2][k]
        };
        let b = med(0, &mut self.ends);
        let w = med(1, &mut self.ends);
        self.levels = Some([b, w]);
    }
}

/// How well one edge line is known, from the scatter of its edge points about it: the residual variance
/// per point, their number, centroid and spread along the line (the textbook variance of a fitted line).
#[derive(Clone, Copy, Debug, Default)]
struct EdgeNoise {
    s2: f64,
    n: f64,
    centroid: P2,
    sxx: f64,
}

impl EdgeNoise {
    fn of(l: &Line, pts: &[(P2, f64)]) -> EdgeNoise {
        let n = pts.len() as f64;
        let u = [-l.n[1], l.n[0]];
        let (mx, my) = (pts.iter().map(|(p, _)| p[0]).sum::<f64>() / n, pts.iter().map(|(p, _)| p[1]).sum::<f64>() / n);
        let mut ss = 0.0;
        let mut sxx = 0.0;
        for (p, _) in pts {
            let r = l.n[0] * p[0] + l.n[1] * p[1] - l.c;
            ss += r * r;
            let x = (p[0] - mx) * u[0] + (p[1] - my) * u[1];
            sxx += x * x;
        }
        EdgeNoise { s2: ss / (n - 2.0).max(1.0), n, centroid: [mx, my], sxx: sxx.max(1e-9) }
    }

    /// Variance of the line's offset along its normal at point `p` on it.
    fn var_at(&self, l: &Line, p: P2) -> f64 {
        let u = [-l.n[1], l.n[0]];
        let x = (p[0] - self.centroid[0]) * u[0] + (p[1] - self.centroid[1]) * u[1];
        self.s2 / self.n + x * x * self.s2 / self.sxx
    }
}

/// The per-coordinate standard deviation (px) of the corner where lines `a` and `b` meet, from their
/// offset variances there (the corner moves by M⁻¹ (δa, δb), M's rows the two normals).
fn corner_sigma(a: &Line, na: &EdgeNoise, b: &Line, nb: &EdgeNoise, p: P2) -> f64 {
    let det = a.n[0] * b.n[1] - a.n[1] * b.n[0];
    if det.abs() < 1e-9 {
        return f64::INFINITY;
    }
    // M⁻¹ = [[b.n1, -a.n1], [-b.n0, a.n0]] / det; E‖d‖² = Σ_j var_j ‖column j of M⁻¹‖².
    let (va, vb) = (na.var_at(a, p), nb.var_at(b, p));
    let ca = (b.n[1] * b.n[1] + b.n[0] * b.n[0]) / (det * det);
    let cb = (a.n[1] * a.n[1] + a.n[0] * a.n[0]) / (det * det);
    ((va * ca + vb * cb) / 2.0).sqrt()
}

/// The refine stage's result: corners and how well each is known.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Refined {
    /// The corners, in the order given.
    pub corners: [P2; 4],
    /// Per-corner standard deviation of each coordinate (px), from the scatter of the edge points about
    /// the two lines that meet there: the noise level the pose's ambiguity is judged against.
    pub sigma: [f64; 4],
    /// The ruler's premise failed (see [`refine_ruled`]): the blur is about as wide as the border's white
    /// ring. [`model_corners`] can then settle the corners under clipping; the detector calls it once the
    /// tag has read (so that candidates that are not tags never pay for the fit).
    pub blur_wide: bool,
    /// The corners where the edges' gradient centroids put them (before the ruler): [`model_corners`]'s
    /// start.
    pub centroid: [P2; 4],
}

impl Refined {
    /// Corners as given, with a per-corner `sigma`, nothing measured.
    pub fn unrefined(corners: [P2; 4], sigma: [f64; 4]) -> Refined {
        Refined { corners, sigma, blur_wide: false, centroid: corners }
    }
}

/// The border's forward model (see the module doc, [`border_model`] and docs/detect.md) from the
/// centroid corners of [`Refined::centroid`]: the corners unbiased under clipping and blur, or `None` where
/// the model finds no clipping, the cells are under 3 px, or a fit fails or is implausible (then the
/// refine stage's corners stand).
pub fn model_corners(
    img: &ImageView,
    centroid: &[P2; 4],
    params: &RefineParams,
    border: &BorderRuler,
) -> Option<[P2; 4]> {
    let mut lines: [Option<Line>; 4] = [None; 4];
    let mut halves = [0.0f64; 4];
    let mut profile = Profile::default();
    for i in 0..4 {
        let (a, b) = (centroid[i], centroid[(i + 1) % 4]);
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let len = (dx * dx + dy * dy).sqrt();
        if len < 2.0 {
            return None;
        }
        let n = [dy / len, -dx / len];
        let l = Line { n, c: n[0] * a[0] + n[1] * a[1] };
        // The edge profile's half-width, in a window that holds the widest blur the refine stage reads.
        let radius = 2.0 * params.search_radius.max(2.0);
        let (_, half, _, _) = measure_edge(img, a, b, Some(l), radius, params.step, params, &|_| true, &mut profile)?;
        lines[i] = Some(l);
        halves[i] = half;
    }
    let (d, z, corners) = border_fit(img, &lines, &halves, border)?;
    (d.iter().any(|&v| v > 0.0) && z >= params.ruler_min_z).then_some(corners)
}

/// Stage entry point: refines four corners (clockwise on screen) on the full-resolution gray image.
/// Returns `None` when an edge cannot be measured (too short, off the image, no contrast) or the
/// refined quad moved implausibly far from the coarse one.
pub fn refine(img: &ImageView, corners: &[P2; 4], params: &RefineParams) -> Option<[P2; 4]> {
    refine_ruled(img, corners, params, None).map(|r| r.corners)
}

/// Where a marker's black border has a clean inner edge, for [`refine_ruled`]: at `depth` (tag units,
/// from the outer edge) along `span` (tag units along each side), white inside whatever the ID.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct BorderRuler {
    /// Depth of the border's inner edge (the border width), in tag sides.
    pub depth: f64,
    /// The stretch of each side (from its first corner, in tag sides) where the cells inside the
    /// border are always white.
    pub span: (f64, f64),
    /// The distance (tag sides) from the inner edge to the nearest other edge on either side of it
    /// (the window it is read in stays inside).
    pub clear: f64,
}

impl BorderRuler {
    /// The course tag: a 2-of-8-cell border; cells 3–4 of the ring inside it are always white.
    pub const COURSE: BorderRuler = BorderRuler { depth: 2.0 / 8.0, span: (3.0 / 8.0, 5.0 / 8.0), clear: 1.0 / 8.0 };
}

/// [`refine`], then (with a `ruler` and `params.ruler`) the border as a ruler: see the module doc.
pub fn refine_ruled(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    border: Option<&BorderRuler>,
) -> Option<Refined> {
    refine_with(img, corners, params, border, &|_, _| true)
}

/// [`refine`] measuring each edge only where `keep(edge, point)` holds: edge `i` runs from corner `i`
/// to corner `i + 1`, `point` is the sample's image position on the current edge estimate. A marker
/// whose black border is one cell wide can be measured where the cell inside the border is black too,
/// so that the border's inner edge (blurred into the outer one on small markers) does not pull the
/// outer edge's centroid. An edge left with fewer than 3 samples is measured whole.
pub fn refine_where(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    keep: &dyn Fn(usize, P2) -> bool,
) -> Option<[P2; 4]> {
    refine_with(img, corners, params, None, keep).map(|r| r.corners)
}

/// The refine stage in full: edges measured where `keep` holds ([`refine_where`]), then the border as
/// a ruler when one is given ([`refine_ruled`]); corners and their sigmas.
pub fn refine_with(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    border: Option<&BorderRuler>,
    keep: &dyn Fn(usize, P2) -> bool,
) -> Option<Refined> {
    refine_full(img, corners, params, border, keep, false, None)
}

/// [`refine_with`] for a partly covered border (see [`crate::quad`]): edges measured where `keep` holds
/// (the stretches the contour showed), and of those only the samples whose profile runs from the tag's
/// black to its paper's white (levels learnt from the first pass), so a cover the contour did not show
/// gives no edge points either. At least 3 passes.
pub fn refine_visible(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    border: Option<&BorderRuler>,
    keep: &dyn Fn(usize, P2) -> bool,
) -> Option<Refined> {
    refine_gated(img, corners, params, border, Some(keep), None)
}

/// The detector's refine stage: [`refine_ruled`], or with `visible` [`refine_visible`]; and `gate`, a test
/// of a scout pass's corners (pass 1 with a quarter of the samples: already within a fraction of a
/// pixel) that the caller can use to stop there: when it returns false, the refinement proper is not
/// run and the result is `None`. With `None`, or a single pass, there is no scout.
pub fn refine_gated(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    border: Option<&BorderRuler>,
    visible: Option<&dyn Fn(usize, P2) -> bool>,
    gate: Option<Gate>,
) -> Option<Refined> {
    match visible {
        Some(keep) => {
            let p = RefineParams { iterations: params.iterations.max(3), ..params.clone() };
            refine_full(img, corners, &p, border, keep, true, gate)
        }
        None => refine_full(img, corners, params, border, &|_, _| true, false, gate),
    }
}

/// A test of a quad's corners that can stop its refinement (see [`refine_gated`]).
pub type Gate<'a> = &'a mut dyn FnMut(&[P2; 4]) -> bool;

/// The state the refine stage's passes carry from one to the next.
#[derive(Clone)]
struct Passes {
    profile: Profile,
    lines: [Option<Line>; 4],
    noise: [EdgeNoise; 4],
    c: [P2; 4],
    radius: [f64; 4],
    widest: f64,
    halves: [f64; 4],
}

impl Passes {
    fn new(corners: &[P2; 4], params: &RefineParams, check_profile: bool) -> Self {
        Passes {
            profile: Profile { on: check_profile, ..Default::default() },
            lines: [None; 4],
            noise: [EdgeNoise::default(); 4],
            c: *corners,
            radius: [params.search_radius; 4],
            widest: params.search_radius,
            halves: [0.0; 4],
        }
    }

    /// One pass: every edge measured about the current corners (`step` px across it), the corners
    /// moved to where the fitted lines meet.
    fn run(
        &mut self,
        img: &ImageView,
        params: &RefineParams,
        step: f64,
        keep: &dyn Fn(usize, P2) -> bool,
    ) -> Option<()> {
        let max_radius = params.max_radius.max(params.search_radius);
        let c = self.c;
        let mut new_lines = [None; 4];
        for i in 0..4 {
            let (a, b) = (c[i], c[(i + 1) % 4]);
            let (line, profile) = (self.lines[i], &mut self.profile);
            let mut measure = |r: f64| {
                // At most 128 samples across: the step grows with a wide window.
                let st = step.max(r / 64.0);
                match measure_edge(img, a, b, line, r, st, params, &|pt| keep(i, pt), profile) {
                    Some(m) => Some(m),
                    None => measure_edge(img, a, b, line, r, st, params, &|_| true, profile),
                }
            };
            let (mut l, mut half, mut nz, mut cut) = measure(self.radius[i])?;
            // Most of the edge's runs are cut by the window: the edge is wider than it (motion blur), so read
            // it again in a window that holds it, up to `max_radius`.
            while cut && self.radius[i] < max_radius {
                self.radius[i] = (2.0 * self.radius[i]).min(max_radius);
                self.widest = self.widest.max(self.radius[i]);
                match measure(self.radius[i]) {
                    Some(m) => (l, half, nz, cut) = m,
                    None => break,
                }
            }
            self.halves[i] = half;
            self.noise[i] = nz;
            new_lines[i] = Some(l);
            self.radius[i] = (half + 1.5).clamp(1.5, max_radius.max(params.search_radius.max(2.0) * 2.0));
        }
        for i in 0..4 {
            // Corner i joins edge i-1 (into it) and edge i (out of it).
            self.c[i] = intersect(new_lines[(i + 3) % 4].as_ref().unwrap(), new_lines[i].as_ref().unwrap())?;
        }
        self.lines = new_lines;
        self.profile.learn();
        Some(())
    }
}

fn refine_full(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    border: Option<&BorderRuler>,
    keep: &dyn Fn(usize, P2) -> bool,
    check_profile: bool,
    gate: Option<Gate>,
) -> Option<Refined> {
    // Pass 1 searches the whole window coarsely; later passes sit on the fitted line, with a window
    // that holds the measured edge profile (half-width + 1.5 px) and a fine step.
    let mut st = Passes::new(corners, params, check_profile);
    let coarse_step = (2.0 * params.step).min(0.5);
    // The gate first sees a scout pass: pass 1 with a quarter of the samples along each edge, which
    // brings the corners within a fraction of a pixel too. Every candidate quad pays for it, most of
    // them texture that the gate turns away; a quad it lets through is refined from its coarse corners
    // as if there had been no scout (a scout that fails to measure decides nothing).
    // On a quad whose edges all get as many samples from it as from pass 1 the scout *is* pass 1, and is
    // kept.
    let mut first = 0;
    if let (Some(gate), true) = (gate, params.iterations > 1) {
        let mut scout = st.clone();
        let sp = RefineParams { max_samples: (params.max_samples / 4).max(8), ..params.clone() };
        let is_pass_1 = (0..4).all(|i| {
            let (a, b) = (corners[i], corners[(i + 1) % 4]);
            let len = (a[0] - b[0]).hypot(a[1] - b[1]);
            edge_samples(len, &sp) == edge_samples(len, params)
        });
        let measured = scout.run(img, &sp, coarse_step, keep).is_some();
        if measured && !gate(&scout.c) || !measured && is_pass_1 {
            return None;
        }
        if is_pass_1 {
            (st, first) = (scout, 1);
        }
    }
    for it in first..params.iterations.max(1) {
        st.run(img, params, if it == 0 { coarse_step } else { params.step }, keep)?;
    }
    let Passes { lines, noise, mut c, widest, halves, .. } = st;
    let centroid = c;
    let mut blur_wide = false;
    if let (true, Some(b)) = (params.ruler, border) {
        if let Some(rc) = ruler_shifts(img, &lines, &halves, params, b, &mut blur_wide) {
            c = rc;
        }
    }
    // A corner moves from the coarse one by at most about the window it was measured in.
    let limit = 2.0 * widest + 1.5;
    for i in 0..4 {
        let d = ((c[i][0] - corners[i][0]).powi(2) + (c[i][1] - corners[i][1]).powi(2)).sqrt();
        if !d.is_finite() || d > limit {
            return None;
        }
    }
    let ls: Vec<Line> = lines.iter().map(|l| l.expect("four lines after a pass")).collect();
    let sigma: [f64; 4] =
        std::array::from_fn(|i| corner_sigma(&ls[(i + 3) % 4], &noise[(i + 3) % 4], &ls[i], &noise[i], c[i]));
    Some(Refined { corners: c, sigma, blur_wide, centroid })
}

/// Where the border's inner edge lies in tag units for edge i of the quad (edge 0 from corner 0 to 1 is
/// v = 0, edge 1 is u = 1, …): the point at `t` ∈ [0, 1] along the ruler's span, at its depth.
fn inner_point(b: &BorderRuler, edge: usize, t: f64) -> P2 {
    let a = b.span.0 + t * (b.span.1 - b.span.0);
    let (d, e) = (b.depth, 1.0 - b.depth);
    match edge {
        0 => [a, d],
        1 => [e, a],
        2 => [1.0 - a, e],
        _ => [d, 1.0 - a],
    }
}

/// Stage 5b, while the blur is narrower than the white ring — the border as a ruler (see the module doc). `lines`: the four outer edge lines (normals
/// outwards). Returns the corrected corners, or `None` when the inner edges cannot be measured (cells
/// under 3 px, no contrast) or the shifts are not significant (below `ruler_min_z` standard errors); `blurred` is set when the
/// ruler's premise fails because the blur is too wide for the ring.
fn ruler_shifts(
    img: &ImageView,
    lines: &[Option<Line>; 4],
    halves: &[f64; 4],
    params: &RefineParams,
    b: &BorderRuler,
    blurred: &mut bool,
) -> Option<[P2; 4]> {
    let outer: Vec<Line> = lines.iter().copied().collect::<Option<Vec<_>>>()?;
    let corners_of = |d: &[f64; 4]| shifted_corners(&outer, d);
    let c0 = corners_of(&[0.0; 4])?;
    let h0 = crate::homography::square_to_quad(&c0)?;
    // Measure the inner edges (black border → white ring, read inwards) across cells 3–4 of each side.
    let mut inner = [Line { n: [0.0; 2], c: 0.0 }; 4];
    let mut se = [0.0f64; 4];
    let mut min_room = f64::INFINITY;
    // Clipping moves an edge's centroid by less than the half-width of its blurred profile.
    let mut max_shift = [0.0f64; 4];
    for i in 0..4 {
        let p0 = crate::homography::apply(&h0, inner_point(b, i, 0.0))?;
        let p1 = crate::homography::apply(&h0, inner_point(b, i, 1.0))?;
        // Pixels per tag side here, and the room to the nearest other edge in pixels.
        let scale = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt() / (b.span.1 - b.span.0);
        let room = b.clear * scale;
        if room < 3.0 {
            return None;
        }
        min_room = min_room.min(room);
        let radius = 0.45 * room;
        let n_in = [-outer[i].n[0], -outer[i].n[1]];
        let n_samples = ((scale * (b.span.1 - b.span.0)) as usize).clamp(4, params.max_samples);
        let mut pts: Vec<(P2, f64)> = Vec::with_capacity(n_samples);
        let mut inner_halves: Vec<f64> = Vec::with_capacity(n_samples);
        for k in 0..n_samples {
            let t = 0.1 + 0.8 * (k as f64 + 0.5) / n_samples as f64;
            let p = crate::homography::apply(&h0, inner_point(b, i, t))?;
            if let Some((off, mass, half)) = edge_run(img, p, n_in, radius, params.step) {
                pts.push(([p[0] + off * n_in[0], p[1] + off * n_in[1]], mass));
                inner_halves.push(half);
            }
        }
        if pts.len() < 4 {
            return None;
        }
        // Both edges' profiles must fit inside the inner edge's window (a blur wider than the white ring
        // mixes in the ID cells, and the ruler's premise — the same shift at both edges — fails).
        inner_halves.sort_unstable_by(|x, y| x.total_cmp(y));
        let inner_half = inner_halves[inner_halves.len() / 2];
        if inner_half.max(halves[i]) > 0.8 * radius {
            *blurred = true;
            return None;
        }
        max_shift[i] = halves[i].max(inner_half);
        let l = fit_line(&pts, outer[i].n)?;
        let res: Vec<f64> = pts.iter().map(|(p, _)| l.n[0] * p[0] + l.n[1] * p[1] - l.c).collect();
        let var = res.iter().map(|r| r * r).sum::<f64>() / (res.len() - 2) as f64;
        se[i] = (var / res.len() as f64).sqrt();
        inner[i] = l;
    }
    // r_i(δ): the inner line the homography of the shifted outer lines predicts at the middle of side i,
    // minus the measured inner line shifted inwards by δ_i (signed along the outward normal).
    let mids: [P2; 4] =
        [inner_point(b, 0, 0.5), inner_point(b, 1, 0.5), inner_point(b, 2, 0.5), inner_point(b, 3, 0.5)];
    let resid = |d: &[f64; 4]| -> Option<[f64; 4]> {
        let h = crate::homography::square_to_quad(&corners_of(d)?)?;
        let mut r = [0.0; 4];
        for i in 0..4 {
            let m = crate::homography::apply(&h, mids[i])?;
            // The measured inner line (normal outwards, like the outer one), moved inwards by δ_i.
            let l = &inner[i];
            r[i] = l.n[0] * m[0] + l.n[1] * m[1] - (l.c - d[i]);
        }
        Some(r)
    };
    let mut d = [0.0f64; 4];
    for _ in 0..3 {
        let r = resid(&d)?;
        let mut j = nalgebra::Matrix4::<f64>::zeros();
        let eps = 1e-3;
        for k in 0..4 {
            let mut dk = d;
            dk[k] += eps;
            let rk = resid(&dk)?;
            for i in 0..4 {
                j[(i, k)] = (rk[i] - r[i]) / eps;
            }
        }
        let step = j.lu().solve(&nalgebra::Vector4::from(r))?;
        for k in 0..4 {
            d[k] -= step[k];
        }
    }
    // The blur that moves an edge by δ spans at least 2δ; as 2δ nears 0.4 of the white ring, the ring's two
    // edges (border and ID cells) blur into each other and the premise fails (on the stress renders, valid
    // shifts stay under 0.15 of the ring and the failures are above 0.3). Past 0.12 of the ring the border
    // model takes over ([`border_fit`]): chosen on 1.6x renders of 60–200 px tags, where the model's
    // corners are the better ones above it (with 12 px of motion blur, p90 0.45 → 0.31 px when the switch
    // moved from 0.2 to 0.12) and the ruler's below (6 px of blur: p90 0.032 → 0.025 px; no blur: as before);
    // when the model finds no clipping, the ruler's corners stand up to 0.2.
    // Nor can clipping move an edge's centroid by more than its profile's half-width.
    if (0..4).any(|i| !d[i].is_finite() || d[i].abs() > max_shift[i].min(0.2 * min_room)) {
        *blurred = (0..4).any(|i| d[i].abs() > 0.2 * min_room);
        return None;
    }
    // Past 0.12 of the ring the ruler's corners are a fallback: the model is tried first.
    *blurred = (0..4).any(|i| d[i].abs() > 0.12 * min_room);
    // Significance: δ_i is about 2/3 of the inner line's misfit, so its standard error ~ se_i.
    let z = (0..4).map(|i| d[i].abs() / se[i].max(1e-6)).fold(0.0f64, f64::max);
    if z < params.ruler_min_z {
        return None;
    }
    corners_of(&d)
}

/// A point of edge `edge`'s strip in tag units (edge 0 from corner 0 to 1 is v = 0, edge 1 is u = 1, …):
/// at `a` along the side (from its first corner) and `depth` in from the outer edge.
fn tag_point(edge: usize, a: f64, depth: f64) -> P2 {
    let (d, e) = (depth, 1.0 - depth);
    match edge {
        0 => [a, d],
        1 => [e, a],
        2 => [1.0 - a, e],
        _ => [d, 1.0 - a],
    }
}

/// The distance along the ray `p + s·n` to the image under `h` of the tag line of edge `edge` at `depth`.
fn ray_to_depth(h: &nalgebra::Matrix3<f64>, edge: usize, depth: f64, p: P2, n: P2) -> Option<f64> {
    let q0 = crate::homography::apply(h, tag_point(edge, 0.0, depth))?;
    let q1 = crate::homography::apply(h, tag_point(edge, 1.0, depth))?;
    let (dx, dy) = (q1[0] - q0[0], q1[1] - q0[1]);
    // Line normal (any sign): (−dy, dx); solve ((p + s n) − q0) · ln = 0.
    let ln = [-dy, dx];
    let den = n[0] * ln[0] + n[1] * ln[1];
    if den.abs() < 1e-9 {
        return None;
    }
    Some(((q0[0] - p[0]) * ln[0] + (q0[1] - p[1]) * ln[1]) / den)
}

/// Bilinear sample, `None` outside the image.
#[inline]
fn sample(img: &ImageView, x: f64, y: f64) -> Option<f64> {
    if !(x >= 0.0 && y >= 0.0 && x < img.width as f64 - 1.0 && y < img.height as f64 - 1.0) {
        return None;
    }
    let (xi, yi) = (x as usize, y as usize);
    let (fx, fy) = (x - xi as f64, y - yi as f64);
    let (st, ch) = (img.stride, img.channels);
    let o = yi * st + xi * ch;
    let d = img.data;
    let (a, b, c, e) = (d[o] as f64, d[o + ch] as f64, d[o + st] as f64, d[o + st + ch] as f64);
    Some((a + (b - a) * fx) * (1.0 - fy) + (c + (e - c) * fx) * fy)
}

/// Reads side `i`'s cross-profile (see [`border_model`]) along the ring span, under the quad's homography
/// `h`: `rows` rows across the side, spread over the middle `keep` (a fraction) of the span, each sampled
/// along the inward normal every `step` px, with where the border's and the ring's inner edges cross it.
#[allow(clippy::too_many_arguments)]
fn read_side(
    img: &ImageView,
    h: &nalgebra::Matrix3<f64>,
    outer: &Line,
    i: usize,
    b: &BorderRuler,
    half: f64,
    rows: usize,
    keep: f64,
    step: f64,
) -> Option<border_model::SideProfile> {
    let n_in = [-outer.n[0], -outer.n[1]];
    let mut geo = Vec::with_capacity(rows);
    for k in 0..rows {
        let t = 0.5 * (b.span.0 + b.span.1) + keep * (b.span.1 - b.span.0) * ((k as f64 + 0.5) / rows as f64 - 0.5);
        let p = crate::homography::apply(h, tag_point(i, t, 0.0))?;
        let bk = ray_to_depth(h, i, b.depth, p, n_in)?;
        let bck = ray_to_depth(h, i, b.depth + b.clear, p, n_in)?;
        if !(bk > 0.0 && bck > bk) {
            return None;
        }
        geo.push((p, bk, bck));
    }
    let (bmin, bcmax) = geo.iter().fold((f64::INFINITY, 0.0f64), |(m, x), g| (m.min(g.1), x.max(g.2)));
    let cell = geo.iter().map(|g| g.2 - g.1).fold(f64::INFINITY, f64::min);
    // Outside: the outer edge's profile and 3 px, at most 0.9 of a cell (the paper margin is at least
    // about a cell); inside: past the ring into the ID cells by the profile and 2 px, at most half a cell.
    let s_out = (half + 3.0).min(0.9 * cell);
    let s_in = bcmax + (half + 2.0).min(0.5 * cell);
    debug_assert!(bmin > 0.0);
    let j0 = -(s_out / step).ceil() as i64;
    let j1 = (s_in / step).ceil() as i64;
    let nb = (j1 - j0 + 1) as usize;
    let mut out = Vec::with_capacity(rows);
    for &(p, bk, bck) in &geo {
        let y = (0..nb)
            .map(|jj| {
                let s = (j0 + jj as i64) as f64 * step;
                sample(img, p[0] + s * n_in[0], p[1] + s * n_in[1]).unwrap_or(f64::NAN)
            })
            .collect();
        out.push(border_model::Row { y, b: bk, bc: bck });
    }
    Some(border_model::SideProfile {
        s0: j0 as f64 * step,
        h: step,
        rows: out,
        kb: 1.0 - b.depth,
        kc: 1.0 - b.depth - b.clear,
    })
}

/// The fitted tone clips (see [`border_fit`]): the white A + G above the clip C by 5% of the contrast,
/// and C at the sensor's top (245 or more).
fn clips(p: &[f64]) -> bool {
    p[5] >= 245.0 && p[3] + p[4] > p[5] + 0.05 * p[4]
}

/// Stage 5b — the border's forward model (see the module doc and [`border_model`]). `lines`: the four
/// outer edge lines (normals outwards) from the gradient centroids; `halves`: their profiles'
/// half-widths. Each side's cross-profile along the ring span is fitted under its own edge-spread function
/// and the tag's tone response; the outer lines move to the fitted edges, the quad's geometry (where the
/// inner edges are) is re-derived from them and the fit repeated. Returns the per-side shifts (outwards),
/// their largest significance (in standard errors) and the shifted corners; `None` when the cells are
/// under 3 px, a fit fails, no side's tone clips, or a shift is implausible.
fn border_fit(
    img: &ImageView,
    lines: &[Option<Line>; 4],
    halves: &[f64; 4],
    b: &BorderRuler,
) -> Option<([f64; 4], f64, [P2; 4])> {
    let outer: Vec<Line> = lines.iter().copied().collect::<Option<Vec<_>>>()?;
    let corners_of = |d: &[f64; 4]| shifted_corners(&outer, d);
    let mut d = [0.0f64; 4];
    let mut fits: [Option<border_model::SideFit>; 4] = [None; 4];
    let mut cell_px = f64::INFINITY;
    for pass in 0..3 {
        let c = corners_of(&d)?;
        let h = crate::homography::square_to_quad(&c)?;
        let mut moved = 0.0f64;
        for i in 0..4 {
            let line = Line { n: outer[i].n, c: outer[i].c + d[i] };
            let p0 = crate::homography::apply(&h, tag_point(i, b.span.0, 0.0))?;
            let p1 = crate::homography::apply(&h, tag_point(i, b.span.1, 0.0))?;
            let span_px = ((p1[0] - p0[0]).powi(2) + (p1[1] - p0[1]).powi(2)).sqrt();
            let cell = b.clear * span_px / (b.span.1 - b.span.0);
            if cell < 3.0 {
                return None;
            }
            cell_px = cell_px.min(cell);
            // Blur along the side mixes the orientation cells at the span's ends into the ring: the rows stay
            // clear of them by the along-side blur, the profile half-width of the adjacent sides.
            let along = halves[(i + 1) % 4].max(halves[(i + 3) % 4]) + 1.0;
            let keep = ((span_px - 2.0 * along) / span_px).clamp(0.1, 0.8);
            let rows = ((keep * span_px) as usize).clamp(4, 5);
            let pr = read_side(img, &h, &line, i, b, halves[i], rows, keep, 0.5)?;
            // A side that never reaches the sensor's top cannot be clipped: its centroid is unbiased and
            // stays (and the fit is not spent on it).
            let top = pr.rows.iter().flat_map(|r| r.y.iter().copied()).filter(|v| v.is_finite()).fold(0.0, f64::max);
            if (pass == 0 && top < 245.0) || (pass > 0 && fits[i].is_none()) {
                continue;
            }
            let start = match fits[i] {
                Some(f) => f.restart(),
                None => {
                    // Ink from the middle of the border, the clip from the brightest sample, the blur from
                    // the centroid run's half-width (box ± 2σ).
                    let r0 = &pr.rows[0];
                    let mid = ((0.5 * r0.b - pr.s0) / pr.h) as usize;
                    let a = r0.y[mid.min(r0.y.len() - 1)];
                    border_model::start(a, top, (2.0 * halves[i] - 2.0).max(0.5))
                }
            };
            let f = border_model::fit_side(&pr, start, if pass == 0 { 20 } else { 6 })?;
            // The fitted edge is e inwards of the current line: the line moves by −e along its outward normal.
            d[i] -= f.p[0];
            moved = moved.max(f.p[0].abs());
            fits[i] = Some(f);
        }
        // No side's tone clips after the first fit: nothing for the model to correct (see below).
        if pass == 0 && !fits.iter().any(|f| f.is_some_and(|f| clips(&f.p))) {
            return None;
        }
        if moved < 0.005 {
            break;
        }
    }
    // Without clipping the model's profile is symmetric about each edge and its centroid is already where
    // the model puts it: a tag none of whose sides' fitted tone clips (the white, A + G, above the clip C
    // by 5% of the contrast) is left to the ruler and the centroids.
    // The clip must also be the sensor's (C at the top of the 8-bit range, 245 or more): over flat,
    // unclipped paper a slightly lower C with a larger gain fits about as well, and is not evidence.
    if !fits.iter().any(|f| f.is_some_and(|f| clips(&f.p))) {
        return None;
    }
    // Where more than half of a clipped ramp is hidden ((C − A) / G under 0.5: paper exposed past about
    // 2x), the edge rests on extrapolating the ramp's foot; on renders at 2.5x with 18 px of blur the fit
    // was 3 px off. Those tags are left to the ruler and the centroids (and the decoder's bloom stretch).
    if fits.iter().any(|f| f.is_some_and(|f| clips(&f.p) && (f.p[5] - f.p[3]) < 0.5 * f.p[4])) {
        return None;
    }
    // Clipping moves a centroid inwards (onto the black side), never out: a side the model would move
    // inwards keeps its centroid line too.
    for di in d.iter_mut() {
        if *di < 0.0 {
            *di = 0.0;
        }
    }
    // And by less than its profile's half-width and less than half a cell.
    if (0..4).any(|i| !d[i].is_finite() || d[i] > (halves[i] + 1.0).min(0.5 * cell_px)) {
        return None;
    }
    let z = (0..4)
        .filter(|&i| d[i] > 0.0)
        .map(|i| d[i].abs() / fits[i].map_or(f64::INFINITY, |f| f.se_e).max(1e-6))
        .fold(0.0f64, f64::max);
    Some((d, z, corners_of(&d)?))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Exact area-sampled image of a dark convex polygon (value 20) on white (230), 16x16 samples.
    pub fn render_polygon(w: usize, h: usize, poly: &[P2; 4]) -> Vec<u8> {
        let inside = |x: f64, y: f64| {
            (0..4).all(|i| {
                let a = poly[i];
                let b = poly[(i + 1) % 4];
                (b[0] - a[0]) * (y - a[1]) - (b[1] - a[1]) * (x - a[0]) >= 0.0
            })
        };
        crate::testutil::supersample(w, h, 16, |x, y| if inside(x, y) { 20.0 } else { 230.0 })
    }

    #[test]
    fn refines_exact_render_to_hundredths() {
        let poly = [[20.3, 15.7], [70.6, 22.1], [64.2, 71.9], [13.8, 63.4]];
        let (w, h) = (90, 90);
        let d = render_polygon(w, h, &poly);
        let img = ImageView::gray(&d, w, h).unwrap();
        let coarse = [[21.0, 16.5], [69.5, 23.0], [63.0, 71.0], [14.5, 62.5]];
        let r = refine(&img, &coarse, &RefineParams::default()).expect("refined");
        for i in 0..4 {
            let e = ((r[i][0] - poly[i][0]).powi(2) + (r[i][1] - poly[i][1]).powi(2)).sqrt();
            assert!(e < 0.03, "corner {i}: {:?} vs {:?} ({e})", r[i], poly[i]);
        }
    }

    #[test]
    fn the_gate_sees_a_scout_pass_and_changes_nothing_it_lets_through() {
        // The scout's corners are already within a fraction of a pixel; a quad the gate turns away is
        // not refined; one it lets through is refined exactly as without a gate (from its coarse
        // corners, or from the scout where that is pass 1).
        let poly = [[20.3, 15.7], [70.6, 22.1], [64.2, 71.9], [13.8, 63.4]];
        let (w, h) = (90, 90);
        let d = render_polygon(w, h, &poly);
        let img = ImageView::gray(&d, w, h).unwrap();
        let coarse = [[21.0, 16.5], [69.5, 23.0], [63.0, 71.0], [14.5, 62.5]];
        let p = RefineParams { ruler: false, ..RefineParams::default() };
        let mut seen = None;
        let mut no = |q: &[P2; 4]| {
            seen = Some(*q);
            false
        };
        assert!(refine_gated(&img, &coarse, &p, None, None, Some(&mut no)).is_none());
        let scout = seen.expect("the gate was asked");
        for i in 0..4 {
            let e = (scout[i][0] - poly[i][0]).hypot(scout[i][1] - poly[i][1]);
            assert!(e < 0.25, "scout corner {i}: {e} px off");
        }
        // That quad, and one of 14 px sides, where the scout is pass 1 itself and is kept.
        let small = [[30.3, 30.7], [44.6, 31.1], [44.2, 45.4], [29.8, 44.9]];
        let small_coarse = [[30.8, 31.2], [44.1, 31.5], [43.7, 44.9], [30.2, 44.4]];
        for (truth, coarse) in [(poly, coarse), (small, small_coarse)] {
            let d = render_polygon(w, h, &truth);
            let img = ImageView::gray(&d, w, h).unwrap();
            let gated = refine_gated(&img, &coarse, &p, None, None, Some(&mut |_| true)).expect("refined");
            let plain = refine_gated(&img, &coarse, &p, None, None, None).expect("refined");
            assert_eq!(gated.corners, plain.corners);
        }
    }

    #[test]
    fn the_window_grows_to_hold_a_motion_blurred_edge() {
        // A dark quad blurred along x by a 15 px box (linear motion): its left and right edges are ramps
        // 15 px wide, three times the window the refine stage starts with. A window inside the ramp sees a
        // flat derivative and returns its own centre (the coarse edge); grown to hold the ramp it finds the
        // ramp's middle, the true edge (no clipping here, so the centroid is unbiased).
        let poly = [[30.4, 20.3], [110.7, 22.6], [108.2, 101.9], [28.1, 99.5]];
        let (w, h) = (140, 122);
        let sharp = render_polygon(w, h, &poly);
        let blur = 7i64; // offsets -7..=7: a 15 px box
        let mut d = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut acc = 0.0;
                for o in -blur..=blur {
                    let xx = (x as i64 + o).clamp(0, w as i64 - 1) as usize;
                    acc += sharp[y * w + xx] as f64;
                }
                d[y * w + x] = (acc / (2 * blur + 1) as f64).round() as u8;
            }
        }
        let img = ImageView::gray(&d, w, h).unwrap();
        // Coarse corners 2 px inside on the blurred sides, as a threshold of the ramp might put them.
        let coarse = [[32.4, 21.3], [108.7, 23.6], [106.2, 100.9], [30.1, 98.5]];
        let err = |r: &[P2; 4]| {
            (0..4).map(|i| ((r[i][0] - poly[i][0]).powi(2) + (r[i][1] - poly[i][1]).powi(2)).sqrt()).fold(0.0, f64::max)
        };
        let grown = refine(&img, &coarse, &RefineParams::default()).expect("refined");
        assert!(err(&grown) < 0.2, "grown window: {grown:?} vs {poly:?} ({})", err(&grown));
        // The window held at its old limit (5 px) cannot place the edge.
        let held = refine(&img, &coarse, &RefineParams { max_radius: 5.0, ..RefineParams::default() });
        assert!(held.is_none_or(|r| err(&r) > 1.0), "a 5 px window placed a 15 px ramp: {held:?}");
    }

    #[test]
    fn a_second_edge_beyond_a_thin_ring_does_not_pull_the_edge() {
        // Black border (20) | a 2.25 px ring (150) | a brighter surface (255), blurred (sigma 0.6 px, a
        // logistic step, symmetric): the profile rises twice. The edge is the first rise, at x = 20.3; the
        // centroid of both rises would sit about 1 px outwards. (At sigma 0.8 px the derivative rises again
        // by only 0.26 of its peak after the valley: one run, as a blurred plateau.)
        let (w, h) = (48, 16);
        let step = |x: f64, at: f64| 1.0 / (1.0 + (-1.702 * (x - at) / 0.6).exp());
        let d: Vec<u8> = (0..w * h)
            .map(|i| {
                let x = (i % w) as f64;
                (20.0 + 130.0 * step(x, 20.3) + 105.0 * step(x, 22.55)).round() as u8
            })
            .collect();
        let img = ImageView::gray(&d, w, h).unwrap();
        let (off, _) = edge_offset(&img, [21.0, 8.0], [1.0, 0.0], 2.5, 0.25).unwrap();
        assert!((21.0 + off - 20.3).abs() < 0.1, "edge at {}", 21.0 + off);
    }

    #[test]
    fn axis_aligned_edges_have_no_half_pixel_bias() {
        // Edges exactly at pixel boundaries (x.5) and at pixel centres (integers).
        for poly in [
            [[10.5, 10.5], [40.5, 10.5], [40.5, 40.5], [10.5, 40.5]],
            [[10.0, 10.0], [40.0, 10.0], [40.0, 40.0], [10.0, 40.0]],
        ] {
            let d = render_polygon(52, 52, &poly);
            let img = ImageView::gray(&d, 52, 52).unwrap();
            let coarse = [[11.2, 11.0], [39.6, 11.1], [39.5, 39.4], [11.0, 39.8]];
            let r = refine(&img, &coarse, &RefineParams::default()).unwrap();
            for i in 0..4 {
                for k in 0..2 {
                    assert!((r[i][k] - poly[i][k]).abs() < 0.01, "{:?} vs {:?}", r, poly);
                }
            }
        }
    }
}
