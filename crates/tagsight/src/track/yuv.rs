//! BGR ↔ I420 (planar YUV 4:2:0, ITU-R BT.601 limited range: Y 16..235, Cb/Cr 16..240) for whole video
//! frames: what H.264 streams carry and what the AR pipeline draws on. Fixed-point arithmetic (the
//! usual 8-bit coefficients), rows in parallel with rayon.
//!
//! * [`i420_to_bgr`]: chroma is upsampled by replication (each chroma sample covers its 2x2 block).
//! * [`bgr_to_i420`]: chroma is the mean of each 2x2 block (even width and height required).

use crate::error::{invalid, Result};
use crate::image::ImageView;
use rayon::prelude::*;

/// A borrowed plane: `height` rows of at least `width` bytes, `stride` apart.
#[derive(Clone, Copy, Debug)]
pub struct Plane<'a> {
    pub data: &'a [u8],
    pub width: usize,
    pub height: usize,
    pub stride: usize,
}

impl<'a> Plane<'a> {
    pub fn new(data: &'a [u8], width: usize, height: usize, stride: usize) -> Result<Self> {
        if stride < width {
            return invalid(format!("plane stride {stride} is shorter than its width {width}"));
        }
        let need = if height == 0 { 0 } else { (height - 1) * stride + width };
        if data.len() < need {
            return invalid(format!("plane holds {} bytes, {need} needed", data.len()));
        }
        Ok(Self { data, width, height, stride })
    }

    #[inline]
    fn row(&self, y: usize) -> &'a [u8] {
        &self.data[y * self.stride..y * self.stride + self.width]
    }
}

#[inline]
fn clip(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

/// Converts an I420 frame (Y: w x h, U and V: ceil(w/2) x ceil(h/2)) to a contiguous BGR buffer (h*w*3).
pub fn i420_to_bgr(y: &Plane, u: &Plane, v: &Plane) -> Result<Vec<u8>> {
    let (w, h) = (y.width, y.height);
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    if u.width < cw || u.height < ch || v.width < cw || v.height < ch {
        return invalid(format!(
            "chroma planes {}x{} / {}x{} are too small for a {w}x{h} frame (need {cw}x{ch})",
            u.width, u.height, v.width, v.height
        ));
    }
    let mut out = vec![0u8; w * h * 3];
    if w == 0 || h == 0 {
        return Ok(out);
    }
    out.par_chunks_mut(w * 3).enumerate().for_each(|(row, dst)| {
        let ys = y.row(row);
        let us = u.row(row / 2);
        let vs = v.row(row / 2);
        for x in 0..w {
            let c = 298 * (ys[x] as i32 - 16);
            let d = us[x / 2] as i32 - 128;
            let e = vs[x / 2] as i32 - 128;
            let px = &mut dst[3 * x..3 * x + 3];
            px[0] = clip((c + 516 * d + 128) >> 8);
            px[1] = clip((c - 100 * d - 208 * e + 128) >> 8);
            px[2] = clip((c + 409 * e + 128) >> 8);
        }
    });
    Ok(out)
}

/// Converts a BGR (or BGRA) view of even width and height to one contiguous I420 buffer: the Y plane
/// (w*h), then U and V (w/2 * h/2 each) — the layout of an (h*3/2, w) array.
pub fn bgr_to_i420(img: &ImageView) -> Result<Vec<u8>> {
    let (w, h, c) = (img.width, img.height, img.channels);
    if c < 3 {
        return invalid(format!("bgr_to_i420 needs a 3- or 4-channel image, got {c}"));
    }
    if w % 2 != 0 || h % 2 != 0 {
        return invalid(format!("I420 needs an even frame size, got {w}x{h}"));
    }
    let (cw, ch) = (w / 2, h / 2);
    let mut out = vec![0u8; w * h + 2 * cw * ch];
    if w == 0 || h == 0 {
        return Ok(out);
    }
    let (yp, uv) = out.split_at_mut(w * h);
    let (up, vp) = uv.split_at_mut(cw * ch);
    yp.par_chunks_mut(2 * w)
        .zip(up.par_chunks_mut(cw).zip(vp.par_chunks_mut(cw)))
        .enumerate()
        .for_each(|(pair, (ydst, (udst, vdst)))| {
            let r0 = img.row(2 * pair);
            let r1 = img.row(2 * pair + 1);
            let (y0, y1) = ydst.split_at_mut(w);
            for (row, ys) in [(r0, y0), (r1, y1)] {
                for x in 0..w {
                    let p = &row[c * x..c * x + 3];
                    let (b, g, r) = (p[0] as i32, p[1] as i32, p[2] as i32);
                    ys[x] = (((66 * r + 129 * g + 25 * b + 128) >> 8) + 16) as u8;
                }
            }
            for x in 0..cw {
                let (mut b, mut g, mut r) = (0i32, 0i32, 0i32);
                for row in [r0, r1] {
                    for k in 0..2 {
                        let p = &row[c * (2 * x + k)..c * (2 * x + k) + 3];
                        b += p[0] as i32;
                        g += p[1] as i32;
                        r += p[2] as i32;
                    }
                }
                // Block sums are 4x the mean: scale the coefficients' shift by 2 more bits.
                udst[x] = clip(((-38 * r - 74 * g + 112 * b + 512) >> 10) + 128);
                vdst[x] = clip(((112 * r - 94 * g - 18 * b + 512) >> 10) + 128);
            }
        });
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trip_is_close() {
        let (w, h) = (64usize, 48usize);
        let mut bgr = vec![0u8; w * h * 3];
        for y in 0..h {
            for x in 0..w {
                // Smooth colours (chroma subsampling loses only high-frequency colour).
                let i = 3 * (y * w + x);
                bgr[i] = (40 + 3 * x) as u8;
                bgr[i + 1] = (30 + 4 * y) as u8;
                bgr[i + 2] = (200 - 2 * x - y) as u8;
            }
        }
        let v = ImageView::new(&bgr, w, h, w * 3, 3).unwrap();
        let yuv = bgr_to_i420(&v).unwrap();
        assert_eq!(yuv.len(), w * h * 3 / 2);
        let yp = Plane::new(&yuv[..w * h], w, h, w).unwrap();
        let up = Plane::new(&yuv[w * h..w * h + w * h / 4], w / 2, h / 2, w / 2).unwrap();
        let vp = Plane::new(&yuv[w * h + w * h / 4..], w / 2, h / 2, w / 2).unwrap();
        let back = i420_to_bgr(&yp, &up, &vp).unwrap();
        let max = bgr.iter().zip(&back).map(|(a, b)| (*a as i32 - *b as i32).abs()).max().unwrap();
        assert!(max <= 8, "max round-trip difference {max}");
    }

    #[test]
    fn known_colours() {
        // BT.601 limited range: white (235,128,128), black (16,128,128), pure red (81.5,90,240).
        let px = [255u8, 255, 255, 0, 0, 0, 0, 0, 255, 0, 0, 255];
        let v = ImageView::new(&px, 2, 2, 6, 3).unwrap();
        let yuv = bgr_to_i420(&v).unwrap();
        assert_eq!(&yuv[..2], &[235, 16]);
        assert!(yuv[2].abs_diff(81) <= 1 && yuv[3] == yuv[2]);
        let y = [235u8, 16, 81, 128];
        let (u, vv) = ([128u8], [128u8]);
        let bgr = i420_to_bgr(&Plane::new(&y, 2, 2, 2).unwrap(), &Plane::new(&u, 1, 1, 1).unwrap(), &Plane::new(&vv, 1, 1, 1).unwrap()).unwrap();
        assert_eq!(&bgr[..6], &[255, 255, 255, 0, 0, 0]);
        let red = [81u8];
        let bgr = i420_to_bgr(&Plane::new(&red, 1, 1, 1).unwrap(), &Plane::new(&[90u8], 1, 1, 1).unwrap(), &Plane::new(&[240u8], 1, 1, 1).unwrap()).unwrap();
        assert!(bgr[0] <= 2 && bgr[1] <= 2 && bgr[2] >= 253, "{bgr:?}");
    }

    #[test]
    fn rejects_bad_input() {
        let px = [0u8; 27];
        let v = ImageView::new(&px, 3, 3, 9, 3).unwrap();
        assert!(bgr_to_i420(&v).is_err());
        let g = ImageView::new(&px, 2, 2, 2, 1).unwrap();
        assert!(bgr_to_i420(&g).is_err());
        let y = [0u8; 16];
        let small = [0u8; 1];
        assert!(i420_to_bgr(&Plane::new(&y, 4, 4, 4).unwrap(), &Plane::new(&small, 1, 1, 1).unwrap(), &Plane::new(&small, 1, 1, 1).unwrap()).is_err());
        assert!(Plane::new(&y, 4, 5, 4).is_err());
    }
}
