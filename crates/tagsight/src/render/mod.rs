//! Drawing on 8-bit images, in place: tags and templates warped through a homography, the cube, axes
//! and outlines, and the blur filters the synthetic-scene generator needs.
//!
//! Everything draws on a [`Canvas`]: a mutable, possibly strided, 8-bit image with 1 (gray), 3 (BGR) or
//! 4 (BGRA; alpha left untouched) channels. Pixel (x, y) has its centre at the point (x, y) and covers
//! the square [x - 0.5, x + 0.5] x [y - 0.5, y + 0.5] (OpenCV's convention). Colours are BGR triples;
//! on a gray canvas they become their BT.601 luma.
//!
//! Geometry comes in as plain matrices, so this module depends on no other geometry module:
//! * a homography `H` (3x3) maps the tag square [0,1]² (u to the right along TL→TR, v down along TL→BL)
//!   to the image: `(x, y, w)ᵀ = H (u, v, 1)ᵀ`;
//! * a projection matrix `P = K[R|t]` (3x4) maps the handout's world frame (x toward TR, y toward BL, z
//!   into the tag) to the image. Its overall sign does not matter.
//!
//! Antialiasing: tag patterns are supersampled (k x k samples per pixel, exact cell lookup per sample)
//! with an exact shortcut for pixels that lie inside one cell; everything else (template edges,
//! polygons, lines) uses pixel coverage from the signed distance to the edges. Work is confined to the
//! bounding box of what is drawn, clipped to the image, and split over rows with rayon when large.
//! Geometry behind the camera is clipped at a near plane and geometry far outside the image is clipped
//! to a guard band, so no input hangs, overflows or panics.

// `!(a > b)` is used on purpose throughout: unlike `a <= b` it is true when either side is NaN, so
// non-finite geometry falls into the "nothing to draw" branch.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

mod draw;
mod filter;
mod raster;
mod warp;

pub use draw::{draw_axes, draw_cube, draw_polyline, draw_quad, AxesStyle, CubeStyle};
pub use filter::{add_noise, gaussian_blur, motion_blur, resize_area};
pub use raster::{draw_segment, fill_convex_polygon};
pub use warp::{overlay, render_pattern, PatternStyle};

use crate::error::{degenerate, invalid, Result};
use nalgebra::{Matrix3, Matrix3x4};
use rayon::prelude::*;

/// A mutable 8-bit image: pixel (x, y) channel c at `data[y * stride + x * channels + c]`.
#[derive(Debug)]
pub struct Canvas<'a> {
    /// The pixel bytes, drawn on in place.
    pub data: &'a mut [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes from one row to the next.
    pub stride: usize,
    /// Interleaved channels per pixel (1, 3 or 4).
    pub channels: usize,
}

impl<'a> Canvas<'a> {
    /// Checks the layout: 1, 3 or 4 channels, `stride >= width * channels`, and `data` long enough for
    /// `height` rows (the last one may be short of the stride).
    pub fn new(data: &'a mut [u8], width: usize, height: usize, stride: usize, channels: usize) -> Result<Self> {
        if !matches!(channels, 1 | 3 | 4) {
            return invalid(format!("can draw on images with 1, 3 or 4 channels, not {channels}"));
        }
        if stride < width * channels {
            return invalid(format!("row stride {stride} is shorter than width*channels = {}", width * channels));
        }
        let need = if height == 0 { 0 } else { (height - 1) * stride + width * channels };
        if data.len() < need {
            return invalid(format!("image buffer holds {} bytes, {need} needed", data.len()));
        }
        if width > (1 << 24) || height > (1 << 24) {
            return invalid(format!("image of {width}x{height} pixels is too large to draw on"));
        }
        Ok(Self { data, width, height, stride, channels })
    }

    /// A contiguous canvas (stride = width * channels).
    pub fn contiguous(data: &'a mut [u8], width: usize, height: usize, channels: usize) -> Result<Self> {
        Self::new(data, width, height, width * channels, channels)
    }

    /// Runs `f(y, row)` for rows `y0..y1` (clipped to the image), each `row` holding `width * channels`
    /// bytes, in parallel when `y1 - y0` rows of `cols` pixels are enough work to pay for it.
    pub(crate) fn for_rows<F>(&mut self, y0: usize, y1: usize, cols: usize, f: F)
    where
        F: Fn(usize, &mut [u8]) + Sync + Send,
    {
        let y1 = y1.min(self.height);
        if y0 >= y1 {
            return;
        }
        let stride = self.stride;
        let row_len = self.width * self.channels;
        let end = (y1 * stride).min(self.data.len());
        let slab = &mut self.data[y0 * stride..end];
        let work = (y1 - y0) * cols.max(1);
        if work < 24_000 || rayon::current_num_threads() < 2 {
            for (i, row) in slab.chunks_mut(stride).enumerate() {
                f(y0 + i, &mut row[..row_len]);
            }
        } else {
            let min_len = (4096 / cols.max(1)).max(1);
            slab.par_chunks_mut(stride).with_min_len(min_len).enumerate().for_each(|(i, row)| {
                f(y0 + i, &mut row[..row_len]);
            });
        }
    }
}

/// A colour converted to a canvas's channels (BGR, luma for gray), as floats 0..255.
#[derive(Clone, Copy, Debug)]
pub(crate) struct Ink {
    pub v: [f32; 3],
    pub n: usize,
}

impl Ink {
    pub fn new(bgr: [u8; 3], channels: usize) -> Self {
        if channels == 1 {
            let l = 0.114 * bgr[0] as f32 + 0.587 * bgr[1] as f32 + 0.299 * bgr[2] as f32;
            Ink { v: [l, l, l], n: 1 }
        } else {
            Ink { v: [bgr[0] as f32, bgr[1] as f32, bgr[2] as f32], n: 3 }
        }
    }

    /// Blends this colour over pixel `px` (its first `n` channels) with opacity `a` in [0, 1].
    #[inline(always)]
    pub fn blend(&self, px: &mut [u8], a: f32) {
        if a >= 1.0 {
            for (p, v) in px.iter_mut().zip(&self.v[..self.n]) {
                *p = (v + 0.5) as u8;
            }
        } else {
            for (p, v) in px.iter_mut().zip(&self.v[..self.n]) {
                let d = *p as f32;
                *p = (d + (v - d) * a + 0.5) as u8;
            }
        }
    }
}

/// The colour at `a` of the way from black to `bgr` (for shading), clamped.
pub(crate) fn scale_color(bgr: [u8; 3], s: f64) -> [u8; 3] {
    let f = |c: u8| (c as f64 * s).round().clamp(0.0, 255.0) as u8;
    [f(bgr[0]), f(bgr[1]), f(bgr[2])]
}

pub(crate) fn check_finite(m: &[f64], what: &str) -> Result<()> {
    if m.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        degenerate(format!("{what} has non-finite entries"))
    }
}

/// Validates a homography and returns it with its sign fixed so that the tag centre maps with w > 0,
/// together with its inverse.
pub(crate) fn prepare_homography(h: &Matrix3<f64>) -> Result<(Matrix3<f64>, Matrix3<f64>)> {
    check_finite(h.as_slice(), "homography")?;
    let scale = h.amax();
    if scale == 0.0 {
        return degenerate("homography is all zeros");
    }
    let hn = h / scale;
    if !invertible(&hn) {
        return degenerate("homography is singular (not invertible)");
    }
    let wc = hn[(2, 0)] * 0.5 + hn[(2, 1)] * 0.5 + hn[(2, 2)];
    let hn = if wc < 0.0 { -hn } else { hn };
    let inv = hn.try_inverse().ok_or_else(|| crate::Error::Degenerate("homography is not invertible".into()))?;
    Ok((hn, inv))
}

/// Validates a projection matrix; returns it with its sign fixed so points in front of the camera
/// have w > 0, and the camera centre in world coordinates.
pub(crate) fn prepare_projection(p: &Matrix3x4<f64>) -> Result<(Matrix3x4<f64>, nalgebra::Vector3<f64>)> {
    check_finite(p.as_slice(), "projection matrix")?;
    let scale = p.amax();
    if scale == 0.0 {
        return degenerate("projection matrix is all zeros");
    }
    let mut pn = p / scale;
    let m: Matrix3<f64> = pn.fixed_view::<3, 3>(0, 0).into_owned();
    let det = m.determinant();
    if !invertible(&m) {
        return degenerate("projection matrix has a singular left 3x3 block (not of the form K[R|t])");
    }
    if det < 0.0 {
        pn = -pn;
    }
    let m: Matrix3<f64> = pn.fixed_view::<3, 3>(0, 0).into_owned();
    let p4 = pn.column(3).into_owned();
    let c = -(m.try_inverse().ok_or_else(|| crate::Error::Degenerate("projection matrix is singular".into()))? * p4);
    Ok((pn, c))
}

/// A non-zero determinant and a finite inverse. Entries of a homography mix units (a far translation
/// next to unit rotation terms), so no scale-free threshold on the determinant works; a nearly singular
/// matrix just draws a sliver, which is harmless.
fn invertible(m: &Matrix3<f64>) -> bool {
    let det = m.determinant();
    if !(det != 0.0 && det.is_finite()) {
        return false;
    }
    match m.try_inverse() {
        Some(inv) => inv.iter().all(|v| v.is_finite()),
        None => false,
    }
}

#[inline]
pub(crate) fn hmul(h: &Matrix3<f64>, u: f64, v: f64) -> [f64; 3] {
    [
        h[(0, 0)] * u + h[(0, 1)] * v + h[(0, 2)],
        h[(1, 0)] * u + h[(1, 1)] * v + h[(1, 2)],
        h[(2, 0)] * u + h[(2, 1)] * v + h[(2, 2)],
    ]
}

/// Pixel rows/columns overlapped by the real interval [lo, hi], clipped to 0..n (half-open).
#[inline]
pub(crate) fn span(lo: f64, hi: f64, n: usize) -> (usize, usize) {
    if !(hi >= -0.5) || !(lo <= n as f64 - 0.5) || n == 0 {
        return (0, 0);
    }
    let a = (lo + 0.5).floor().max(0.0) as usize;
    let b = ((hi + 0.5).floor() + 1.0).min(n as f64) as usize;
    (a.min(n), b.max(a.min(n)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn canvas_validates_layout() {
        let mut d = vec![0u8; 10];
        assert!(Canvas::new(&mut d, 4, 3, 4, 1).is_err());
        assert!(Canvas::new(&mut d, 2, 2, 5, 2).is_err());
        assert!(Canvas::new(&mut d, 3, 1, 9, 3).is_ok());
        assert!(Canvas::new(&mut d, 3, 1, 8, 3).is_err());
    }

    #[test]
    fn homography_sign_and_singularity() {
        let h = -Matrix3::new(10.0, 0.0, 5.0, 0.0, 10.0, 5.0, 0.0, 0.0, 1.0);
        let (hn, inv) = prepare_homography(&h).unwrap();
        assert!(hn[(2, 2)] > 0.0);
        assert!(((hn * inv) - Matrix3::identity()).amax() < 1e-12);
        assert!(prepare_homography(&Matrix3::zeros()).is_err());
        assert!(prepare_homography(&Matrix3::new(1.0, 2.0, 3.0, 2.0, 4.0, 6.0, 0.0, 0.0, 1.0)).is_err());
        let mut bad = Matrix3::identity();
        bad[(0, 1)] = f64::NAN;
        assert!(prepare_homography(&bad).is_err());
    }

    #[test]
    fn projection_centre() {
        // K = diag(100,100,1), R = I, t = (0,0,5): the camera sits at (0,0,-5) in the world.
        let p = Matrix3x4::new(100.0, 0.0, 0.0, 0.0, 0.0, 100.0, 0.0, 0.0, 0.0, 0.0, 1.0, 5.0);
        let (_, c) = prepare_projection(&(-p)).unwrap();
        assert!((c - nalgebra::Vector3::new(0.0, 0.0, -5.0)).norm() < 1e-12);
    }

    #[test]
    fn spans_clip() {
        assert_eq!(span(-3.0, 2.2, 10), (0, 3));
        assert_eq!(span(8.7, 20.0, 10), (9, 10));
        assert_eq!(span(11.0, 20.0, 10), (0, 0));
        assert_eq!(span(f64::NAN, 1.0, 10), (0, 0));
    }
}
