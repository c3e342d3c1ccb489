//! Stage 3 — quad fitting: the outer boundary of each black component, its convex hull, the
//! largest-area quadrilateral inscribed in the hull, and checks that the component really is a
//! quadrilateral (the hull is nearly filled by the quad; every boundary pixel is near a quad edge).
//!
//! The corners come out in the coordinates of the (decimated) binary image, at boundary pixel
//! centres — about half a pixel inside the true edge; the refine stage moves them onto the edges of
//! the full-resolution image.

use crate::image::ImageBuf;
use crate::segment::Component;
use crate::threshold::BLACK;
crate::params! {
    /// Parameters of the quad stage.
    pub struct QuadParams {
        /// Minimum side of the quad, in binary-image pixels.
        min_side: f64 = 4.0,
        /// Minimum ratio of the quad's area to the hull's.
        min_fill: f64 = 0.85,
        /// Maximum RMS distance of boundary pixels to the quad's edges, in binary-image pixels, as
        /// `max_rms_abs + max_rms_rel * perimeter / 4`.
        max_rms_abs: f64 = 0.9,
        /// Part of the largest RMS boundary distance that grows with the quad's size (see `max_rms_abs`).
        max_rms_rel: f64 = 0.03,
        /// Minimum interior angle (degrees): rejects slivers.
        min_angle_deg: f64 = 15.0,
    }
}

/// A candidate quadrilateral, corners in clockwise order on screen (positive shoelace area in y-down
/// coordinates), the first corner arbitrary.
#[derive(Clone, Debug, PartialEq)]
pub struct Quad {
    /// The corners, binary-image pixels.
    pub corners: [[f64; 2]; 4],
}

const DIRS: [(i32, i32); 8] = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];

/// Traces the outer boundary of the 8-connected black component that holds `start` (its first pixel
/// in scan order), clockwise on screen. Returns the boundary pixels in order.
pub(crate) fn trace_boundary(binary: &ImageBuf, start: (usize, usize), max_len: usize) -> Vec<(i32, i32)> {
    let (w, h) = (binary.width as i32, binary.height as i32);
    let black = |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h && binary.data[(y * w + x) as usize] == BLACK;
    let s = (start.0 as i32, start.1 as i32);
    let mut out = vec![s];
    // Pretend we arrived moving east: the backtrack pixel is west of the start.
    let mut d = 0usize;
    let mut p = s;
    let mut first_move: Option<usize> = None;
    loop {
        let mut found = None;
        for k in 0..8 {
            let nd = (d + 5 + k) % 8;
            let (dx, dy) = DIRS[nd];
            if black(p.0 + dx, p.1 + dy) {
                found = Some(nd);
                break;
            }
        }
        let Some(nd) = found else { break }; // isolated pixel
        if p == s {
            match first_move {
                None => first_move = Some(nd),
                Some(f) if f == nd => break, // back at the start, about to repeat: done
                _ => {}
            }
        }
        p = (p.0 + DIRS[nd].0, p.1 + DIRS[nd].1);
        d = nd;
        if p == s {
            // Check the stopping criterion at the next iteration.
            continue;
        }
        out.push(p);
        if out.len() > max_len {
            break;
        }
    }
    out
}

fn cross(o: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
}

/// Convex hull (Andrew's monotone chain), counter-clockwise in y-up terms = clockwise on screen is
/// not assumed: the result is in order of positive cross products (positive shoelace area).
pub(crate) fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = points.to_vec();
    p.sort_unstable_by(|a, b| a[0].partial_cmp(&b[0]).unwrap().then(a[1].partial_cmp(&b[1]).unwrap()));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let mut hull: Vec<[f64; 2]> = Vec::with_capacity(2 * p.len());
    for &q in p.iter() {
        while hull.len() >= 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
            hull.pop();
        }
        hull.push(q);
    }
    let lower = hull.len() + 1;
    for &q in p.iter().rev().skip(1) {
        while hull.len() >= lower && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
            hull.pop();
        }
        hull.push(q);
    }
    hull.pop();
    hull
}

/// Shoelace area (positive for clockwise-on-screen order in y-down coordinates).
pub(crate) fn polygon_area(p: &[[f64; 2]]) -> f64 {
    let n = p.len();
    let mut a = 0.0;
    for i in 0..n {
        let j = (i + 1) % n;
        a += p[i][0] * p[j][1] - p[j][0] * p[i][1];
    }
    0.5 * a
}

fn tri_area(a: [f64; 2], b: [f64; 2], c: [f64; 2]) -> f64 {
    0.5 * cross(a, b, c).abs()
}

/// The largest-area quadrilateral with vertices among the hull's (O(n²) with monotone pointers).
fn max_area_quad(hull: &[[f64; 2]]) -> Option<[usize; 4]> {
    let n = hull.len();
    if n < 4 {
        return None;
    }
    let at = |i: usize| hull[i % n];
    let mut best = (0.0, [0usize; 4]);
    for i in 0..n {
        // For diagonal (i, k), the best j in (i, k) and l in (k, i + n) maximise the triangle areas;
        // both move forward monotonically as k grows.
        let mut j = i + 1;
        let mut l = i + 3;
        for k in (i + 2)..(i + n - 1) {
            if j >= k {
                j = k - 1;
            }
            while j + 1 < k && tri_area(at(i), at(j + 1), at(k)) >= tri_area(at(i), at(j), at(k)) {
                j += 1;
            }
            if l <= k {
                l = k + 1;
            }
            while l + 1 < i + n && tri_area(at(k), at(l + 1), at(i)) >= tri_area(at(k), at(l), at(i)) {
                l += 1;
            }
            let a = tri_area(at(i), at(j), at(k)) + tri_area(at(k), at(l), at(i));
            if a > best.0 {
                best = (a, [i % n, j % n, k % n, l % n]);
            }
        }
    }
    (best.0 > 0.0).then_some(best.1)
}

fn point_segment_dist2(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let l2 = dx * dx + dy * dy;
    let t = if l2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
    let (qx, qy) = (a[0] + t * dx - p[0], a[1] + t * dy - p[1]);
    qx * qx + qy * qy
}

/// Fits a quad to one component, or `None` when the component is not quadrilateral.
pub(crate) fn fit_quad(binary: &ImageBuf, comp: &Component, params: &QuadParams) -> Option<Quad> {
    let max_len = 4 * comp.area + 16;
    let boundary = trace_boundary(binary, comp.start, max_len);
    if boundary.len() < 8 {
        return None;
    }
    let pts: Vec<[f64; 2]> = boundary.iter().map(|&(x, y)| [x as f64, y as f64]).collect();
    let hull = convex_hull(&pts);
    let idx = max_area_quad(&hull)?;
    let mut q = [hull[idx[0]], hull[idx[1]], hull[idx[2]], hull[idx[3]]];
    let hull_area = polygon_area(&hull).abs();
    let mut qa = polygon_area(&q);
    if qa < 0.0 {
        q.swap(1, 3);
        qa = -qa;
    }
    // Pixelation and blur round the corners of small blobs by a roughly constant area, so small
    // quads fill less of their hull: the bar drops with size (never below 0.6).
    let min_fill = (params.min_fill - 2.5 / hull_area.max(1.0).sqrt()).max(0.6);
    if hull_area <= 0.0 || qa / hull_area < min_fill {
        return None;
    }
    let mut perim = 0.0;
    for i in 0..4 {
        let a = q[i];
        let b = q[(i + 1) % 4];
        let side = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if side < params.min_side {
            return None;
        }
        perim += side;
        // Interior angle at b.
        let c = q[(i + 2) % 4];
        let (ux, uy) = (a[0] - b[0], a[1] - b[1]);
        let (vx, vy) = (c[0] - b[0], c[1] - b[1]);
        let cosang = (ux * vx + uy * vy) / ((ux * ux + uy * uy).sqrt() * (vx * vx + vy * vy).sqrt());
        if cosang.acos().to_degrees() < params.min_angle_deg {
            return None;
        }
    }
    // Boundary pixels must hug the quad.
    let mut sse = 0.0;
    for &p in pts.iter() {
        let mut m = f64::INFINITY;
        for i in 0..4 {
            m = m.min(point_segment_dist2(p, q[i], q[(i + 1) % 4]));
        }
        sse += m;
    }
    let rms = (sse / pts.len() as f64).sqrt();
    if rms > params.max_rms_abs + params.max_rms_rel * perim / 4.0 {
        return None;
    }
    Some(Quad { corners: q })
}

/// Stage entry point: fits quads to all components (in parallel when `parallel`).
pub fn fit_quads(binary: &ImageBuf, comps: &[Component], params: &QuadParams, parallel: bool) -> Vec<Quad> {
    use rayon::prelude::*;
    if parallel {
        comps.par_iter().filter_map(|c| fit_quad(binary, c, params)).collect()
    } else {
        comps.iter().filter_map(|c| fit_quad(binary, c, params)).collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::segment::{segment, SegmentParams};
    use crate::threshold::WHITE;

    fn filled_polygon(w: usize, h: usize, poly: &[[f64; 2]]) -> ImageBuf {
        let mut b = ImageBuf::filled(w, h, 1, WHITE);
        for y in 0..h {
            for x in 0..w {
                let p = [x as f64, y as f64];
                let inside = (0..poly.len()).all(|i| cross(poly[i], poly[(i + 1) % poly.len()], p) >= 0.0);
                if inside {
                    b.set(x, y, BLACK);
                }
            }
        }
        b
    }

    #[test]
    fn boundary_of_rectangle_is_its_perimeter() {
        let mut b = ImageBuf::filled(10, 8, 1, WHITE);
        for y in 2..5 {
            for x in 3..7 {
                b.set(x, y, BLACK);
            }
        }
        let bd = trace_boundary(&b, (3, 2), 100);
        assert_eq!(bd.len(), 10, "{bd:?}"); // 4x3 rectangle: 2*4 + 2*3 - 4
        assert_eq!(bd[1], (4, 2)); // clockwise on screen: east first
    }

    #[test]
    fn tilted_quad_is_found_and_blob_is_not() {
        let poly = [[10.0, 8.0], [40.0, 14.0], [34.0, 42.0], [6.0, 36.0]];
        let b = filled_polygon(50, 50, &poly);
        let comps = segment(&b, &SegmentParams::default());
        assert_eq!(comps.len(), 1);
        let q = fit_quad(&b, &comps[0], &QuadParams::default()).expect("quad");
        assert!(polygon_area(&q.corners) > 0.0);
        for p in poly.iter() {
            let d = q
                .corners
                .iter()
                .map(|c| ((c[0] - p[0]).powi(2) + (c[1] - p[1]).powi(2)).sqrt())
                .fold(f64::MAX, f64::min);
            assert!(d < 1.5, "corner {p:?} not found: {:?}", q.corners);
        }
        // A disc is not a quad.
        let mut disc = ImageBuf::filled(50, 50, 1, WHITE);
        for y in 0..50 {
            for x in 0..50 {
                if ((x as f64 - 25.0).powi(2) + (y as f64 - 25.0).powi(2)) < 15.0f64.powi(2) {
                    disc.set(x, y, BLACK);
                }
            }
        }
        let comps = segment(&disc, &SegmentParams::default());
        assert!(fit_quad(&disc, &comps[0], &QuadParams::default()).is_none());
    }
}
