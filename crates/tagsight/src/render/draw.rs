//! 3-D overlays from a projection matrix: the cube standing on the tag, the tag's axes, and 2-D
//! outlines. Geometry behind the camera is clipped at a near plane in homogeneous coordinates.

use super::raster::{fill_half_planes, segment, HalfPlanes};
use super::{prepare_projection, scale_color, Canvas, Ink};
use crate::error::{invalid, Result};
use nalgebra::{Matrix3x4, Vector3, Vector4};

/// How [`draw_cube`] draws.
#[derive(Clone, Debug, PartialEq)]
pub struct CubeStyle {
    /// Base colour (BGR) of the faces; each visible face is shaded by the cosine between its normal and
    /// the direction to the camera: `ambient + (1 - ambient) * cos`.
    pub face_color: [u8; 3],
    /// Colour (BGR) of the edges.
    pub edge_color: [u8; 3],
    /// Edge width in pixels.
    pub edge_width: f64,
    /// Fill the visible faces.
    pub faces: bool,
    /// Draw the edges of the visible faces.
    pub edges: bool,
    /// Opacity of the faces, in [0, 1].
    pub face_alpha: f64,
    /// Share of the light that does not depend on the face's angle, in [0, 1].
    pub ambient: f64,
}

impl Default for CubeStyle {
    fn default() -> Self {
        Self {
            face_color: [60, 180, 255],
            edge_color: [40, 40, 40],
            edge_width: 2.0,
            faces: true,
            edges: true,
            face_alpha: 1.0,
            ambient: 0.35,
        }
    }
}

/// Axis lengths and colours for [`draw_axes`]: x red, y green, z blue by default.
#[derive(Clone, Debug, PartialEq)]
pub struct AxesStyle {
    /// Axis length, in tag sides.
    pub length: f64,
    /// Line width, pixels.
    pub width: f64,
    /// BGR colours of the x, y and z axes.
    pub colors: [[u8; 3]; 3],
}

impl Default for AxesStyle {
    fn default() -> Self {
        Self { length: 1.0, width: 3.0, colors: [[0, 0, 255], [0, 255, 0], [255, 0, 0]] }
    }
}

/// Near-plane test and projection in homogeneous image coordinates.
struct Projector {
    p: Matrix3x4<f64>,
    eps: f64,
}

impl Projector {
    fn hom(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.p * Vector4::new(x[0], x[1], x[2], 1.0)
    }

    /// Clips a convex polygon (homogeneous image points, each with the label of the edge starting at
    /// it) to w >= eps; edges created on the near plane get label `near`.
    fn clip_polygon(&self, pts: &[(Vector3<f64>, u8)], near: u8) -> Vec<(Vector3<f64>, u8)> {
        let mut out = Vec::with_capacity(pts.len() + 2);
        let n = pts.len();
        for i in 0..n {
            let (a, la) = pts[i];
            let (b, _) = pts[(i + 1) % n];
            let (ina, inb) = (a[2] >= self.eps, b[2] >= self.eps);
            let cut = || a + (b - a) * ((self.eps - a[2]) / (b[2] - a[2]));
            match (ina, inb) {
                (true, true) => out.push((a, la)),
                (true, false) => {
                    out.push((a, la));
                    out.push((cut(), near));
                }
                (false, true) => out.push((cut(), la)),
                (false, false) => {}
            }
        }
        out
    }

    fn clip_segment(&self, a: Vector3<f64>, b: Vector3<f64>) -> Option<([f64; 2], [f64; 2])> {
        let (ina, inb) = (a[2] >= self.eps, b[2] >= self.eps);
        let cut = || a + (b - a) * ((self.eps - a[2]) / (b[2] - a[2]));
        let (a, b) = match (ina, inb) {
            (true, true) => (a, b),
            (true, false) => (a, cut()),
            (false, true) => (cut(), b),
            (false, false) => return None,
        };
        Some(([a[0] / a[2], a[1] / a[2]], [b[0] / b[2], b[1] / b[2]]))
    }
}

fn projector(p: &Matrix3x4<f64>, world: &[Vector3<f64>]) -> Result<(Projector, Vector3<f64>)> {
    let (pn, cam) = prepare_projection(p)?;
    // Near plane: a small fraction of the largest depth in the scene (w is proportional to depth).
    let proj = Projector { p: pn, eps: 0.0 };
    let wmax = world.iter().map(|x| proj.hom(x)[2]).fold(0.0f64, f64::max);
    Ok((Projector { p: pn, eps: (wmax * 1e-3).max(1e-12) }, cam))
}

// Cube: vertices 0..4 the bottom face (z = 0) TL, TR, BR, BL; 4..8 the top face (z = -side).
const FACES: [([usize; 4], [f64; 3]); 6] = [
    ([0, 1, 2, 3], [0.0, 0.0, 1.0]),
    ([4, 7, 6, 5], [0.0, 0.0, -1.0]),
    ([0, 4, 5, 1], [0.0, -1.0, 0.0]),
    ([1, 5, 6, 2], [1.0, 0.0, 0.0]),
    ([2, 6, 7, 3], [0.0, 1.0, 0.0]),
    ([3, 7, 4, 0], [-1.0, 0.0, 0.0]),
];

fn edge_key(a: usize, b: usize) -> (usize, usize) {
    (a.min(b), a.max(b))
}

/// Draws the cube of side `side` standing on the tag — bottom face the tag square scaled to `side`
/// (z = 0), top face at z = -side — from the projection matrix `p` = K[R|t] of the handout's world
/// frame. Back faces are culled (the camera centre is recovered from `p`), the visible faces are
/// filled far to near with flat shading and antialiased edges (edges shared by two visible faces are
/// widened by half a pixel so no background shows through), then the edges of the visible faces are
/// drawn on top. Parts behind the camera are clipped.
pub fn draw_cube(canvas: &mut Canvas, p: &Matrix3x4<f64>, side: f64, style: &CubeStyle) -> Result<()> {
    if !(side.is_finite() && side != 0.0) {
        return invalid(format!("cube side must be finite and non-zero, got {side}"));
    }
    if !(0.0..=1.0).contains(&style.face_alpha) || !(0.0..=1.0).contains(&style.ambient) {
        return invalid("face_alpha and ambient must be in [0, 1]");
    }
    if style.edges && !(style.edge_width > 0.0 && style.edge_width <= 1000.0) {
        return invalid(format!("edge width must be in (0, 1000] pixels, got {}", style.edge_width));
    }
    let s = side.abs();
    let verts: Vec<Vector3<f64>> = [(0.0, 0.0), (s, 0.0), (s, s), (0.0, s)]
        .iter()
        .map(|&(x, y)| Vector3::new(x, y, 0.0))
        .chain([(0.0, 0.0), (s, 0.0), (s, s), (0.0, s)].iter().map(|&(x, y)| Vector3::new(x, y, -s)))
        .collect();
    let (proj, cam) = projector(p, &verts)?;
    let hom: Vec<Vector3<f64>> = verts.iter().map(|v| proj.hom(v)).collect();

    // Visible faces with their shade and depth.
    let mut visible: Vec<(usize, f64, f64)> = Vec::new();
    for (fi, (idx, n)) in FACES.iter().enumerate() {
        let n = Vector3::new(n[0], n[1], n[2]);
        let centre = idx.iter().fold(Vector3::zeros(), |a, &i| a + verts[i]) / 4.0;
        let to_cam = cam - centre;
        if n.dot(&(cam - verts[idx[0]])) <= 0.0 {
            continue;
        }
        let cos = (n.dot(&to_cam) / to_cam.norm()).clamp(0.0, 1.0);
        let shade = style.ambient + (1.0 - style.ambient) * cos;
        let depth = proj.hom(&centre)[2];
        visible.push((fi, shade, depth));
    }
    visible.sort_by(|a, b| b.2.partial_cmp(&a.2).unwrap_or(std::cmp::Ordering::Equal));
    let mut shared = std::collections::HashMap::new();
    for &(fi, _, _) in &visible {
        let idx = FACES[fi].0;
        for k in 0..4 {
            *shared.entry(edge_key(idx[k], idx[(k + 1) % 4])).or_insert(0) += 1;
        }
    }

    if style.faces && style.face_alpha > 0.0 {
        for &(fi, shade, _) in &visible {
            let idx = FACES[fi].0;
            // Label 1 = edge shared with another visible face (widened), 0 = silhouette / near plane.
            let poly: Vec<(Vector3<f64>, u8)> =
                (0..4).map(|k| (hom[idx[k]], (shared[&edge_key(idx[k], idx[(k + 1) % 4])] > 1) as u8)).collect();
            let clipped = proj.clip_polygon(&poly, 0);
            if clipped.len() < 3 {
                continue;
            }
            let pts: Vec<[f64; 2]> = clipped.iter().map(|(h, _)| [h[0] / h[2], h[1] / h[2]]).collect();
            let offs: Vec<f64> = clipped.iter().map(|&(_, l)| if l == 1 { 1.0 } else { 0.5 }).collect();
            if let Some(hp) = HalfPlanes::new(&pts, &offs) {
                let ink = Ink::new(scale_color(style.face_color, shade), canvas.channels);
                fill_half_planes(canvas, &hp, ink, style.face_alpha as f32);
            }
        }
    }
    if style.edges {
        let ink = Ink::new(style.edge_color, canvas.channels);
        let mut keys: Vec<_> = shared.keys().copied().collect();
        keys.sort();
        for (a, b) in keys {
            if let Some((pa, pb)) = proj.clip_segment(hom[a], hom[b]) {
                segment(canvas, pa, pb, style.edge_width, ink, 1.0);
            }
        }
    }
    Ok(())
}

/// Draws the tag's axes from the origin (its top-left corner): x toward TR in `colors[0]`, y toward BL
/// in `colors[1]`, z (into the tag, away from the camera) in `colors[2]`, each `length` long, far
/// axis first. Parts behind the camera are clipped.
pub fn draw_axes(canvas: &mut Canvas, p: &Matrix3x4<f64>, style: &AxesStyle) -> Result<()> {
    if !(style.length.is_finite() && style.length != 0.0) {
        return invalid(format!("axis length must be finite and non-zero, got {}", style.length));
    }
    if !(style.width > 0.0 && style.width <= 1000.0) {
        return invalid(format!("axis width must be in (0, 1000] pixels, got {}", style.width));
    }
    let l = style.length;
    let pts = [Vector3::zeros(), Vector3::new(l, 0.0, 0.0), Vector3::new(0.0, l, 0.0), Vector3::new(0.0, 0.0, l)];
    let (proj, _) = projector(p, &pts)?;
    let o = proj.hom(&pts[0]);
    let mut order: Vec<usize> = vec![0, 1, 2];
    let depth: Vec<f64> = (1..4).map(|i| proj.hom(&pts[i])[2]).collect();
    order.sort_by(|&a, &b| depth[b].partial_cmp(&depth[a]).unwrap_or(std::cmp::Ordering::Equal));
    for i in order {
        if let Some((a, b)) = proj.clip_segment(o, proj.hom(&pts[i + 1])) {
            segment(canvas, a, b, style.width, Ink::new(style.colors[i], canvas.channels), 1.0);
        }
    }
    Ok(())
}

/// Draws the polyline through `pts` (closed back to the first point when `closed`), `width` pixels
/// wide, antialiased. Non-finite points break the line there.
pub fn draw_polyline(
    canvas: &mut Canvas,
    pts: &[[f64; 2]],
    closed: bool,
    color: [u8; 3],
    width: f64,
    alpha: f64,
) -> Result<()> {
    if !(width > 0.0 && width <= 1000.0) {
        return invalid(format!("line width must be in (0, 1000] pixels, got {width}"));
    }
    if !(0.0..=1.0).contains(&alpha) {
        return invalid(format!("alpha must be in [0, 1], got {alpha}"));
    }
    let ink = Ink::new(color, canvas.channels);
    let n = pts.len();
    let segs = if closed && n > 2 { n } else { n.saturating_sub(1) };
    for i in 0..segs {
        segment(canvas, pts[i], pts[(i + 1) % n], width, ink, alpha as f32);
    }
    if n == 1 {
        segment(canvas, pts[0], pts[0], width, ink, alpha as f32);
    }
    Ok(())
}

/// Outlines a quad (e.g. a detection's corners TL, TR, BR, BL), closed, antialiased.
pub fn draw_quad(canvas: &mut Canvas, corners: &[[f64; 2]; 4], color: [u8; 3], width: f64, alpha: f64) -> Result<()> {
    draw_polyline(canvas, corners, true, color, width, alpha)
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Matrix3, Rotation3};

    fn proj(f: f64, cx: f64, cy: f64, r: Matrix3<f64>, t: Vector3<f64>) -> Matrix3x4<f64> {
        let k = Matrix3::new(f, 0.0, cx, 0.0, f, cy, 0.0, 0.0, 1.0);
        let mut rt = Matrix3x4::zeros();
        rt.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        rt.set_column(3, &t);
        k * rt
    }

    #[test]
    fn fronto_parallel_cube_shows_only_its_top() {
        // Camera looking straight at the tag from -z... the top face (z = -1) is nearest and faces the
        // camera; the sides are seen edge-on or not at all from the axis through the tag centre.
        let (w, h) = (200, 200);
        let p = proj(400.0, 100.0, 100.0, Matrix3::identity(), Vector3::new(-0.5, -0.5, 10.0));
        let mut d = vec![0u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        let st = CubeStyle { edges: false, ambient: 0.0, face_color: [100, 200, 250], ..Default::default() };
        draw_cube(&mut c, &p, 1.0, &st).unwrap();
        // Top face at depth 9: side 400/9 = 44.4 px; full shade straight on (cos ≈ 1).
        let px = &d[(100 * w + 100) * 3..(100 * w + 100) * 3 + 3];
        assert!(px[2] >= 248 && px[2] <= 250, "{px:?}");
        let area: f64 = d.chunks(3).map(|p| p[2] as f64 / 250.0).sum();
        let want = (400.0f64 / 9.0).powi(2);
        assert!((area - want).abs() / want < 0.03, "{area} vs {want}");
    }

    #[test]
    fn tilted_cube_shows_three_faces_with_different_shades() {
        let (w, h) = (320, 240);
        let r = *Rotation3::from_euler_angles(0.5, -0.4, 0.3).matrix();
        let p = proj(300.0, 160.0, 120.0, r, Vector3::new(-0.5, -0.2, 6.0));
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let st = CubeStyle { edges: false, face_color: [255, 255, 255], ambient: 0.1, ..Default::default() };
        draw_cube(&mut c, &p, 1.0, &st).unwrap();
        let mut levels: Vec<u8> = d.iter().copied().filter(|&v| v > 0).collect();
        levels.sort();
        levels.dedup();
        // Several distinct flat shades fill big areas.
        let mut counts = std::collections::HashMap::new();
        for &v in &d {
            *counts.entry(v).or_insert(0usize) += 1;
        }
        let big: Vec<_> = counts.iter().filter(|(&v, &n)| v > 0 && n > 300).collect();
        assert!(big.len() >= 2, "{big:?}");
        // No background seam inside: interior pixels between faces are never darker than the darkest shade - 2.
        let darkest = big.iter().map(|(&v, _)| v).min().unwrap();
        let mut bad = 0;
        for y in 1..h - 1 {
            for x in 1..w - 1 {
                let nb = [d[y * w + x - 1], d[y * w + x + 1], d[(y - 1) * w + x], d[(y + 1) * w + x]];
                if nb.iter().all(|&v| v >= darkest) && d[y * w + x] + 2 < darkest {
                    bad += 1;
                }
            }
        }
        assert_eq!(bad, 0);
    }

    #[test]
    fn behind_camera_and_degenerate_never_panic() {
        let (w, h) = (100, 80);
        let mut d = vec![0u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        let st = CubeStyle::default();
        // Camera inside the cube, cube straddling the camera plane, behind the camera, far away.
        for t in [
            Vector3::new(-0.5, -0.5, 0.5),
            Vector3::new(-0.5, -0.5, 0.2),
            Vector3::new(-0.5, -0.5, -5.0),
            Vector3::new(1e9, 0.0, 1.0),
            Vector3::new(0.0, 0.0, 1e-9),
        ] {
            let p = proj(100.0, 50.0, 40.0, Matrix3::identity(), t);
            draw_cube(&mut c, &p, 1.0, &st).unwrap();
            draw_axes(&mut c, &p, &AxesStyle::default()).unwrap();
        }
        assert!(draw_cube(&mut c, &Matrix3x4::zeros(), 1.0, &st).is_err());
        let p = proj(100.0, 50.0, 40.0, Matrix3::identity(), Vector3::new(0.0, 0.0, 5.0));
        assert!(draw_cube(&mut c, &p, f64::NAN, &st).is_err());
        assert!(draw_cube(&mut c, &p, 1.0, &CubeStyle { edge_width: -1.0, ..st.clone() }).is_err());
        let mut bad = p;
        bad[(0, 0)] = f64::INFINITY;
        assert!(draw_axes(&mut c, &bad, &AxesStyle::default()).is_err());
        draw_polyline(&mut c, &[[1.0, 1.0], [f64::NAN, 3.0], [1e30, -1e30]], true, [1, 2, 3], 2.0, 1.0).unwrap();
        draw_polyline(&mut c, &[], true, [1, 2, 3], 2.0, 1.0).unwrap();
    }

    #[test]
    fn axes_point_the_right_way() {
        let (w, h) = (200, 200);
        let p = proj(400.0, 100.0, 100.0, Matrix3::identity(), Vector3::new(0.0, 0.0, 10.0));
        let mut d = vec![0u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        draw_axes(&mut c, &p, &AxesStyle { length: 1.0, ..Default::default() }).unwrap();
        // x axis: red to the right of the origin (100,100) → (140,100); y axis green downwards.
        let at = |x: usize, y: usize| d[(y * w + x) * 3..(y * w + x) * 3 + 3].to_vec();
        assert_eq!(at(130, 100), vec![0, 0, 255]);
        assert_eq!(at(100, 130), vec![0, 255, 0]);
        assert_eq!(at(70, 100), vec![0, 0, 0]);
    }
}
