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

use crate::image::ImageView;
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
        /// Upper bound on samples per edge.
        max_samples: usize = 64,
    }
}

type P2 = [f64; 2];

/// A line n·p = c with unit normal n pointing from the black side to the white side.
#[derive(Clone, Copy, Debug)]
struct Line {
    n: P2,
    c: f64,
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

fn edge_run(img: &ImageView, p: P2, n: P2, radius: f64, step: f64) -> Option<(f64, f64, f64)> {
    const MAX: usize = 160;
    let k = ((radius / step).ceil() as i32).min((MAX as i32 - 1) / 2);
    let mut vals = [0.0f64; MAX];
    let nv = (2 * k + 1) as usize;
    // Both ends inside (then every sample between is): one check, then unchecked-fast bilinear.
    let s0 = -(k as f64) * step;
    let (x0, y0) = (p[0] + s0 * n[0], p[1] + s0 * n[1]);
    let (x1, y1) = (p[0] - s0 * n[0], p[1] - s0 * n[1]);
    let (wl, hl) = (img.width as f64 - 1.0, img.height as f64 - 1.0);
    if !(x0 >= 0.0 && y0 >= 0.0 && x1 >= 0.0 && y1 >= 0.0 && x0 < wl && x1 < wl && y0 < hl && y1 < hl) {
        return None;
    }
    let (dx, dy) = (step * n[0], step * n[1]);
    let stride = img.stride;
    let ch = img.channels;
    let data = img.data;
    for (i, v) in vals.iter_mut().enumerate().take(nv) {
        let x = x0 + i as f64 * dx;
        let y = y0 + i as f64 * dy;
        let xi = x as usize; // x, y >= 0: truncation is floor
        let yi = y as usize;
        let (fx, fy) = (x - xi as f64, y - yi as f64);
        let o = yi * stride + xi * ch;
        let a = data[o] as f64;
        let b = data[o + ch] as f64;
        let c = data[o + stride] as f64;
        let d = data[o + stride + ch] as f64;
        *v = (a + (b - a) * fx) * (1.0 - fy) + (c + (d - c) * fx) * fy;
    }
    if nv < 3 {
        return None;
    }
    let ng = nv - 1;
    let mut grads = [0.0f64; MAX];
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
    (den > 0.0).then(|| (num / den, den, half))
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
) -> Option<(Line, f64)> {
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
    let n_samples = (len.floor() as usize).clamp(4, params.max_samples);
    // Stay clear of the corners, where the other edge's gradient mixes in.
    let margin = (radius + 0.5).min(0.25 * len);
    let mut pts: Vec<(P2, f64)> = Vec::with_capacity(n_samples);
    let mut halves: Vec<f64> = Vec::with_capacity(n_samples);
    for i in 0..n_samples {
        let t = margin + (len - 2.0 * margin) * (i as f64 + 0.5) / n_samples as f64;
        let mut p = [a[0] + t * u[0], a[1] + t * u[1]];
        if !keep(p) {
            continue;
        }
        if let Some(l) = line {
            // Project onto the current line estimate.
            let d = l.n[0] * p[0] + l.n[1] * p[1] - l.c;
            p = [p[0] - d * l.n[0], p[1] - d * l.n[1]];
        }
        if let Some((off, mass, half)) = edge_run(img, p, n, radius, step) {
            pts.push(([p[0] + off * n[0], p[1] + off * n[1]], mass));
            halves.push(half);
        }
    }
    // A masked edge measured over too short a part of its length gives a poorly determined direction.
    if pts.len() < 3 || pts.len() * 5 < n_samples * 2 {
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
    Some((l, halves[halves.len() / 2]))
}

/// Stage entry point: refines four corners (clockwise on screen) on the full-resolution gray image.
/// Returns `None` when an edge cannot be measured (too short, off the image, no contrast) or the
/// refined quad moved implausibly far from the coarse one.
pub fn refine(img: &ImageView, corners: &[P2; 4], params: &RefineParams) -> Option<[P2; 4]> {
    refine_where(img, corners, params, &|_, _| true)
}

/// [`refine`] measuring each edge only where `keep(edge, point)` holds: edge `i` runs from corner `i`
/// to corner `i + 1`, `point` is the sample's image position on the current edge estimate. A marker whose black border is one cell wide is measured where
/// the cell inside the border is black too, so that the border's inner edge (blurred into the outer
/// one on small markers) does not pull the outer edge's centroid. An edge left with fewer than 3
/// samples is measured whole.
pub fn refine_where(
    img: &ImageView,
    corners: &[P2; 4],
    params: &RefineParams,
    keep: &dyn Fn(usize, P2) -> bool,
) -> Option<[P2; 4]> {
    let mut lines: [Option<Line>; 4] = [None; 4];
    let mut c = *corners;
    // Pass 1 searches the whole window coarsely; later passes sit on the fitted line, with a window
    // that holds the measured edge profile (half-width + 1.5 px) and a fine step.
    let mut radius = [params.search_radius; 4];
    for it in 0..params.iterations.max(1) {
        let step = if it == 0 { (2.0 * params.step).min(0.5) } else { params.step };
        let mut new_lines = [None; 4];
        for i in 0..4 {
            let (a, b) = (c[i], c[(i + 1) % 4]);
            let (l, half) = match measure_edge(img, a, b, lines[i], radius[i], step, params, &|pt| keep(i, pt)) {
                Some(m) => m,
                None => measure_edge(img, a, b, lines[i], radius[i], step, params, &|_| true)?,
            };
            new_lines[i] = Some(l);
            radius[i] = (half + 1.5).clamp(1.5, params.search_radius.max(2.0) * 2.0);
        }
        let mut nc = c;
        for i in 0..4 {
            // Corner i joins edge i-1 (into it) and edge i (out of it).
            nc[i] = intersect(new_lines[(i + 3) % 4].as_ref().unwrap(), new_lines[i].as_ref().unwrap())?;
        }
        lines = new_lines;
        c = nc;
    }
    let limit = 2.0 * params.search_radius + 1.5;
    for i in 0..4 {
        let d = ((c[i][0] - corners[i][0]).powi(2) + (c[i][1] - corners[i][1]).powi(2)).sqrt();
        if !d.is_finite() || d > limit {
            return None;
        }
    }
    Some(c)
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
        let ss = 16;
        let mut out = vec![0u8; w * h];
        for y in 0..h {
            for x in 0..w {
                let mut cov = 0;
                for j in 0..ss {
                    for i in 0..ss {
                        let sx = x as f64 - 0.5 + (i as f64 + 0.5) / ss as f64;
                        let sy = y as f64 - 0.5 + (j as f64 + 0.5) / ss as f64;
                        cov += inside(sx, sy) as u32;
                    }
                }
                let f = cov as f64 / (ss * ss) as f64;
                out[y * w + x] = (230.0 - 210.0 * f).round() as u8;
            }
        }
        out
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
