//! Stage 3 — quad fitting: the outer boundary of each black component, its convex hull, the
//! largest-area quadrilateral inscribed in the hull, and checks that the component really is a
//! quadrilateral (the hull is nearly filled by the quad; every boundary pixel is near a quad edge).
//!
//! The corners come out in the coordinates of the (decimated) binary image, at boundary pixel
//! centres — about half a pixel inside the true edge; the refine stage moves them onto the edges of
//! the full-resolution image.
//!
//! **Occluded borders.** A tag whose border is partly covered (a thumb on a corner, a coin on a side)
//! has a contour with a notch (a light occluder) or a bulge (a dark one), so the quad inscribed in its
//! hull has a corner in the wrong place, or none fits. On every component big enough, the contour is simplified into straight runs (Douglas–Peucker), collinear runs are grouped into lines,
//! and the four lines that explain most of the contour are the border's sides
//! ([`border_lines`], [`visibility`]): each side's line is fitted to the visible part of it only, and a hidden corner
//! is the intersection of the lines of its two sides. The quad says which stretch of each side was
//! not seen ([`Quad::hidden`]) and which corners ([`Quad::occluded`]).
//!
//! **Dark covers merged with the border.** A dark cover that reaches past the paper joins the border,
//! in the binary image, to the paper's dark outline or the background: the border has no contour of its
//! own. The line along the border's inner edge, which such a cover never reaches, is then a component of
//! its own (on tags whose border is wide enough to be flat inside): [`fit_from_inner`] searches outwards
//! from its sides for the outer edge and fits each side's line robustly to the edge points found.
//! Where there is no such line (small tags, whose border is solid black in the binary image; noisy
//! borders), the seed is the tag's white inside, a hole of the merged blob cut into pieces by the black
//! cells ([`fit_from_hole`]): the outer edge is twice as far from the centre as its sides.

use crate::image::ImageBuf;
use crate::segment::{self, Component, WhiteComponent, WhiteComponents};
use crate::threshold::BLACK;
crate::params! {
    /// Parameters of the quad stage.
    pub struct QuadParams {
        /// Minimum side of the quad, in binary-image pixels (the detector raises it to 0.6 of the size
        /// `min_tag_size` implies). 5: at decimate 2 a side of 4 (a slanted tag's 8-10 px side) made
        /// 15% more candidates on the tag36h11 standard set, 0.8 ms more per frame, for 2 of the 47
        /// apriltag_test tags (34 -> 36; decimate 1 reads them).
        min_side: f64 = 5.0,
        /// Minimum size of the quad, the square root of its area, in binary-image pixels (of the quad
        /// through the boundary pixels grown by half a pixel: the edges; the detector raises it to what
        /// `min_tag_size` implies): a slanted tag's short sides may be far below it.
        min_size: f64 = 4.0,
        /// Minimum ratio of the quad's area to the hull's.
        min_fill: f64 = 0.85,
        /// Maximum RMS distance of boundary pixels to the quad's edges, in binary-image pixels, as
        /// `max_rms_abs + max_rms_rel * perimeter / 4`.
        max_rms_abs: f64 = 0.9,
        /// Part of the largest RMS boundary distance that grows with the quad's size (see `max_rms_abs`).
        max_rms_rel: f64 = 0.03,
        /// Minimum interior angle (degrees): rejects slivers.
        min_angle_deg: f64 = 15.0,
        /// Also try every component big enough as an occluded tag (see the module doc).
        occluded: bool = true,
        /// Smallest side (binary-image pixels) of a quad tried as occluded: below it a notch cannot be
        /// told from pixelation.
        occluded_min_side: f64 = 16.0,
        /// Also try every component big enough as the line along a border's inner edge, and search
        /// outwards from it for the outer edge (a border merged with a dark cover; see `fit_from_inner`).
        occluded_inner: bool = true,
        /// Also try the white inside of every border (a hole of its black component, split by the black
        /// cells into pieces) as the seed of the outwards search (a border merged with a dark cover whose
        /// border has no line of its own along its inner edge; see `fit_from_hole`).
        occluded_hole: bool = true,
    }
}

/// A candidate quadrilateral, corners in clockwise order on screen (positive shoelace area in y-down
/// coordinates), the first corner arbitrary.
#[derive(Clone, Debug, PartialEq)]
pub struct Quad {
    /// The corners, binary-image pixels.
    pub corners: [[f64; 2]; 4],
    /// Per side (side i from corner i to corner i + 1): the stretch not seen on the contour, as
    /// fractions `[t0, t1]` of the side from corner i; `None` where the whole side was seen.
    pub hidden: [Option<[f64; 2]>; 4],
    /// Corners not seen (covered): found only as the intersection of their two sides' lines.
    pub occluded: [bool; 4],
}

impl Quad {
    /// A quad seen whole.
    pub fn clean(corners: [[f64; 2]; 4]) -> Quad {
        Quad { corners, hidden: [None; 4], occluded: [false; 4] }
    }

    /// Whether any part of the border was not seen.
    pub fn is_occluded(&self) -> bool {
        self.hidden.iter().any(|h| h.is_some())
    }
}

const DIRS: [(i32, i32); 8] = [(1, 0), (1, 1), (0, 1), (-1, 1), (-1, 0), (-1, -1), (0, -1), (1, -1)];

/// Traces the outer boundary of the 8-connected black component that holds `start` (its first pixel
/// in scan order), clockwise on screen. Returns the boundary pixels in order.
pub(crate) fn trace_boundary(binary: &ImageBuf, start: (usize, usize), max_len: usize) -> Vec<(i32, i32)> {
    let (w, h) = (binary.width as i32, binary.height as i32);
    let black = |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h && binary.data[(y * w + x) as usize] == BLACK;
    // A pixel off the image's outermost rows and columns has its 8 neighbours inside: they are read by
    // their offsets in the buffer, without the four range tests per probe.
    let offset: [isize; 8] = DIRS.map(|(dx, dy)| dy as isize * w as isize + dx as isize);
    let s = (start.0 as i32, start.1 as i32);
    let mut out = vec![s];
    // Pretend we arrived moving east: the backtrack pixel is west of the start.
    let mut d = 0usize;
    let mut p = s;
    let mut first_move: Option<usize> = None;
    loop {
        let interior = p.0 > 0 && p.1 > 0 && p.0 < w - 1 && p.1 < h - 1;
        let at = (p.1 * w + p.0) as isize;
        let found = (0..8).map(|k| (d + 5 + k) % 8).find(|&nd| {
            if interior {
                binary.data[(at + offset[nd]) as usize] == BLACK
            } else {
                black(p.0 + DIRS[nd].0, p.1 + DIRS[nd].1)
            }
        });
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
///
/// Contour pixels (integer coordinates over a span of columns no wider than the number of points) take
/// a linear path: only the top and bottom point of each column can be a hull vertex (the others lie on
/// the segment between them, which the chain drops as collinear anyway), so those, in column order, are
/// the sorted input; the hull is the same as the sort's.
pub(crate) fn convex_hull(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    monotone_chain(column_extremes(points).unwrap_or_else(|| sorted(points)))
}

fn sorted(points: &[[f64; 2]]) -> Vec<[f64; 2]> {
    let mut p = points.to_vec();
    p.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    p
}

/// Andrew's monotone chain over points sorted by (x, y).
fn monotone_chain(mut p: Vec<[f64; 2]>) -> Vec<[f64; 2]> {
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

/// The top and bottom point of each column, in (x, y) order, when `points` are integral and span at
/// most `points.len()` columns; `None` otherwise.
fn column_extremes(points: &[[f64; 2]]) -> Option<Vec<[f64; 2]>> {
    let (mut x0, mut x1) = (f64::INFINITY, f64::NEG_INFINITY);
    for p in points {
        if p[0].fract() != 0.0 || p[1].fract() != 0.0 {
            return None;
        }
        x0 = x0.min(p[0]);
        x1 = x1.max(p[0]);
    }
    if points.is_empty() || x1 - x0 > points.len() as f64 {
        return None;
    }
    let w = (x1 - x0) as usize + 1;
    let mut lo = vec![f64::INFINITY; w];
    let mut hi = vec![f64::NEG_INFINITY; w];
    for p in points {
        // (0 <= p[0] - x0 <= points.len(): through i32, the cheaper conversion.)
        let i = (p[0] - x0) as i32 as usize;
        lo[i] = lo[i].min(p[1]);
        hi[i] = hi[i].max(p[1]);
    }
    let mut out = Vec::with_capacity(2 * w);
    for i in 0..w {
        if lo[i] <= hi[i] {
            let x = x0 + i as f64;
            out.push([x, lo[i]]);
            if hi[i] > lo[i] {
                out.push([x, hi[i]]);
            }
        }
    }
    Some(out)
}

/// A quad's centre (the mean of its corners).
pub(crate) fn centre(q: &[[f64; 2]; 4]) -> [f64; 2] {
    [q.iter().map(|p| p[0]).sum::<f64>() / 4.0, q.iter().map(|p| p[1]).sum::<f64>() / 4.0]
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
    // The hull twice over: every index below stays under 2n, with no remainder per lookup.
    let twice: Vec<[f64; 2]> = hull.iter().chain(hull).copied().collect();
    let at = |i: usize| twice[i];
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

/// A segment from `a` with its direction and squared length, for many distances to it.
struct Segment {
    a: [f64; 2],
    dx: f64,
    dy: f64,
    l2: f64,
}

impl Segment {
    fn new(a: [f64; 2], b: [f64; 2]) -> Self {
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        Segment { a, dx, dy, l2: dx * dx + dy * dy }
    }

    /// Squared distance from `p` (see [`point_segment_dist2`]).
    #[inline]
    fn dist2(&self, p: [f64; 2]) -> f64 {
        let (a, dx, dy, l2) = (self.a, self.dx, self.dy, self.l2);
        let t = if l2 > 0.0 { (((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / l2).clamp(0.0, 1.0) } else { 0.0 };
        let (qx, qy) = (a[0] + t * dx - p[0], a[1] + t * dy - p[1]);
        qx * qx + qy * qy
    }
}

/// Squared distance from `p` to the segment from `a` to `b`.
fn point_segment_dist2(p: [f64; 2], a: [f64; 2], b: [f64; 2]) -> f64 {
    Segment::new(a, b).dist2(p)
}

/// Fits quads to one component: `[hull or occluded quad, second reading, quad from the inner edge]`,
/// each `None` when there is none. A component big enough is also tried as an occluded tag
/// ([`border_lines`], [`visibility`]) when `params.occluded` is set; that fit wins only when it finds a hidden stretch
/// of the border, and is a second candidate when it finds another quad than the hull's. With
/// `params.occluded_inner`, the component is also tried as a border's inner edge ([`fit_from_inner`]).
pub(crate) fn fit_quad(binary: &ImageBuf, comp: &Component, params: &QuadParams) -> [Option<Quad>; 3] {
    let max_len = 4 * comp.area + 16;
    let boundary = trace_boundary(binary, comp.start, max_len);
    if boundary.len() < 8 {
        return [None, None, None];
    }
    let pts: Vec<[f64; 2]> = boundary.iter().map(|&(x, y)| [x as f64, y as f64]).collect();
    let (fast, try_occluded) = fit_hull_quad(&pts, params);
    if !try_occluded || !params.occluded {
        return [fast, None, None];
    }
    // The hull quad stands unless the occluded fit finds a hidden stretch (so tags seen whole keep
    // exactly the corners they always had).
    let seed = border_lines(&pts, params);
    let occ = seed.and_then(|(q, tol)| visibility(&q, &pts, tol));
    if let Some(q) = occ.clone().filter(Quad::is_occluded) {
        return [Some(q), None, None];
    }
    if !params.occluded_inner {
        return [fast, None, None];
    }
    // A cover small enough to leave the whole border's outline (a coin on a corner, its outline crossing
    // the corner) puts the hull quad's corner on the cover: the sides' lines are a second reading, kept
    // when a corner is more than a cell from the hull quad's (motion blur rounds corners by less: at half
    // a cell, one 45 px tag of 60 on `motion` got a second, worse reading).
    let lines = occ.filter(|q| fast.as_ref().is_none_or(|f| !same_tag(q, f, 8.0)));
    // The component may also be the inner edge of a border whose own outer contour was lost.
    let inner = seed.and_then(|(q, tol)| fit_from_inner(binary, &q, tol, params, Seed::InnerLine));
    [fast, lines, inner]
}

/// A tag cut by the image's edge, from the black component `comp` touching it: the contour's points on
/// the image's outermost rows and columns are the image's edge, not the tag's; of the rest, the four
/// lines that explain most ([`border_lines`]), each side at least half seen, a corner outside the image
/// (or not seen) the intersection of its sides' lines. The quad's centre must lie in the image. `None`
/// when it is not such a tag. A contour too simple for that (a corner a pixel or two outside) gives its
/// hull quad, with the stretches it did not see when there are.
pub(crate) fn fit_cut(binary: &ImageBuf, comp: &Component, params: &QuadParams) -> Option<Quad> {
    // A cut tag's outer contour runs around it once and, where the threshold left its border hollow and
    // the image's edge opens it, back along the inside: at most about twice its hull's perimeter, which
    // the bounding box's bounds (boundary pixels are 1 to 1.4 px apart). A longer one is not a tag.
    let max_len = 4 * (comp.x1 - comp.x0 + comp.y1 - comp.y0);
    let boundary = trace_boundary(binary, comp.start, max_len);
    if boundary.len() > max_len {
        return None;
    }
    let (w, h) = (binary.width as f64 - 1.0, binary.height as f64 - 1.0);
    let off = |p: [f64; 2]| p[0] <= 0.0 || p[1] <= 0.0 || p[0] >= w || p[1] >= h;
    let pts: Vec<[f64; 2]> = boundary.iter().map(|&(x, y)| [x as f64, y as f64]).collect();
    let inside: Vec<[f64; 2]> = pts.iter().copied().filter(|&p| !off(p)).collect();
    if inside.len() < 4 * params.occluded_min_side as usize || inside.len() == pts.len() {
        return None;
    }
    let Some((q, tol)) = border_lines_masked(&pts, params, &off, true) else {
        // The tag only grazes the image's edge (a corner a pixel or two outside: a few contour points on
        // the edge, the contour too plain for the lines' fit): its hull quad stands, with what it did not see.
        if (pts.len() - inside.len()) * 20 > pts.len() {
            return None;
        }
        let q = fit_hull_quad(&pts, params).0?;
        return Some(visibility_of(&q.corners, &inside, 1.5, true).unwrap_or(q));
    };
    if off(centre(&q)) {
        return None;
    }
    visibility_of(&q, &inside, tol, true).filter(Quad::is_occluded)
}

/// Whether two quads are the same tag: every corner of `a` within `1 / per_side` of its shortest side
/// of a corner of `b` (16: half a cell; two tags' corners are cells apart).
fn same_tag(a: &Quad, b: &Quad, per_side: f64) -> bool {
    let side = (0..4).map(|i| dist(a.corners[i], a.corners[(i + 1) % 4])).fold(f64::INFINITY, f64::min);
    a.corners.iter().all(|&p| b.corners.iter().any(|&r| dist(p, r) <= side / per_side))
}

/// The outer border of a tag found from its inner edge: `qi`, the quad of a contour's four lines
/// ([`border_lines`], points within `tol` of them on it), taken as the contour of the black line along
/// the border's inner edge (the course tag's border is two cells of its eight, so that line is a
/// component of its own wherever the border is wide enough to be flat inside; the three black
/// orientation cells notch it, so its contour is never a plain quad), the binary image is
/// searched outwards from each of its sides for the border's outer edge, and a line is fitted robustly
/// to the edge points found. This finds tags whose outer contour merged with a dark cover and, through
/// it, with the dark outline of the paper or the background (the cover reaches at most 1.5 cells in, so
/// never the inner edge). A border seen whole usually has its own component: [`fit_quads`] keeps this
/// quad only when no component's own contour gave the same one.
fn fit_from_inner(binary: &ImageBuf, qi: &[[f64; 2]; 4], tol: f64, params: &QuadParams, seed: Seed) -> Option<Quad> {
    let qi = *qi;
    let side_in: [f64; 4] = std::array::from_fn(|i| dist(qi[i], qi[(i + 1) % 4]));
    let s = side_in.iter().sum::<f64>() / 4.0;
    // The inner quad's centre (where its diagonals meet: the centre under perspective too) and its
    // distance from each side's line: the outer edge is twice as far from it (the border is two cells
    // of the eight, the inside four).
    let centre = meet(&line_through(qi[0], qi[2])?, &line_through(qi[1], qi[3])?)?;
    let (w, h) = (binary.width as i32, binary.height as i32);
    let black = |p: [f64; 2]| {
        let (x, y) = (p[0].round() as i32, p[1].round() as i32);
        x >= 0 && y >= 0 && x < w && y < h && binary.data[(y * w + x) as usize] == BLACK
    };
    let mut lines = [Line2 { n: [0.0; 2], c: 0.0 }; 4];
    for i in 0..4 {
        let (a, b) = (qi[i], qi[(i + 1) % 4]);
        let l = side_in[i];
        let u = [(b[0] - a[0]) / l, (b[1] - a[1]) / l];
        // Outwards (the quad is clockwise on screen). The outer edge is two cells (half the inner side)
        // out, less the inner line's width (up to about half a cell); rays start just past the line's own
        // boundary pixel and cover the outer side's whole length (about twice the inner one), one per two
        // pixels, in steps of a pixel; each stops at its first step from black to white, the outer edge
        // where it is seen.
        let out = [u[1], -u[0]];
        let (d0, d1) = match seed {
            Seed::InnerLine => (2.0, 0.75 * s),
            // The predicted outer edge itself: from inside the border (a fifth of the tag in: the border
            // is a quarter of the course tag; the prediction and the binary's edge are off by less, see
            // [`fit_near`]) to the same error outside.
            Seed::Prediction => (-NEAR_REACH * s, NEAR_REACH * s),
            // From the white inside, a cell in (past the line along the inner edge of a border flat
            // inside), to three cells out.
            Seed::Hole => {
                let h = (centre[0] - a[0]) * out[0] + (centre[1] - a[1]) * out[1];
                (0.5 * -h, 1.5 * -h)
            }
        };
        let mut found: Vec<[f64; 2]> = Vec::new();
        // From the white inside, one ray per pixel of the outer side (small tags), at most 24.
        let steps = if seed == Seed::Hole { ((2.0 * l).ceil() as usize).min(24) } else { l.ceil() as usize };
        // The outer side is about twice the inner one: from half a side before it to half a side past it;
        // a predicted outer side is the side itself.
        let (t0, span) = if seed == Seed::Prediction { (0.0, 1.0) } else { (-0.5, 2.0) };
        for k in 0..=steps {
            let t = t0 + span * k as f64 / steps as f64;
            let o = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let mut d = d0;
            let mut prev: Option<[f64; 2]> = None;
            while d <= d1 {
                let p = [o[0] + d * out[0], o[1] + d * out[1]];
                let is_black = black(p);
                if !is_black {
                    if let Some(pb) = prev {
                        found.push([pb[0].round(), pb[1].round()]);
                        break;
                    }
                }
                prev = is_black.then_some(p);
                d += 1.0;
            }
        }
        let line = robust_line(&found, tol)?;
        // Normal pointing outwards, as the inner side's.
        lines[i] = if line.n[0] * out[0] + line.n[1] * out[1] < 0.0 {
            Line2 { n: [-line.n[0], -line.n[1]], c: -line.c }
        } else {
            line
        };
    }
    let q = corners_of(&lines)?;
    if !plausible(&q, params) {
        return None;
    }
    // A two-cell border around a four-cell inner square: the outer quad has about four times the inner
    // one's area (less the width of the inner line, which the contour lies outside of).
    let ratio = polygon_area(&q) / polygon_area(&qi);
    let inside = || qi.iter().all(|&p| (0..4).all(|j| cross(q[j], q[(j + 1) % 4], p) > 0.0));
    let shaped = match seed {
        Seed::InnerLine => (2.0..=6.0).contains(&ratio) && inside(),
        // From the white inside: four times (3.64-4.01 on the `occluded` preset: the quad is at the boundary
        // pixels, about half a pixel in, the white eaten into by the threshold).
        Seed::Hole => (3.3..=4.8).contains(&ratio) && inside(),
        // The predicted outer quad: each corner where the seed's is, to within what the rays reach across
        // both its sides (a line fitted to a short stretch of a side and tilted would put a corner farther).
        Seed::Prediction => (0..4).all(|j| dist(q[j], qi[j]) <= 2.0 * NEAR_REACH * s),
    };
    if !shaped {
        return None;
    }
    if seed == Seed::Hole {
        // The inside is the middle of the tag: the tag's centre is where the diagonals of both squares meet
        // (under perspective too), and each inner corner lies on the diagonal to its outer corner (on the
        // `occluded` preset: within 0.021 and 0.048 of the side; other quads the search finds, 0.057 and
        // 0.135 median).
        let cq = meet(&line_through(q[0], q[2])?, &line_through(q[1], q[3])?)?;
        let side = (0..4).map(|i| dist(q[i], q[(i + 1) % 4])).sum::<f64>() / 4.0;
        let on_diagonal = qi.iter().all(|&p| {
            let k = (0..4).min_by(|&a, &b| dist(q[a], p).total_cmp(&dist(q[b], p))).unwrap_or(0);
            line_through(cq, q[k]).is_some_and(|l| (l.n[0] * p[0] + l.n[1] * p[1] - l.c).abs() <= 0.08 * side)
        });
        if dist(cq, centre) > 0.05 * side || !on_diagonal {
            return None;
        }
    }
    // Where the border is seen: the points of each side where the binary image steps from black inside
    // to white outside within `tol` of the line (rays near the corners run along the next side, so the
    // rays' own edge points say little there).
    let mut edge_pts: Vec<[f64; 2]> = Vec::new();
    let reach = (2.0 * tol).ceil() as i32;
    for i in 0..4 {
        let (a, b) = (q[i], q[(i + 1) % 4]);
        let l = dist(a, b);
        let out = [(b[1] - a[1]) / l, -(b[0] - a[0]) / l];
        let steps = l.ceil() as usize;
        for k in 0..=steps {
            let t = k as f64 / steps as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let at = |j: i32| black([p[0] + 0.5 * j as f64 * out[0], p[1] + 0.5 * j as f64 * out[1]]);
            if (-reach..reach).any(|j| at(j) && !at(j + 1)) {
                edge_pts.push(p);
            }
        }
    }
    // A predicted tag is vouched for by the track: every side at least half seen is enough (the bounds on
    // the unseen perimeter are the contour's evidence that a quad is a tag).
    visibility_of(&q, &edge_pts, tol, seed == Seed::Prediction)
}

/// How far (in tag sizes) [`fit_near`] searches across each predicted side for the border's outer edge,
/// inwards and outwards: 0.2. On Tag0.mp4 a track's prediction is off by 0.007 of the tag's size in
/// median, 0.036 p99, 0.090 at most (corners' RMS, the common shift aside), and the binary image's edge of
/// a bloomed border lies up to about 0.1 inside the true one; the rays must start inside the border, whose
/// inner edge is 0.25 in (the course tag's two cells of eight).
const NEAR_REACH: f64 = 0.2;

/// The quad stage seeded by a prediction (a track's, in binary-image pixels, clockwise on screen): the
/// border's outer edge searched for across each predicted side ([`NEAR_REACH`] each way) where the binary
/// image steps from black to white outwards, a line fitted robustly to each side's edge points, and the
/// stretches of the sides not seen hidden ([`Quad::hidden`]). This finds a tag whose border a bright band
/// (bloom, a glare, a light cover crossing the tag) has cut into pieces, none of them a quad: the
/// components' own contours cannot, and the track vouches for it being one tag. Every side must be at
/// least half seen; `None` otherwise, when the lines make no plausible quad with each corner near the
/// (shifted) prediction's, or when the prediction is no plausible quad, misses the image or is more than
/// twice the image's size (a diverging track: the search's cost grows with the size).
pub(crate) fn fit_near(binary: &ImageBuf, pred: &[[f64; 2]; 4], params: &QuadParams) -> Option<Quad> {
    let (w, h) = (binary.width as f64, binary.height as f64);
    let (lo, hi) = pred.iter().fold(([f64::INFINITY; 2], [f64::NEG_INFINITY; 2]), |(lo, hi), p| {
        ([lo[0].min(p[0]), lo[1].min(p[1])], [hi[0].max(p[0]), hi[1].max(p[1])])
    });
    let misses = hi[0] < 0.0 || hi[1] < 0.0 || lo[0] > w || lo[1] > h;
    if !plausible(pred, params) || misses || polygon_area(pred).sqrt() > 2.0 * w.max(h) {
        return None;
    }
    let [dx, dy] = outline_shift(binary, pred)?;
    let seed = pred.map(|p| [p[0] + dx, p[1] + dy]);
    fit_from_inner(binary, &seed, 1.5, params, Seed::Prediction)
}

/// How far [`fit_near`] looks for the predicted outline, in tag sizes each way: 0.5. A track's prediction
/// is off mostly by a common shift when the camera jerks (Tag0.mp4 frames 308 and 401: about 0.3 of the
/// tag's size); a neighbouring tag is at least a size away.
const NEAR_SHIFT: f64 = 0.5;

/// The shift (binary-image pixels, within [`NEAR_SHIFT`] of the tag's size) that puts most of the outline
/// of `pred` on the binary image's outward black-to-white steps (black a pixel inside, white a pixel
/// outside): where the border's outer edge is, whatever parts of it are washed out. `None` when no shift
/// puts a quarter of the outline on such steps. About 160 samples of the outline at most, and on tags over
/// 24 px shifts two pixels apart, then the best one's neighbours (a step's test holds over about 2 px of
/// shift; the best may then be a pixel past the bound): some 1.6 M pixel tests for a 200 px tag rather than
/// 30 M.
fn outline_shift(binary: &ImageBuf, pred: &[[f64; 2]; 4]) -> Option<[f64; 2]> {
    let (w, h) = (binary.width as i32, binary.height as i32);
    let black = |x: i32, y: i32| x >= 0 && y >= 0 && x < w && y < h && binary.data[(y * w + x) as usize] == BLACK;
    let perim: f64 = (0..4).map(|i| dist(pred[i], pred[(i + 1) % 4])).sum();
    let spacing = (perim / 160.0).max(1.0);
    // Samples along each side: the pixels a step inwards and a step outwards of the outline.
    let mut samples: Vec<([i32; 2], [i32; 2])> = Vec::new();
    for i in 0..4 {
        let (a, b) = (pred[i], pred[(i + 1) % 4]);
        let l = dist(a, b);
        let out = [(b[1] - a[1]) / l, -(b[0] - a[0]) / l];
        let steps = (l / spacing).ceil() as usize;
        for k in 0..steps {
            let t = (k as f64 + 0.5) / steps as f64;
            let p = [a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1])];
            let at = |d: f64| [(p[0] + d * out[0]).round() as i32, (p[1] + d * out[1]).round() as i32];
            samples.push((at(-1.0), at(1.0)));
        }
    }
    let hits = |[dx, dy]: [i32; 2]| {
        samples.iter().filter(|(i, o)| black(i[0] + dx, i[1] + dy) && !black(o[0] + dx, o[1] + dy)).count()
    };
    let r = (NEAR_SHIFT * polygon_area(pred).sqrt()).ceil() as i32;
    let step = if r > 12 { 2 } else { 1 };
    // The most hits; of equals, the smallest shift.
    let mut best: Option<(usize, i32, [i32; 2])> = None;
    let consider = |d: [i32; 2], best: &mut Option<(usize, i32, [i32; 2])>| {
        let (n, d2) = (hits(d), d[0] * d[0] + d[1] * d[1]);
        if best.is_none_or(|(bn, bd, _)| n > bn || (n == bn && d2 < bd)) {
            *best = Some((n, d2, d));
        }
    };
    for dy in (-r..=r).step_by(step as usize) {
        for dx in (-r..=r).step_by(step as usize) {
            consider([dx, dy], &mut best);
        }
    }
    if step > 1 {
        let (_, _, [cx, cy]) = best?;
        for dy in cy - 1..=cy + 1 {
            for dx in cx - 1..=cx + 1 {
                consider([dx, dy], &mut best);
            }
        }
    }
    let (n, _, [dx, dy]) = best?;
    (n as f64 >= 0.25 * samples.len() as f64).then_some([dx as f64, dy as f64])
}

/// What the inner quad of [`fit_from_inner`] is.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Seed {
    /// The contour of the black line along the border's inner edge (about the line's width outside the
    /// inner edge).
    InnerLine,
    /// The white inside of the border ([`fit_from_hole`]): the inner edge itself.
    Hole,
    /// A prediction of the outer edge ([`fit_near`]).
    Prediction,
}

fn line_through(a: [f64; 2], b: [f64; 2]) -> Option<Line2> {
    let l = dist(a, b);
    if !(l > 0.0) {
        return None;
    }
    let n = [-(b[1] - a[1]) / l, (b[0] - a[0]) / l];
    Some(Line2 { n, c: n[0] * a[0] + n[1] * a[1] })
}

/// The outer border of a tag found from its white inside (the four by four cells within the border):
/// `members` are white components ([`segment::white_components`]), the pieces of one hole of a black
/// component (the black ID and orientation cells split it). Their convex hull is the inside square with
/// up to three corners cut off (the black orientation cells; the cut sides are at most 1.4 cells long, each
/// side at least 2 of its 4 cells): the four longest sides of the hull, simplified, are the seed of the
/// outwards search of [`fit_from_inner`]. This finds tags whose border merged with a dark cover and has no
/// black line of its own along its inner edge (small tags, whose border is solid black in the binary image;
/// noisy ones).
fn fit_from_hole(
    binary: &ImageBuf,
    holes: &WhiteComponents,
    members: &[&WhiteComponent],
    params: &QuadParams,
) -> Option<Quad> {
    // The hull of the pieces is the hull of their runs' ends.
    let mut pts: Vec<[f64; 2]> = Vec::new();
    let mut area = 0usize;
    for m in members {
        area += m.area;
        for &(y, x0, x1) in holes.runs_of(m) {
            pts.push([y as f64, x0 as f64]);
            pts.push([y as f64, (x1 - 1) as f64]);
        }
    }
    // The points are (y, x): the runs come in scan order, so the hull's sort finds them sorted; the swap
    // mirrors the plane, so the hull comes back reversed.
    let hull: Vec<[f64; 2]> = convex_hull(&pts).iter().rev().map(|p| [p[1], p[0]]).collect();
    if hull.len() < 4 {
        return None;
    }
    let hull_area = polygon_area(&hull);
    let qi = enclosing_parallelogram(&hull)?;
    let qa = polygon_area(&qi);
    let inner_params = QuadParams { occluded_min_side: 0.4 * params.occluded_min_side, ..params.clone() };
    // The hull fills the parallelogram but for the three cut corners (at most about 0.9 of it, at least
    // about 0.8: 0.81-0.90 on the `occluded` preset); the white is 9 to 13 cells of the 16 (0.57-0.85).
    if !plausible(&qi, &inner_params)
        || !(0.78 * qa..=0.94 * qa).contains(&hull_area)
        || !(0.4 * qa..=0.92 * qa).contains(&(area as f64))
    {
        return None;
    }
    fit_from_inner(binary, &qi, 1.5, params, Seed::Hole)
}

/// The smallest parallelogram holding the convex polygon `hull` (positive area): two of its sides
/// flush with sides of the hull, each opposite side through the hull's farthest vertex. Corners
/// clockwise on screen.
fn enclosing_parallelogram(hull: &[[f64; 2]]) -> Option<[[f64; 2]; 4]> {
    let n = hull.len();
    // Per hull side: its line (normal pointing inwards) and the hull's width across it.
    let strips: Vec<(Line2, f64)> = (0..n)
        .filter_map(|i| {
            let l = line_through(hull[i], hull[(i + 1) % n])?;
            let w = hull.iter().map(|p| l.n[0] * p[0] + l.n[1] * p[1] - l.c).fold(0.0, |m: f64, d| m.max(d.abs()));
            Some((l, w))
        })
        .collect();
    let mut best: Option<(f64, usize, usize)> = None;
    for a in 0..strips.len() {
        for b in a + 1..strips.len() {
            let (la, wa) = strips[a];
            let (lb, wb) = strips[b];
            let sin = (la.n[0] * lb.n[1] - la.n[1] * lb.n[0]).abs();
            if sin < 0.2 {
                continue;
            }
            let area = wa * wb / sin;
            if best.is_none_or(|(ba, _, _)| area < ba) {
                best = Some((area, a, b));
            }
        }
    }
    let (_, a, b) = best?;
    let side = |k: usize, far: bool| {
        let (l, _) = strips[k];
        if !far {
            return l;
        }
        // The parallel line through the farthest vertex (same normal).
        let c = hull.iter().map(|p| l.n[0] * p[0] + l.n[1] * p[1]).fold(f64::NEG_INFINITY, f64::max);
        let c2 = hull.iter().map(|p| l.n[0] * p[0] + l.n[1] * p[1]).fold(f64::INFINITY, f64::min);
        Line2 { n: l.n, c: if (c - l.c).abs() > (c2 - l.c).abs() { c } else { c2 } }
    };
    let (ea, fa, eb, fb) = (side(a, false), side(a, true), side(b, false), side(b, true));
    let mut q = [meet(&ea, &eb)?, meet(&eb, &fa)?, meet(&fa, &fb)?, meet(&fb, &ea)?];
    if polygon_area(&q) < 0.0 {
        q.swap(1, 3);
    }
    Some(q)
}

/// The white components that are the pieces of one tag's inside, each group given by its largest piece:
/// the components whose bounding boxes lie in that piece's grown by a third of its size (the pieces of the
/// four by four cells are at least three cells of them wide or tall, the others within a cell of them).
fn hole_groups<'a>(holes: &'a WhiteComponents, own: &[Quad], params: &QuadParams) -> Vec<Vec<&'a WhiteComponent>> {
    let mut by_x: Vec<&WhiteComponent> = holes.comps.iter().collect();
    by_x.sort_by_key(|c| c.x0);
    let min_extent = (0.3 * params.occluded_min_side) as usize;
    let mut out = Vec::new();
    for seed in &holes.comps {
        let (bw, bh) = (seed.x1 - seed.x0, seed.y1 - seed.y0);
        if bw.min(bh) < min_extent || seed.area < 2 * min_extent * min_extent {
            continue;
        }
        // Inside a tag-sized quad of a component's own contour: that tag's inside (or no tag's), which
        // the quad stands for.
        let centre = [(seed.x0 + seed.x1) as f64 / 2.0, (seed.y0 + seed.y1) as f64 / 2.0];
        let bbox_area = (bw * bh) as f64;
        if own.iter().any(|q| {
            (2.5 * bbox_area..=9.0 * bbox_area).contains(&polygon_area(&q.corners))
                && !q.is_occluded()
                && (0..4).all(|j| cross(q.corners[j], q.corners[(j + 1) % 4], centre) > 0.0)
        }) {
            continue;
        }
        let g = bw.max(bh) / 3 + 1;
        let (gx0, gy0, gx1, gy1) = (seed.x0.saturating_sub(g), seed.y0.saturating_sub(g), seed.x1 + g, seed.y1 + g);
        let lo = by_x.partition_point(|c| c.x0 < gx0);
        let hi = by_x.partition_point(|c| c.x0 < gx1);
        let near: Vec<&WhiteComponent> =
            by_x[lo..hi].iter().copied().filter(|c| c.y0 >= gy0 && c.x1 <= gx1 && c.y1 <= gy1).collect();
        // The largest piece seeds the group (the others would find the same tag, or less of it).
        if near.iter().any(|c| c.area > seed.area || (c.area == seed.area && (c.y0, c.x0) < (seed.y0, seed.x0))) {
            continue;
        }
        // The pieces are cut apart where a black cell meets another at a corner, by a thin line of black:
        // a piece joins the group when it comes within `gap` black pixels of a piece in it (a white speck
        // in the border is farther from the inside).
        let gap = 1;
        let mut members: Vec<&WhiteComponent> = vec![seed];
        let mut left: Vec<&WhiteComponent> = near.into_iter().filter(|c| !std::ptr::eq(*c, seed)).collect();
        let mut k = 0;
        while k < members.len() {
            let m = members[k];
            let (joined, rest): (Vec<_>, Vec<_>) = left.into_iter().partition(|c| pieces_touch(holes, m, c, gap));
            members.extend(joined);
            left = rest;
            k += 1;
        }
        out.push(members);
    }
    out
}

/// Whether two white components come within `gap` pixels of each other (at most `gap` black pixels
/// between them along a row, a column or a diagonal).
fn pieces_touch(holes: &WhiteComponents, a: &WhiteComponent, b: &WhiteComponent, gap: u32) -> bool {
    let g = gap as usize + 1;
    if a.x0 > b.x1 + g || b.x0 > a.x1 + g || a.y0 > b.y1 + g || b.y0 > a.y1 + g {
        return false;
    }
    let g = gap + 1;
    holes.runs_of(a).iter().any(|&(ya, a0, a1)| {
        holes.runs_of(b).iter().any(|&(yb, b0, b1)| ya.abs_diff(yb) <= g && a0 <= b1 - 1 + g && b0 <= a1 - 1 + g)
    })
}

fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    (b[0] - a[0]).hypot(b[1] - a[1])
}

/// A line through most of `pts` (at least 40% of them within `tol`), by consensus over pairs of points
/// then total least squares on its inliers, twice; `None` when no line holds that many.
fn robust_line(pts: &[[f64; 2]], tol: f64) -> Option<Line2> {
    let n = pts.len();
    if n < 8 {
        return None;
    }
    let count = |l: &Line2| pts.iter().filter(|p| (l.n[0] * p[0] + l.n[1] * p[1] - l.c).abs() <= tol).count();
    let mut best: Option<(usize, Line2)> = None;
    let tries = 32.min(n);
    for k in 0..tries {
        let i = k * n / tries;
        for j in [(i + n / 3) % n, (i + n / 2) % n] {
            let (a, b) = (pts[i], pts[j]);
            let l = dist(a, b);
            if l < 1.0 {
                continue;
            }
            let nrm = [-(b[1] - a[1]) / l, (b[0] - a[0]) / l];
            let line = Line2 { n: nrm, c: nrm[0] * a[0] + nrm[1] * a[1] };
            let c = count(&line);
            if best.as_ref().is_none_or(|(bc, _)| c > *bc) {
                best = Some((c, line));
            }
        }
    }
    let (c, mut line) = best?;
    if c * 5 < n * 2 {
        return None;
    }
    for _ in 0..2 {
        let l0 = line;
        let mut it = pts.iter().copied().filter(|p| (l0.n[0] * p[0] + l0.n[1] * p[1] - l0.c).abs() <= tol);
        line = tls_line(&mut it)?;
    }
    Some(line)
}

/// The hull quad and its checks; also whether the component is worth trying as an occluded border
/// (big enough: [`QuadParams::occluded_min_side`]).
fn fit_hull_quad(pts: &[[f64; 2]], params: &QuadParams) -> (Option<Quad>, bool) {
    let hull = convex_hull(pts);
    let Some(idx) = max_area_quad(&hull) else { return (None, false) };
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
    if hull_area <= 0.0 {
        return (None, false);
    }
    // Worth trying as occluded when big enough: a dark occluder merges with the border (and with dark
    // things beyond the paper), so the hull quad's fill says nothing then.
    let big = qa >= params.occluded_min_side.powi(2);
    if qa < 0.5 * hull_area {
        return (None, big);
    }
    let mut ok = qa / hull_area >= min_fill;
    let mut perim = 0.0;
    for i in 0..4 {
        let a = q[i];
        let b = q[(i + 1) % 4];
        let side = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if side < params.min_side {
            return (None, big);
        }
        perim += side;
        // Interior angle at b.
        let c = q[(i + 2) % 4];
        let (ux, uy) = (a[0] - b[0], a[1] - b[1]);
        let (vx, vy) = (c[0] - b[0], c[1] - b[1]);
        let cosang = (ux * vx + uy * vy) / ((ux * ux + uy * uy).sqrt() * (vx * vx + vy * vy).sqrt());
        if cosang.acos().to_degrees() < params.min_angle_deg {
            return (None, big);
        }
    }
    // The quad through the boundary pixels lies half a pixel inside the edges: its area grown by that.
    if qa + 0.5 * perim + 1.0 < params.min_size.powi(2) {
        return (None, big);
    }
    // Boundary pixels must hug the quad.
    let mut sse = 0.0;
    let segs: [Segment; 4] = std::array::from_fn(|i| Segment::new(q[i], q[(i + 1) % 4]));
    for &p in pts.iter() {
        let mut m = f64::INFINITY;
        for sg in &segs {
            m = m.min(sg.dist2(p));
        }
        sse += m;
    }
    let rms = (sse / pts.len() as f64).sqrt();
    ok &= rms <= params.max_rms_abs + params.max_rms_rel * perim / 4.0;
    // Every quad big enough is tried as occluded too: a notch at a corner can sit right under the hull
    // quad's corner, so distance from it does not show the notch.
    (ok.then_some(Quad::clean(q)), big)
}

/// Douglas–Peucker simplification of the closed contour `pts`: the indices of the kept vertices, in
/// order; `None` past `max_verts` vertices (not a polygon of a few sides: given up early).
fn simplify_closed(pts: &[[f64; 2]], eps: f64, max_verts: usize) -> Option<Vec<usize>> {
    let n = pts.len();
    // Split at the first point and the point farthest from it.
    let far = (0..n)
        .max_by(|&a, &b| {
            let da = (pts[a][0] - pts[0][0]).powi(2) + (pts[a][1] - pts[0][1]).powi(2);
            let db = (pts[b][0] - pts[0][0]).powi(2) + (pts[b][1] - pts[0][1]).powi(2);
            da.total_cmp(&db)
        })
        .unwrap_or(0);
    if far == 0 {
        return Some(vec![0]);
    }
    let mut count = 2usize;
    let mut keep = vec![false; n];
    keep[0] = true;
    keep[far] = true;
    let at = |i: usize| pts[i % n];
    let mut stack = vec![(0usize, far), (far, n)];
    while let Some((a, b)) = stack.pop() {
        if b <= a + 1 {
            continue;
        }
        let (pa, pb) = (at(a), at(b));
        let (dx, dy) = (pb[0] - pa[0], pb[1] - pa[1]);
        let len = (dx * dx + dy * dy).sqrt().max(1e-9);
        let (mut best, mut bi) = (0.0, a);
        for i in a + 1..b {
            let p = at(i);
            let d = ((p[0] - pa[0]) * dy - (p[1] - pa[1]) * dx).abs() / len;
            if d > best {
                best = d;
                bi = i;
            }
        }
        if best > eps {
            keep[bi % n] = true;
            count += 1;
            if count > max_verts {
                return None;
            }
            stack.push((a, bi));
            stack.push((bi, b));
        }
    }
    Some((0..n).filter(|&i| keep[i]).collect())
}

/// A line n·p = c (n unit) fitted by total least squares to points.
#[derive(Clone, Copy, Debug)]
struct Line2 {
    n: [f64; 2],
    c: f64,
}

fn tls_line(pts: &mut dyn Iterator<Item = [f64; 2]>) -> Option<Line2> {
    let (mut s, mut sx, mut sy, mut sxx, mut sxy, mut syy) = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0);
    for p in pts {
        s += 1.0;
        sx += p[0];
        sy += p[1];
        sxx += p[0] * p[0];
        sxy += p[0] * p[1];
        syy += p[1] * p[1];
    }
    if s < 2.0 {
        return None;
    }
    let (mx, my) = (sx / s, sy / s);
    let (cxx, cxy, cyy) = (sxx / s - mx * mx, sxy / s - mx * my, syy / s - my * my);
    // The direction: the principal axis of the scatter; the normal is perpendicular to it.
    let theta = 0.5 * (2.0 * cxy).atan2(cxx - cyy);
    let n = [-theta.sin(), theta.cos()];
    Some(Line2 { n, c: n[0] * mx + n[1] * my })
}

fn meet(a: &Line2, b: &Line2) -> Option<[f64; 2]> {
    let det = a.n[0] * b.n[1] - a.n[1] * b.n[0];
    if det.abs() < 0.05 {
        return None; // closer than about 3 degrees to parallel
    }
    Some([(a.c * b.n[1] - b.c * a.n[1]) / det, (a.n[0] * b.c - b.n[0] * a.c) / det])
}

/// Bins along a side for its visibility (which stretches of the side the contour follows).
const VIS_BINS: usize = 48;

/// The occlusion-robust fit's lines: the four lines that explain most of the contour `pts` (see the
/// module doc), each refitted to the contour points on it (the visible part of each side): the quad
/// they make and the distance (px) within which a contour point counts as on a side; `None` when no
/// four lines make a plausible quad, or the contour is a plain quad (the hull quad has it).
fn border_lines(pts: &[[f64; 2]], params: &QuadParams) -> Option<([[f64; 2]; 4], f64)> {
    border_lines_masked(pts, params, &|_| false, false)
}

/// [`border_lines`] where the contour points `off(p)` are not on the tag's border (the image's edge
/// cutting the tag): no line is made of them and they count for no side; with `on_hull`, lines only of
/// runs along the contour's convex hull (a tag seen whole but for what lies beyond the image is convex:
/// its edges are on the hull, the inner side of a border the threshold leaves hollow is not).
fn border_lines_masked(
    pts: &[[f64; 2]],
    params: &QuadParams,
    off: &dyn Fn([f64; 2]) -> bool,
    on_hull: bool,
) -> Option<([[f64; 2]; 4], f64)> {
    let n = pts.len();
    let perim_px = n as f64;
    // Not past 3 px: a shallow cover on a corner of a big tag cuts it by only a few pixels.
    let eps = (0.012 * perim_px).clamp(1.2, 3.0);
    let verts = simplify_closed(pts, eps, 32)?;
    let m = verts.len();
    // Four vertices: a quad seen whole (the hull quad has it).
    if m <= 4 {
        return None;
    }
    // Runs: contour index ranges [a, b] (b may pass n: wraps) between consecutive vertices.
    let runs: Vec<(usize, usize)> =
        (0..m).map(|j| (verts[j], if j + 1 < m { verts[j + 1] } else { verts[0] + n })).collect();
    let at = |i: usize| pts[i % n];
    let run_len = |r: &(usize, usize)| {
        let (a, b) = (at(r.0), at(r.1));
        ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt()
    };
    // Group collinear runs (the two pieces of a side with a notch between them) by their lines.
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&a, &b| run_len(&runs[b]).total_cmp(&run_len(&runs[a])));
    let min_run = (0.08 * perim_px / 4.0).max(3.0);
    let hull = if on_hull { convex_hull(pts) } else { Vec::new() };
    let mut groups: Vec<(Line2, Vec<usize>, f64)> = Vec::new(); // line of the longest run, runs, total length
    for &j in &order {
        let len = run_len(&runs[j]);
        if len < min_run {
            break;
        }
        let (a, b) = (at(runs[j].0), at(runs[j].1));
        let mid = at((runs[j].0 + runs[j].1) / 2);
        if off(mid) || (on_hull && !near_polygon(&hull, mid, 1.5)) {
            continue;
        }
        let dir = [(b[0] - a[0]) / len, (b[1] - a[1]) / len];
        let joined = groups.iter_mut().find(|(l, _, _)| {
            let along = -l.n[1] * dir[0] + l.n[0] * dir[1]; // same direction of travel
            along > 0.985
                && (l.n[0] * a[0] + l.n[1] * a[1] - l.c).abs() < 2.0 * eps
                && (l.n[0] * b[0] + l.n[1] * b[1] - l.c).abs() < 2.0 * eps
        });
        match joined {
            Some(g) => {
                g.1.push(j);
                g.2 += len;
            }
            None => {
                // Normal to the left of travel, as tls_line's orientation is arbitrary: fixed below.
                let n_ = [dir[1], -dir[0]];
                groups.push((Line2 { n: n_, c: n_[0] * a[0] + n_[1] * a[1] }, vec![j], len));
            }
        }
    }
    if groups.len() < 4 {
        return None;
    }
    groups.truncate(6);
    // Each group's line from all its runs' points; its position on the contour (for the cyclic order).
    let fitted: Vec<(Line2, usize)> = groups
        .iter()
        .filter_map(|(l0, rs, _)| {
            let mut it = rs.iter().flat_map(|&j| (runs[j].0..=runs[j].1).map(at));
            let mut l = tls_line(&mut it)?;
            if l.n[0] * l0.n[0] + l.n[1] * l0.n[1] < 0.0 {
                l = Line2 { n: [-l.n[0], -l.n[1]], c: -l.c };
            }
            let longest = rs[0];
            Some((l, (runs[longest].0 + runs[longest].1) / 2 % n))
        })
        .collect();
    if fitted.len() < 4 {
        return None;
    }
    let tol = (0.6 * eps).max(1.5);
    let mut best: Option<(usize, [Line2; 4])> = None;
    let k = fitted.len();
    for a in 0..k {
        for b in a + 1..k {
            for c in b + 1..k {
                for d in c + 1..k {
                    let mut sel = [a, b, c, d];
                    sel.sort_by_key(|&g| fitted[g].1);
                    let lines = sel.map(|g| fitted[g].0);
                    let Some(q) = corners_of(&lines) else { continue };
                    if !plausible(&q, params) {
                        continue;
                    }
                    let inl = pts.iter().filter(|&&p| !off(p) && near_sides(&q, p, tol)).count();
                    if best.as_ref().is_none_or(|(bi, _)| inl > *bi) {
                        best = Some((inl, lines));
                    }
                }
            }
        }
    }
    let (_, mut lines) = best?;
    // Refit each side to the contour points nearest it (within tol), twice; then its visibility.
    let mut q = corners_of(&lines)?;
    for _ in 0..2 {
        let mut new = lines;
        let near: Vec<(usize, f64)> = pts.iter().map(|&p| nearest_side(&q, p)).collect();
        for (i, l) in new.iter_mut().enumerate() {
            let mut it =
                pts.iter().zip(&near).filter(|&(&p, &(j, d2))| j == i && d2 <= tol * tol && !off(p)).map(|(&p, _)| p);
            if let Some(f) = tls_line(&mut it) {
                *l = if f.n[0] * lines[i].n[0] + f.n[1] * lines[i].n[1] < 0.0 {
                    Line2 { n: [-f.n[0], -f.n[1]], c: -f.c }
                } else {
                    f
                };
            }
        }
        lines = new;
        q = corners_of(&lines)?;
        if !plausible(&q, params) {
            return None;
        }
    }
    Some((q, tol))
}

/// Which stretches of the sides of `q` the points `pts` (a contour, or edge points found along the sides)
/// follow within `tol`: the quad with its hidden stretches and covered corners, or `None` when too little
/// of the border is seen to vouch for it (see the module doc).
fn visibility(q: &[[f64; 2]; 4], pts: &[[f64; 2]], tol: f64) -> Option<Quad> {
    visibility_of(q, pts, tol, false)
}

/// [`visibility`]; with `at_edge` (a tag cut by the image's edge, `pts` the contour inside the image; or a
/// tag a track predicts, [`fit_near`]), the bounds on how much of the perimeter is unseen do not apply
/// (what lies beyond the image is no cover of unknown depth; the track vouches for the predicted tag),
/// only that every side is at least half seen.
fn visibility_of(q: &[[f64; 2]; 4], pts: &[[f64; 2]], tol: f64, at_edge: bool) -> Option<Quad> {
    let q = *q;
    let sides: [f64; 4] = std::array::from_fn(|i| {
        let (a, b) = (q[i], q[(i + 1) % 4]);
        ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt()
    });
    // Bins of about 2 px (boundary pixels are 1 to 1.4 px apart along a side).
    let nbins: [usize; 4] = sides.map(|l| ((l / 2.0) as usize).clamp(8, VIS_BINS));
    let mut seen = [[false; VIS_BINS]; 4];
    for &p in pts {
        let (i, d2) = nearest_side(&q, p);
        let (a, b) = (q[i], q[(i + 1) % 4]);
        if d2 > tol * tol {
            continue;
        }
        let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
        let t = ((p[0] - a[0]) * dx + (p[1] - a[1]) * dy) / (dx * dx + dy * dy);
        seen[i][((t.max(0.0) * nbins[i] as f64) as usize).min(nbins[i] - 1)] = true;
    }
    let mut perim = 0.0;
    for s in sides {
        perim += s;
    }
    // The stretches of each side the contour does not follow. Rounded corners (pixels, blur) leave about
    // two pixels at each end unseen, which is not occlusion.
    let mut hidden = [None; 4];
    let mut hidden_len = 0.0;
    // The length of the sides the contour follows (boundary pixels are 1 to 1.4 px apart along a side,
    // so their count is no measure of it).
    let mut seen_len = 0.0;
    for i in 0..4 {
        let nb = nbins[i];
        let ends = ((2.5 / sides[i]) * nb as f64).ceil() as usize;
        let min_gap = ((2.5f64 / sides[i]).max(0.06) * nb as f64).ceil() as usize;
        let (mut lo, mut hi) = (nb, 0usize);
        let mut run = 0usize;
        let mut seen_count = 0usize;
        for (bi, &sb) in seen[i][..nb].iter().enumerate() {
            if sb {
                seen_count += 1;
                run = 0;
                continue;
            }
            run += 1;
            // A gap counts when it is long, or when it reaches a corner and is longer than the rounding.
            let start = bi + 1 - run;
            let at_end = start == 0 || bi == nb - 1;
            if run >= min_gap || (at_end && run > ends && (bi == nb - 1 || seen[i][bi + 1])) {
                lo = lo.min(start);
                hi = hi.max(bi + 1);
            }
        }
        seen_len += seen_count as f64 / nb as f64 * sides[i];
        if seen_count * 2 < nb {
            return None; // a side mostly unseen: not a tag this fit can vouch for
        }
        if lo < hi {
            hidden[i] = Some([lo as f64 / nb as f64, hi as f64 / nb as f64]);
            hidden_len += (hi - lo) as f64 / nb as f64 * sides[i];
        }
    }
    // A corner the contour does not come near is cut off (a shallow cover right on it leaves the sides
    // almost whole): its two sides are hidden at least that far from it.
    let min_side = sides.iter().copied().fold(f64::INFINITY, f64::min);
    let cut = (0.025 * min_side).max(2.5);
    for j in 0..4 {
        let d = pts.iter().map(|p| (p[0] - q[j][0]).hypot(p[1] - q[j][1])).fold(f64::INFINITY, f64::min);
        if d > cut {
            let (prev, next) = ((j + 3) % 4, j);
            let tp = 1.0 - d / sides[prev];
            hidden[prev] = Some(hidden[prev].map_or([tp, 1.0], |h| [h[0].min(tp), 1.0]));
            let tn = d / sides[next];
            hidden[next] = Some(hidden[next].map_or([0.0, tn], |h| [0.0, h[1].max(tn)]));
            hidden_len += d;
        }
    }
    if !at_edge && (seen_len < 0.7 * perim || hidden_len > 0.6 * perim / 4.0) {
        return None;
    }
    // A corner is occluded when a hidden stretch reaches it on either of its sides.
    let occluded: [bool; 4] = std::array::from_fn(|i| {
        let into = hidden[(i + 3) % 4].is_some_and(|h| h[1] >= 1.0 - 1e-9);
        let out = hidden[i].is_some_and(|h| h[0] <= 1e-9);
        into || out
    });
    Some(Quad { corners: q, hidden, occluded })
}

fn corners_of(lines: &[Line2; 4]) -> Option<[[f64; 2]; 4]> {
    let mut q = [[0.0; 2]; 4];
    for i in 0..4 {
        q[i] = meet(&lines[(i + 3) % 4], &lines[i])?;
    }
    Some(q)
}

/// Convex, clockwise on screen, sides and angles within the quad stage's bounds.
fn plausible(q: &[[f64; 2]; 4], params: &QuadParams) -> bool {
    if !(polygon_area(q) > 0.0) {
        return false;
    }
    for i in 0..4 {
        let (a, b, c) = (q[i], q[(i + 1) % 4], q[(i + 2) % 4]);
        if cross(a, b, c) <= 0.0 {
            return false;
        }
        let side = ((b[0] - a[0]).powi(2) + (b[1] - a[1]).powi(2)).sqrt();
        if side < params.min_side.max(params.occluded_min_side) {
            return false;
        }
        let (ux, uy) = (a[0] - b[0], a[1] - b[1]);
        let (vx, vy) = (c[0] - b[0], c[1] - b[1]);
        let cosang = (ux * vx + uy * vy) / ((ux * ux + uy * uy).sqrt() * (vx * vx + vy * vy).sqrt());
        if cosang.acos().to_degrees() < params.min_angle_deg {
            return false;
        }
    }
    true
}

/// Whether `p` lies within `tol` of the closed polygon `poly`'s boundary.
fn near_polygon(poly: &[[f64; 2]], p: [f64; 2], tol: f64) -> bool {
    let n = poly.len();
    (0..n).any(|i| point_segment_dist2(p, poly[i], poly[(i + 1) % n]) <= tol * tol)
}

/// The side of `q` nearest `p` (the first of equals) and its squared distance.
fn nearest_side(q: &[[f64; 2]; 4], p: [f64; 2]) -> (usize, f64) {
    let mut best = (0, point_segment_dist2(p, q[0], q[1]));
    for i in 1..4 {
        let d = point_segment_dist2(p, q[i], q[(i + 1) % 4]);
        if d < best.1 {
            best = (i, d);
        }
    }
    best
}

fn near_sides(q: &[[f64; 2]; 4], p: [f64; 2], tol: f64) -> bool {
    (0..4).any(|i| point_segment_dist2(p, q[i], q[(i + 1) % 4]) <= tol * tol)
}

/// Stage entry point: fits quads to all components (in parallel when `parallel`), and with
/// `params.occluded_hole` to the white insides of borders (see [`fit_quads_with`]).
pub fn fit_quads(binary: &ImageBuf, comps: &[Component], params: &QuadParams, parallel: bool) -> Vec<Quad> {
    let holes = (params.occluded && params.occluded_hole)
        .then(|| segment::white_components(binary, 2, 1, hole_max_extent(binary)));
    fit_quads_with(binary, comps, holes.as_ref(), params, parallel)
}

/// The largest white component tried as a border's inside ([`QuadParams::occluded_hole`]): half the
/// image either way.
pub fn hole_max_extent(binary: &ImageBuf) -> usize {
    binary.width.max(binary.height) / 2
}

/// [`fit_quads`] with the white components of the binary image already found
/// ([`segment::segment_with_holes`], pieces down to two pixels, at most [`hole_max_extent`]); `None`:
/// no search from the white insides of borders.
pub fn fit_quads_with(
    binary: &ImageBuf,
    comps: &[Component],
    holes: Option<&WhiteComponents>,
    params: &QuadParams,
    parallel: bool,
) -> Vec<Quad> {
    use rayon::prelude::*;
    let fits: Vec<[Option<Quad>; 3]> = if parallel {
        comps.par_iter().map(|c| fit_quad(binary, c, params)).collect()
    } else {
        comps.iter().map(|c| fit_quad(binary, c, params)).collect()
    };
    let (mut own, mut inner) = (Vec::new(), Vec::new());
    for [a, b, c] in fits {
        own.extend(a);
        own.extend(b);
        inner.extend(c);
    }
    if let Some(holes) = holes.filter(|_| params.occluded && params.occluded_hole) {
        let groups = hole_groups(holes, &own, params);
        let from_holes: Vec<Option<Quad>> = if parallel {
            groups.par_iter().map(|g| fit_from_hole(binary, holes, g, params)).collect()
        } else {
            groups.iter().map(|g| fit_from_hole(binary, holes, g, params)).collect()
        };
        for q in from_holes.into_iter().flatten() {
            if !inner.iter().any(|o| same_tag(&q, o, 16.0)) {
                inner.push(q);
            }
        }
    }
    // A quad found from an inner edge that is the same tag as a quad of a component's own contour: that
    // one stands.
    inner.retain(|q| !own.iter().any(|o| same_tag(q, o, 16.0)));
    own.extend(inner);
    own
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
    fn the_column_extremes_give_the_sorted_hull() {
        // Pseudo-random integer point sets (contour-like and scattered): the linear path's hull is the
        // sort's, vertex for vertex.
        let mut state = 12345u64;
        let mut next = |m: u64| {
            state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (state >> 33) % m
        };
        for trial in 0..200 {
            let n = 3 + next(300) as usize;
            let span = 1 + next(if trial % 2 == 0 { 40 } else { 400 });
            let pts: Vec<[f64; 2]> = (0..n).map(|_| [(next(span) + 7) as f64, next(span) as f64]).collect();
            let fast = column_extremes(&pts);
            if (span as usize) <= n {
                assert!(fast.is_some(), "trial {trial}: span {span} over {n} points takes the linear path");
            }
            if let Some(fast) = fast {
                assert_eq!(monotone_chain(fast), monotone_chain(sorted(&pts)), "trial {trial}");
            }
        }
        // Non-integral points take the sort.
        assert!(column_extremes(&[[0.5, 0.0], [1.0, 1.0], [2.0, 0.0]]).is_none());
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
        let q = fit_quad(&b, &comps[0], &QuadParams::default())[0].clone().expect("quad");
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
        assert!(fit_quad(&disc, &comps[0], &QuadParams::default()).iter().all(Option::is_none));
    }
    #[test]
    fn hidden_corner_is_where_the_visible_sides_meet() {
        // A tilted square whose corner 2 is covered by a light disc (a notch in the black blob): the hull
        // quad misses that corner; the occluded fit finds it from the two sides' visible parts.
        let poly = [[20.0, 14.0], [84.0, 22.0], [76.0, 86.0], [12.0, 78.0]];
        let mut b = filled_polygon(100, 100, &poly);
        let (cx, cy, r) = (poly[2][0] + 3.0, poly[2][1] + 3.0, 12.0);
        for y in 0..100 {
            for x in 0..100 {
                if (x as f64 - cx).powi(2) + (y as f64 - cy).powi(2) < r * r {
                    b.set(x, y, WHITE);
                }
            }
        }
        let comps = segment(&b, &SegmentParams::default());
        assert_eq!(comps.len(), 1);
        let q = fit_quad(&b, &comps[0], &QuadParams::default())[0].clone().expect("quad");
        assert!(q.is_occluded(), "{q:?}");
        let k = (0..4)
            .min_by(|&i, &j| {
                let d = |c: [f64; 2]| (c[0] - poly[2][0]).hypot(c[1] - poly[2][1]);
                d(q.corners[i]).total_cmp(&d(q.corners[j]))
            })
            .unwrap();
        assert!(q.occluded[k], "the covered corner is flagged: {q:?}");
        assert_eq!(q.occluded.iter().filter(|&&o| o).count(), 1, "{q:?}");
        for p in poly.iter() {
            // Boundary pixel centres: within about a pixel of the true corners, the hidden one included.
            let d = q.corners.iter().map(|c| (c[0] - p[0]).hypot(c[1] - p[1])).fold(f64::MAX, f64::min);
            assert!(d < 1.5, "corner {p:?} not found: {:?}", q.corners);
        }
        // Without the occluded fit, the hull quad puts that corner well off.
        let plain = fit_quad(&b, &comps[0], &QuadParams { occluded: false, ..Default::default() })[0].clone();
        if let Some(p) = plain {
            let d = p.corners.iter().map(|c| (c[0] - poly[2][0]).hypot(c[1] - poly[2][1])).fold(f64::MAX, f64::min);
            assert!(d > 3.0, "the hull quad found it too ({d}): the test is too easy");
        }
    }

    #[test]
    fn a_border_cut_in_two_by_a_bright_band_is_found_near_its_prediction() {
        // A tilted course-tag border (two cells of eight, three black orientation cells) crossed by a
        // bright band 1.4 cells wide: its two halves are brackets, neither a quad, so the search finds no
        // quad of the tag. Near a prediction shifted by 0.3 of the tag's size, grown 8% and turned 3
        // degrees (a jerking camera), the edges of its sides give the tag, with the band's stretches of
        // the two sides it crosses hidden.
        let (w, h) = (120usize, 120usize);
        let (cx, cy, half, ang) = (60.0f64, 58.0f64, 24.0f64, 0.35f64);
        let (ca, sa) = (ang.cos(), ang.sin());
        // Tag coordinates (u, v) in [0, 8] cells -> image.
        let to_img = |u: f64, v: f64| {
            let (x, y) = ((u / 8.0 * 2.0 - 1.0) * half, (v / 8.0 * 2.0 - 1.0) * half);
            [cx + ca * x - sa * y, cy + sa * x + ca * y]
        };
        let truth = [to_img(0.0, 0.0), to_img(8.0, 0.0), to_img(8.0, 8.0), to_img(0.0, 8.0)];
        let mut b = ImageBuf::filled(w, h, 1, WHITE);
        for y in 0..h {
            for x in 0..w {
                let (dx, dy) = (x as f64 - cx, y as f64 - cy);
                let (u, v) = (((ca * dx + sa * dy) / half + 1.0) * 4.0, ((-sa * dx + ca * dy) / half + 1.0) * 4.0);
                let cell = |c0: f64, r0: f64| u >= c0 && u < c0 + 1.0 && v >= r0 && v < r0 + 1.0;
                let tag = (0.0..8.0).contains(&u) && (0.0..8.0).contains(&v);
                let inside = (2.0..6.0).contains(&u) && (2.0..6.0).contains(&v);
                let notch = cell(2.0, 2.0) || cell(5.0, 2.0) || cell(2.0, 5.0);
                let band = (3.3..4.7).contains(&u);
                if tag && (!inside || notch) && !band {
                    b.set(x, y, BLACK);
                }
            }
        }
        let comps = segment(&b, &SegmentParams::default());
        assert_eq!(comps.len(), 2, "the band cuts the border in two");
        for c in &comps {
            for q in fit_quad(&b, c, &QuadParams::default()).into_iter().flatten() {
                let off = truth.iter().map(|p| q.corners.iter().map(|c| dist(*c, *p)).fold(f64::MAX, f64::min));
                assert!(off.fold(0.0, f64::max) > 4.0, "a component's own quad is the tag: {q:?}");
            }
        }
        let size = 2.0 * half;
        let (t, g, r) = ([0.3 * size * 0.8, -0.3 * size * 0.6], 1.08, 0.05f64);
        let centre = [cx, cy];
        let pred = truth.map(|p| {
            let (x, y) = ((p[0] - centre[0]) * g, (p[1] - centre[1]) * g);
            [centre[0] + r.cos() * x - r.sin() * y + t[0], centre[1] + r.sin() * x + r.cos() * y + t[1]]
        });
        let q = fit_near(&b, &pred, &QuadParams::default()).expect("the tag near its prediction");
        for p in truth {
            // Boundary pixel centres: within about a pixel of the true corners.
            let d = q.corners.iter().map(|c| dist(*c, p)).fold(f64::MAX, f64::min);
            assert!(d < 1.5, "corner {p:?} not found: {:?}", q.corners);
        }
        // The band crosses the top and bottom sides over [3.3, 4.7] of 8 cells: those stretches are hidden,
        // to within a pixel or so (side i of the quad as found; its corner 0 is the truth's corner 0).
        assert!(dist(q.corners[0], truth[0]) < 1.5, "{q:?}");
        let band = |a: f64, b: f64| a < 3.6 / 8.0 && b > 4.4 / 8.0 && a > 2.9 / 8.0 && b < 5.1 / 8.0;
        for (i, hid) in q.hidden.iter().enumerate() {
            match (i, hid) {
                (0 | 2, Some([a, b])) => assert!(band(*a, *b), "side {i}: {q:?}"),
                (1 | 3, None) => {}
                _ => panic!("side {i}: {hid:?} ({q:?})"),
            }
        }
        // A prediction off by more than the search reaches, or of a tag that is not there, finds none.
        let far = pred.map(|p| [p[0] + 0.7 * size, p[1]]);
        assert!(fit_near(&b, &far, &QuadParams::default()).is_none());
        let empty = ImageBuf::filled(w, h, 1, WHITE);
        assert!(fit_near(&empty, &pred, &QuadParams::default()).is_none());
        // A diverging track's prediction, far larger than the image or off it, is not searched.
        let huge = pred.map(|p| [p[0] * 1e9, p[1] * 1e9]);
        assert!(fit_near(&b, &huge, &QuadParams::default()).is_none());
        let off = pred.map(|p| [p[0] + 500.0, p[1]]);
        assert!(fit_near(&b, &off, &QuadParams::default()).is_none());
    }

    #[test]
    fn clean_quads_are_not_occluded() {
        let poly = [[10.0, 8.0], [60.0, 14.0], [54.0, 62.0], [6.0, 56.0]];
        let b = filled_polygon(70, 70, &poly);
        let comps = segment(&b, &SegmentParams::default());
        let q = fit_quad(&b, &comps[0], &QuadParams::default())[0].clone().expect("quad");
        assert!(!q.is_occluded(), "{q:?}");
        let plain = fit_quad(&b, &comps[0], &QuadParams { occluded: false, ..Default::default() })[0].clone().unwrap();
        assert_eq!(q, plain);
    }

    #[test]
    fn border_merged_with_a_dark_cover_is_found_from_its_inner_edge() {
        // The binary image of a big tag: its border (with the three black orientation cells at corners
        // of the inner 4x4) flat inside, so only a 4 px line along its edges is black, outside and
        // inside; a dark cover over the top right corner, solid black, runs off the image, so the outer
        // line's component touches the image edge and is dropped. The inner line alone finds the border.
        let (w, h) = (140usize, 140usize);
        let cell = 12.0;
        let (x0, y0) = (22.0, 30.0);
        let outer = [[x0, y0], [x0 + 8.0 * cell, y0], [x0 + 8.0 * cell, y0 + 8.0 * cell], [x0, y0 + 8.0 * cell]];
        let in_cells = |x: f64, y: f64, c0: f64, c1: f64, r0: f64, r1: f64| {
            x >= x0 + c0 * cell && x < x0 + c1 * cell && y >= y0 + r0 * cell && y < y0 + r1 * cell
        };
        let border = |x: f64, y: f64| {
            let notch = in_cells(x, y, 2.0, 3.0, 2.0, 3.0)
                || in_cells(x, y, 5.0, 6.0, 2.0, 3.0)
                || in_cells(x, y, 2.0, 3.0, 5.0, 6.0);
            in_cells(x, y, 0.0, 8.0, 0.0, 8.0) && (!in_cells(x, y, 2.0, 6.0, 2.0, 6.0) || notch)
        };
        let mut b = ImageBuf::filled(w, h, 1, WHITE);
        for y in 0..h {
            for x in 0..w {
                let (fx, fy) = (x as f64, y as f64);
                let near_edge = border(fx, fy)
                    && (-4..=4).any(|dy: i32| (-4..=4).any(|dx: i32| !border(fx + dx as f64, fy + dy as f64)));
                let cover =
                    (fx - (x0 + 8.0 * cell)).hypot(fy - y0) <= 1.2 * cell || (fx >= x0 + 7.0 * cell && fy <= y0);
                if near_edge || cover {
                    b.set(x, y, BLACK);
                }
            }
        }
        let comps = segment(&b, &SegmentParams::default());
        assert!(comps.iter().all(|c| c.x1 - c.x0 < 70), "the outer line's component is dropped: {comps:?}");
        let params = QuadParams::default();
        let quads = fit_quads(&b, &comps, &params, false);
        let q = quads.iter().find(|q| q.is_occluded()).expect("an occluded quad");
        // Corners at the outer line's boundary pixels (the quad stage's convention: about half a pixel in).
        for p in outer {
            let d = q.corners.iter().map(|c| dist(*c, p)).fold(f64::INFINITY, f64::min);
            assert!(d < 1.5, "corner {p:?} not found: {:?}", q.corners);
        }
        assert_eq!(q.occluded.iter().filter(|&&o| o).count(), 1, "{q:?}");
        // Switched off, nothing finds it (the search from the white inside finds it too).
        let off = fit_quads(&b, &comps, &QuadParams { occluded_inner: false, occluded_hole: false, ..params }, false);
        assert!(off.iter().all(|q| q.corners.iter().all(|c| dist(*c, outer[0]) > 5.0)), "{off:?}");
        let hole = fit_quads(&b, &comps, &QuadParams { occluded_inner: false, ..params }, false);
        assert!(hole.iter().any(|q| q.corners.iter().all(|c| outer.iter().any(|p| dist(*c, *p) < 1.5))), "{hole:?}");
    }

    #[test]
    fn small_solid_border_merged_with_a_dark_cover_is_found_from_its_white_inside() {
        // A small tag (8 cells of 4 px, tilted) whose border is solid black in the binary image (no line of
        // its own along its inner edge), ID 0: its white inside is cut by the black ID and orientation cells
        // into three pieces that touch only at corners. A dark cover over one corner runs off the image, so
        // the border's component touches the image edge and is dropped: only the white inside finds it.
        let (w, h) = (80usize, 80usize);
        let (cx, cy, cell, ang) = (38.0, 42.0, 4.0, 0.3f64);
        let (c, s) = (ang.cos(), ang.sin());
        // Tag coordinates (cells, 0..8) of an image point.
        let to_tag = |x: f64, y: f64| {
            let (dx, dy) = (x - cx, y - cy);
            ((c * dx + s * dy) / cell + 4.0, (-s * dx + c * dy) / cell + 4.0)
        };
        let of_tag = |u: f64, v: f64| {
            let (a, b) = ((u - 4.0) * cell, (v - 4.0) * cell);
            [cx + c * a - s * b, cy + s * a + c * b]
        };
        let pattern = crate::tag::pattern(0).unwrap();
        let outer = [of_tag(0.0, 0.0), of_tag(8.0, 0.0), of_tag(8.0, 8.0), of_tag(0.0, 8.0)];
        let mut b = ImageBuf::filled(w, h, 1, WHITE);
        for y in 0..h {
            for x in 0..w {
                let (u, v) = to_tag(x as f64, y as f64);
                let in_tag = (0.0..8.0).contains(&u) && (0.0..8.0).contains(&v);
                let black_cell = in_tag && !pattern[v as usize][u as usize];
                // The cover: a disc on corner 1 (TR), and a band from it to the image's top edge.
                let p1 = outer[1];
                let cover = (x as f64 - p1[0]).hypot(y as f64 - p1[1]) <= 1.2 * cell
                    || ((x as f64 - p1[0]).abs() <= 3.0 && (y as f64) <= p1[1]);
                if black_cell || cover {
                    b.set(x, y, BLACK);
                }
            }
        }
        let comps = segment(&b, &SegmentParams::default());
        let params = QuadParams::default();
        let found = |q: &Quad| q.corners.iter().all(|c| outer.iter().any(|p| dist(*c, *p) < 1.5));
        let quads = fit_quads(&b, &comps, &params, false);
        let q = quads.iter().find(|q| found(q)).unwrap_or_else(|| panic!("{quads:?}"));
        assert!(q.is_occluded(), "{q:?}");
        // The covered corner is flagged, the others not.
        let k = (0..4).min_by(|&i, &j| dist(q.corners[i], outer[1]).total_cmp(&dist(q.corners[j], outer[1]))).unwrap();
        assert!(q.occluded[k], "{q:?}");
        assert_eq!(q.occluded.iter().filter(|&&o| o).count(), 1, "{q:?}");
        let off = fit_quads(&b, &comps, &QuadParams { occluded_hole: false, ..params }, false);
        assert!(!off.iter().any(found), "{off:?}");
    }
}
