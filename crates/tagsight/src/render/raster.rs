//! Antialiased primitives by pixel coverage: convex polygons (product of per-edge coverages from the
//! signed distance of the pixel centre to each edge) and thick line segments (capsule distance).

use super::{span, Canvas, Ink};
use crate::error::{invalid, Result};

/// A convex polygon as half-planes `n·p + c >= 0` (n unit), each with its own antialiasing offset:
/// coverage of a pixel is `prod clamp(n·p + c + off, 0, 1)`. `off = 0.5` gives a centred one-pixel ramp
/// (exact for axis-aligned edges); a larger offset pushes the edge out (used for edges shared between
/// adjacent faces, so no background shows through the seam).
pub(crate) struct HalfPlanes {
    pub n: Vec<[f64; 3]>, // (nx, ny, c + off)
    pub bbox: [f64; 4],   // x0, y0, x1, y1 of the vertices
}

impl HalfPlanes {
    /// `None` when the polygon has no area or non-finite vertices.
    pub fn new(pts: &[[f64; 2]], offsets: &[f64]) -> Option<Self> {
        let k = pts.len();
        if k < 3 || pts.iter().any(|p| !(p[0].is_finite() && p[1].is_finite())) {
            return None;
        }
        let mut area2 = 0.0;
        for i in 0..k {
            let (a, b) = (pts[i], pts[(i + 1) % k]);
            area2 += a[0] * b[1] - a[1] * b[0];
        }
        let scale = pts.iter().fold(0.0f64, |m, p| m.max(p[0].abs()).max(p[1].abs())).max(1.0);
        if !(area2.abs() > 1e-12 * scale * scale) {
            return None;
        }
        let sign = if area2 > 0.0 { 1.0 } else { -1.0 };
        let mut n = Vec::with_capacity(k);
        let mut bbox = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
        for i in 0..k {
            let (a, b) = (pts[i], pts[(i + 1) % k]);
            bbox = [bbox[0].min(a[0]), bbox[1].min(a[1]), bbox[2].max(a[0]), bbox[3].max(a[1])];
            let (ex, ey) = (b[0] - a[0], b[1] - a[1]);
            let len = (ex * ex + ey * ey).sqrt();
            if !(len > 1e-12 * scale) {
                continue;
            }
            // Interior on the left of a→b for positive (math-orientation) area.
            let (nx, ny) = (-ey / len * sign, ex / len * sign);
            let off = offsets.get(i).copied().unwrap_or(0.5);
            n.push([nx, ny, -(nx * a[0] + ny * a[1]) + off]);
        }
        if n.len() < 3 {
            return None;
        }
        Some(Self { n, bbox })
    }

    /// The pixel columns of row `y` (centre) where every half-plane has positive coverage, clipped to 0..w.
    #[inline]
    pub fn row_range(&self, y: f64, w: usize) -> (usize, usize) {
        let mut lo = -0.5f64;
        let mut hi = w as f64 - 0.5;
        for &[nx, ny, c] in &self.n {
            let r = ny * y + c; // need nx*x + r > 0
            if nx > 1e-12 {
                lo = lo.max(-r / nx);
            } else if nx < -1e-12 {
                hi = hi.min(-r / nx);
            } else if r <= 0.0 {
                return (0, 0);
            }
        }
        if !(hi > lo) {
            return (0, 0);
        }
        let a = lo.floor() + 1.0; // first integer strictly above lo
        let b = hi.ceil(); // one past the last integer strictly below hi
        if !(b > a) {
            return (0, 0);
        }
        (a.max(0.0) as usize, (b.min(w as f64)) as usize)
    }

    /// Like [`row_range`](Self::row_range) for the polygon shrunk by `inset` (coverage offsets
    /// included): with `inset = 1` the pixels whose coverage is exactly 1.
    #[inline]
    pub fn row_range_inset(&self, y: f64, w: usize, inset: f64) -> (usize, usize) {
        let mut lo = -0.5f64;
        let mut hi = w as f64 - 0.5;
        for &[nx, ny, c] in &self.n {
            let r = ny * y + c - inset; // need nx*x + r >= 0
            if nx > 1e-12 {
                lo = lo.max(-r / nx);
            } else if nx < -1e-12 {
                hi = hi.min(-r / nx);
            } else if r < 0.0 {
                return (0, 0);
            }
        }
        let (a, b) = (lo.ceil().max(0.0), (hi.floor() + 1.0).min(w as f64));
        if !(b > a) {
            return (0, 0);
        }
        (a as usize, b as usize)
    }

    #[inline]
    pub fn coverage(&self, x: f64, y: f64) -> f32 {
        let mut cov = 1.0f64;
        for &[nx, ny, c] in &self.n {
            let d = nx * x + ny * y + c;
            if d <= 0.0 {
                return 0.0;
            }
            if d < 1.0 {
                cov *= d;
            }
        }
        cov as f32
    }

    /// Pixel rows that can be touched, clipped to 0..h.
    pub fn rows(&self, h: usize) -> (usize, usize) {
        span(self.bbox[1] - 1.0, self.bbox[3] + 1.0, h)
    }
}

/// Fills the convex polygon `pts` (any orientation) with `color` (BGR) at opacity `alpha`, antialiased.
/// Polygons with no area, non-finite vertices, or entirely outside the image draw nothing.
pub fn fill_convex_polygon(canvas: &mut Canvas, pts: &[[f64; 2]], color: [u8; 3], alpha: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&alpha) {
        return invalid(format!("alpha must be in [0, 1], got {alpha}"));
    }
    if let Some(hp) = HalfPlanes::new(pts, &[]) {
        fill_half_planes(canvas, &hp, Ink::new(color, canvas.channels), alpha as f32);
    }
    Ok(())
}

pub(crate) fn fill_half_planes(canvas: &mut Canvas, hp: &HalfPlanes, ink: Ink, alpha: f32) {
    let (y0, y1) = hp.rows(canvas.height);
    let (w, ch) = (canvas.width, canvas.channels);
    let cols = span(hp.bbox[0], hp.bbox[2], w);
    let solid: [u8; 4] = [(ink.v[0] + 0.5) as u8, (ink.v[1] + 0.5) as u8, (ink.v[2] + 0.5) as u8, 0];
    // One row of the solid colour, so fully covered runs are a memcpy (not for BGRA: alpha is kept).
    let run_len = w * ch;
    let pattern: Vec<u8> =
        if ch == ink.n { solid[..ch].iter().copied().cycle().take(run_len).collect() } else { Vec::new() };
    canvas.for_rows(y0, y1, cols.1 - cols.0, |y, row| {
        let yf = y as f64;
        let (a, b) = hp.row_range(yf, w);
        if a >= b {
            return;
        }
        // Fully covered run: every edge at least half a pixel away.
        let (ia, ib) = hp.row_range_inset(yf, w, 1.0);
        let (ia, ib) = if ia < ib { (ia.max(a), ib.min(b)) } else { (b, b) };
        let edge = |x: usize, row: &mut [u8]| {
            let cov = hp.coverage(x as f64, yf);
            if cov > 0.0 {
                ink.blend(&mut row[x * ch..x * ch + ch], cov * alpha);
            }
        };
        for x in a..ia {
            edge(x, row);
        }
        if alpha >= 1.0 && !pattern.is_empty() && (ib - ia) * ch <= pattern.len() {
            row[ia * ch..ib * ch].copy_from_slice(&pattern[..(ib - ia) * ch]);
        } else if alpha >= 1.0 {
            for px in row[ia * ch..ib * ch].chunks_exact_mut(ch) {
                px[..ink.n].copy_from_slice(&solid[..ink.n]);
            }
        } else {
            for px in row[ia * ch..ib * ch].chunks_exact_mut(ch) {
                ink.blend(px, alpha);
            }
        }
        for x in ib.max(ia)..b {
            edge(x, row);
        }
    });
}

/// Liang–Barsky: clips the segment a→b to the rectangle; `None` when nothing is left.
pub(crate) fn clip_segment(a: [f64; 2], b: [f64; 2], r: [f64; 4]) -> Option<([f64; 2], [f64; 2])> {
    let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
    let mut t0 = 0.0f64;
    let mut t1 = 1.0f64;
    for (p, q) in [(-dx, a[0] - r[0]), (dx, r[2] - a[0]), (-dy, a[1] - r[1]), (dy, r[3] - a[1])] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let t = q / p;
            if p < 0.0 {
                t0 = t0.max(t);
            } else {
                t1 = t1.min(t);
            }
        }
    }
    if !(t0 <= t1) {
        return None;
    }
    Some(([a[0] + t0 * dx, a[1] + t0 * dy], [a[0] + t1 * dx, a[1] + t1 * dy]))
}

/// Draws the segment a→b, `width` pixels wide with round caps, antialiased, in `color` at `alpha`.
/// Non-finite endpoints draw nothing; far-away endpoints are clipped to the image first.
pub fn draw_segment(
    canvas: &mut Canvas,
    a: [f64; 2],
    b: [f64; 2],
    width: f64,
    color: [u8; 3],
    alpha: f64,
) -> Result<()> {
    if !(width > 0.0 && width.is_finite() && width <= 1000.0) {
        return invalid(format!("line width must be in (0, 1000] pixels, got {width}"));
    }
    if !(0.0..=1.0).contains(&alpha) {
        return invalid(format!("alpha must be in [0, 1], got {alpha}"));
    }
    segment(canvas, a, b, width, Ink::new(color, canvas.channels), alpha as f32);
    Ok(())
}

pub(crate) fn segment(canvas: &mut Canvas, a: [f64; 2], b: [f64; 2], width: f64, ink: Ink, alpha: f32) {
    if !(a.iter().chain(b.iter()).all(|v| v.is_finite())) || canvas.width == 0 || canvas.height == 0 {
        return;
    }
    let (w, h, ch, stride) = (canvas.width, canvas.height, canvas.channels, canvas.stride);
    let half = (width * 0.5).max(0.5);
    let reach = half + 0.5;
    let guard = [-reach - 2.0, -reach - 2.0, w as f64 + reach + 1.0, h as f64 + reach + 1.0];
    let Some((p, q)) = clip_segment(a, b, guard) else { return };
    let (dx, dy) = (q[0] - p[0], q[1] - p[1]);
    let len2 = dx * dx + dy * dy;
    let thin = if width < 1.0 { width as f32 } else { 1.0 };
    let data = &mut *canvas.data;
    let mut put = |x: usize, y: usize| {
        let (fx, fy) = (x as f64, y as f64);
        let t = if len2 > 0.0 { (((fx - p[0]) * dx + (fy - p[1]) * dy) / len2).clamp(0.0, 1.0) } else { 0.0 };
        let (ex, ey) = (fx - p[0] - t * dx, fy - p[1] - t * dy);
        let d = (ex * ex + ey * ey).sqrt();
        let cov = (reach - d).clamp(0.0, 1.0) as f32 * thin;
        if cov > 0.0 {
            let i = y * stride + x * ch;
            ink.blend(&mut data[i..i + ch], cov * alpha);
        }
    };
    let len = len2.sqrt();
    if dx.abs() >= dy.abs() && len > 0.0 {
        let ext = reach * len / dx.abs() + 1.0;
        let (xa, xb) = span(p[0].min(q[0]) - reach, p[0].max(q[0]) + reach, w);
        for x in xa..xb {
            let yc = p[1] + (x as f64 - p[0]) * dy / dx;
            let (ya, yb) = span(yc - ext, yc + ext, h);
            for y in ya..yb {
                put(x, y);
            }
        }
    } else if len > 0.0 {
        let ext = reach * len / dy.abs() + 1.0;
        let (ya, yb) = span(p[1].min(q[1]) - reach, p[1].max(q[1]) + reach, h);
        for y in ya..yb {
            let xc = p[0] + (y as f64 - p[1]) * dx / dy;
            let (xa, xb) = span(xc - ext, xc + ext, w);
            for x in xa..xb {
                put(x, y);
            }
        }
    } else {
        let (xa, xb) = span(p[0] - reach, p[0] + reach, w);
        let (ya, yb) = span(p[1] - reach, p[1] + reach, h);
        for y in ya..yb {
            for x in xa..xb {
                put(x, y);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sum(d: &[u8]) -> f64 {
        d.iter().map(|&v| v as f64).sum()
    }

    #[test]
    fn polygon_area_is_preserved() {
        // A rotated square of side 20 (area 400) drawn in white on black: the sum of pixel values / 255
        // is its area to within the rounding of the edge pixels.
        let (w, h) = (64, 64);
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let a = 0.3f64;
        let pts: Vec<[f64; 2]> = [(-10.0, -10.0), (10.0, -10.0), (10.0, 10.0), (-10.0, 10.0)]
            .iter()
            .map(|&(x, y)| [31.3 + x * a.cos() - y * a.sin(), 30.8 + x * a.sin() + y * a.cos()])
            .collect();
        fill_convex_polygon(&mut c, &pts, [255, 255, 255], 1.0).unwrap();
        let area = sum(&d) / 255.0;
        assert!((area - 400.0).abs() < 1.5, "area {area}");
        // Interior pixels are fully covered, edge pixels in between.
        assert_eq!(d[31 * w + 31], 255);
        assert!(d.iter().any(|&v| v > 20 && v < 235));
        // Reversed orientation draws the same.
        let mut d2 = vec![0u8; w * h];
        let mut c2 = Canvas::contiguous(&mut d2, w, h, 1).unwrap();
        let rev: Vec<_> = pts.iter().rev().copied().collect();
        fill_convex_polygon(&mut c2, &rev, [255, 255, 255], 1.0).unwrap();
        assert_eq!(d, d2);
    }

    #[test]
    fn axis_aligned_edge_is_exact() {
        // x in [1.5, 5.25]: pixel 1..=4 fully covered (pixels 2..4), pixel 5 covers [4.5,5.5] ∩ = 0.75.
        let (w, h) = (8, 4);
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        fill_convex_polygon(&mut c, &[[1.5, -5.0], [5.25, -5.0], [5.25, 10.0], [1.5, 10.0]], [200, 200, 200], 1.0)
            .unwrap();
        let row: Vec<u8> = d[w..2 * w].to_vec();
        assert_eq!(&row[..], &[0, 0, 200, 200, 200, 150, 0, 0]);
    }

    #[test]
    fn segment_far_away_and_degenerate_never_panic() {
        let (w, h) = (50, 40);
        let mut d = vec![0u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        for (a, b) in [
            ([-1e15, -1e15], [1e15, 1e15]),
            ([1e300, 5.0], [-1e300, 5.0]),
            ([f64::NAN, 0.0], [10.0, 10.0]),
            ([f64::INFINITY, 0.0], [10.0, 10.0]),
            ([10.0, 10.0], [10.0, 10.0]),
            ([-100.0, -100.0], [-90.0, -90.0]),
        ] {
            draw_segment(&mut c, a, b, 3.0, [0, 0, 255], 1.0).unwrap();
        }
        fill_convex_polygon(&mut c, &[[-1e200, 0.0], [1e200, 0.0], [0.0, 1e200]], [9, 9, 9], 1.0).unwrap();
        assert!(draw_segment(&mut c, [0.0, 0.0], [1.0, 1.0], 0.0, [0, 0, 0], 1.0).is_err());
        assert!(draw_segment(&mut c, [0.0, 0.0], [1.0, 1.0], 1.0, [0, 0, 0], 1.5).is_err());
    }

    #[test]
    fn horizontal_line_profile() {
        // A 3 px line along y = 10: rows 9..=11 full, rows 8 and 12 about empty; total ink = 3 px/column.
        let (w, h) = (40, 20);
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        draw_segment(&mut c, [5.0, 10.0], [35.0, 10.0], 3.0, [255, 255, 255], 1.0).unwrap();
        let col: Vec<u8> = (0..h).map(|y| d[y * w + 20]).collect();
        assert_eq!(col[10], 255);
        assert_eq!(col[9], 255);
        assert_eq!(col[11], 255);
        assert_eq!(col[8], 0);
        // Half-pixel offset: the line centred at y = 10.5 covers rows 9 and 12 by half.
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        draw_segment(&mut c, [5.0, 10.5], [35.0, 10.5], 3.0, [255, 255, 255], 1.0).unwrap();
        let col: Vec<u8> = (0..h).map(|y| d[y * w + 20]).collect();
        assert_eq!((col[9], col[10], col[11], col[12]), (128, 255, 255, 128));
    }
}
