//! Image primitives: a borrowed strided view of 8-bit pixels and an owned buffer.
//!
//! Pixel (x, y) sits at `data[y * stride + x * channels + c]`; its centre is the point (x, y) in image
//! coordinates (OpenCV's convention: the origin is the centre of the top-left pixel).

use crate::error::{invalid, Result};

/// A borrowed, possibly strided, 8-bit image with 1..=4 interleaved channels.
#[derive(Clone, Copy, Debug)]
pub struct ImageView<'a> {
    /// The pixel bytes (at least `(height - 1) * stride + width * channels`).
    pub data: &'a [u8],
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Bytes from one row to the next (>= width * channels).
    pub stride: usize,
    /// Interleaved channels per pixel (1 gray, 3 BGR, 4 BGRA).
    pub channels: usize,
}

impl<'a> ImageView<'a> {
    /// Checks that `data` holds `height` rows of `stride` bytes (the last row may be short).
    pub fn new(data: &'a [u8], width: usize, height: usize, stride: usize, channels: usize) -> Result<Self> {
        if channels == 0 || channels > 4 {
            return invalid(format!("an image has 1 to 4 channels, not {channels}"));
        }
        if stride < width * channels {
            return invalid(format!("row stride {stride} is shorter than width*channels = {}", width * channels));
        }
        let need = if height == 0 { 0 } else { (height - 1) * stride + width * channels };
        if data.len() < need {
            return invalid(format!("image buffer holds {} bytes, {need} needed", data.len()));
        }
        Ok(Self { data, width, height, stride, channels })
    }

    /// The sub-image of `w` x `h` pixels from (x0, y0): a view of the same buffer (same row stride).
    pub fn crop(&self, x0: usize, y0: usize, w: usize, h: usize) -> Result<ImageView<'a>> {
        if x0 + w > self.width || y0 + h > self.height {
            return invalid(format!(
                "crop {w}x{h} at ({x0}, {y0}) does not fit in the {}x{} image",
                self.width, self.height
            ));
        }
        if w == 0 || h == 0 {
            return Ok(ImageView { data: &[], width: w, height: h, stride: self.stride, channels: self.channels });
        }
        let start = y0 * self.stride + x0 * self.channels;
        let need = (h - 1) * self.stride + w * self.channels;
        ImageView::new(&self.data[start..start + need], w, h, self.stride, self.channels)
    }

    /// A gray view of a contiguous single-channel buffer.
    pub fn gray(data: &'a [u8], width: usize, height: usize) -> Result<Self> {
        Self::new(data, width, height, width, 1)
    }

    #[inline]
    /// The `width * channels` bytes of row `y`.
    pub fn row(&self, y: usize) -> &'a [u8] {
        let s = y * self.stride;
        &self.data[s..s + self.width * self.channels]
    }

    /// Gray value of pixel (x, y); no bounds check beyond the slice's own.
    #[inline]
    /// The first channel of pixel (x, y).
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[y * self.stride + x * self.channels]
    }

    /// Runs `f` on a gray view of this image: itself when it has one channel, else a converted copy.
    pub fn with_gray<R>(&self, f: impl FnOnce(&ImageView) -> R) -> R {
        if self.channels == 1 {
            f(self)
        } else {
            let g = self.to_gray();
            f(&g.view())
        }
    }

    /// Converts to an owned single-channel image. BGR(A) uses the ITU-R BT.601 weights OpenCV uses
    /// (0.114 B + 0.587 G + 0.299 R), in fixed point.
    pub fn to_gray(&self) -> ImageBuf {
        let mut out = vec![0u8; self.width * self.height];
        for y in 0..self.height {
            let src = self.row(y);
            let dst = &mut out[y * self.width..(y + 1) * self.width];
            match self.channels {
                1 => dst.copy_from_slice(src),
                2 => {
                    for (d, s) in dst.iter_mut().zip(src.chunks_exact(2)) {
                        *d = s[0];
                    }
                }
                c => {
                    for (d, s) in dst.iter_mut().zip(src.chunks_exact(c)) {
                        let v = 1868u32 * s[0] as u32 + 9617u32 * s[1] as u32 + 4899u32 * s[2] as u32;
                        *d = ((v + 8192) >> 14) as u8;
                    }
                }
            }
        }
        ImageBuf { data: out, width: self.width, height: self.height, channels: 1 }
    }
}

/// An owned contiguous 8-bit image (row stride = width * channels).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ImageBuf {
    /// The pixel bytes, row-major, channels interleaved.
    pub data: Vec<u8>,
    /// Pixels per row.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Interleaved channels per pixel.
    pub channels: usize,
}

impl ImageBuf {
    /// A black image.
    pub fn new(width: usize, height: usize, channels: usize) -> Self {
        Self { data: vec![0; width * height * channels], width, height, channels }
    }

    /// An image with every byte `value`.
    pub fn filled(width: usize, height: usize, channels: usize, value: u8) -> Self {
        Self { data: vec![value; width * height * channels], width, height, channels }
    }

    /// A borrowed view of the whole image.
    pub fn view(&self) -> ImageView<'_> {
        ImageView {
            data: &self.data,
            width: self.width,
            height: self.height,
            stride: self.width * self.channels,
            channels: self.channels,
        }
    }

    #[inline]
    /// The first channel of pixel (x, y) (panics outside the image).
    pub fn get(&self, x: usize, y: usize) -> u8 {
        self.data[(y * self.width + x) * self.channels]
    }

    #[inline]
    /// Sets the first channel of pixel (x, y).
    pub fn set(&mut self, x: usize, y: usize, v: u8) {
        let i = (y * self.width + x) * self.channels;
        self.data[i] = v;
    }
}

/// Bilinear sample of a gray view at a real position (pixel centres at integers), for a position known to
/// be inside: `0 <= x < width - 1` and `0 <= y < height - 1` (the caller checks a whole run of samples
/// at once, e.g. the corners of a convex patch; outside, the slice's own bounds check panics or the
/// value is a neighbour's). The hot loops' sampler: no per-sample range test, no `Option`.
#[inline(always)]
pub fn bilinear_inside(img: &ImageView, x: f64, y: f64) -> f64 {
    debug_assert!(x >= 0.0 && y >= 0.0 && x < (img.width - 1) as f64 && y < (img.height - 1) as f64);
    // x, y >= 0: truncation is the floor. Through i32 (exact: images are under 2^31 px a side): a
    // saturating f64 -> usize conversion is a dozen instructions on x86-64, and this is the hottest
    // conversion of the detector (it was 4% of a tag36h11 frame's instructions).
    let (xi, yi) = (x as i32, y as i32);
    let (fx, fy) = (x - xi as f64, y - yi as f64);
    let (stride, ch) = (img.stride, img.channels);
    let o = yi as usize * stride + xi as usize * ch;
    let d = img.data;
    let (a, b) = (d[o] as f64, d[o + ch] as f64);
    let (c, e) = (d[o + stride] as f64, d[o + stride + ch] as f64);
    (a + (b - a) * fx) * (1.0 - fy) + (c + (e - c) * fx) * fy
}

/// Whether the positions with these coordinates are inside for [`bilinear_inside`], and with them every
/// position of their convex hull (a straight run of samples between its two ends, say).
#[inline]
pub fn inside_for_bilinear(img: &ImageView, xs: &[f64], ys: &[f64]) -> bool {
    let (wl, hl) = ((img.width as f64) - 1.0, (img.height as f64) - 1.0);
    xs.iter().all(|&x| x >= 0.0 && x < wl) && ys.iter().all(|&y| y >= 0.0 && y < hl)
}

/// Bilinear sample of a gray view at a real position (pixel centres at integers); `None` outside.
#[inline]
pub fn sample_bilinear(img: &ImageView, x: f64, y: f64) -> Option<f64> {
    if inside_for_bilinear(img, &[x], &[y]) {
        return Some(bilinear_inside(img, x, y));
    }
    if !(x >= 0.0 && y >= 0.0) {
        return None;
    }
    // Exactly on the last row/column is still inside. (x, y >= 0: truncation is the floor; `as`
    // saturates far outside the image, at i32::MAX through the cheaper i32 conversion.)
    let (x0, y0) = (x as i32 as usize, y as i32 as usize);
    if x0 < img.width && y0 < img.height && (x - x0 as f64) == 0.0 && (y - y0 as f64) == 0.0 {
        return Some(img.get(x0, y0) as f64);
    }
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_inside_sampler_agrees_with_the_checked_one() {
        // A 3-channel view with a stride wider than its rows: positions on a grid that includes whole
        // pixels, the last inside column and row, and fractions; outside positions are refused by the
        // range test.
        let (w, h, stride) = (7usize, 5usize, 7 * 3 + 2);
        let d: Vec<u8> = (0..stride * h).map(|i| ((i * 37) % 251) as u8).collect();
        let v = ImageView::new(&d, w, h, stride, 3).unwrap();
        let mut n = 0;
        for i in 0..=60 {
            for j in 0..=40 {
                let (x, y) = (i as f64 * 0.1, j as f64 * 0.1);
                if !inside_for_bilinear(&v, &[x], &[y]) {
                    assert!(x >= (w - 1) as f64 || y >= (h - 1) as f64, "({x}, {y}) refused");
                    continue;
                }
                assert_eq!(bilinear_inside(&v, x, y), sample_bilinear(&v, x, y).unwrap(), "({x}, {y})");
                n += 1;
            }
        }
        assert_eq!(n, 60 * 40);
        assert!(!inside_for_bilinear(&v, &[-0.01, 2.0], &[1.0]));
        assert!(!inside_for_bilinear(&v, &[1.0], &[f64::NAN]));
        assert!(inside_for_bilinear(&v, &[0.0, 5.99], &[0.0, 3.99]));
    }

    #[test]
    fn view_checks_sizes() {
        let d = vec![0u8; 10];
        assert!(ImageView::new(&d, 4, 3, 4, 1).is_err());
        assert!(ImageView::new(&d, 4, 2, 5, 1).is_ok());
        assert!(ImageView::new(&d, 4, 2, 3, 1).is_err());
        assert!(ImageView::new(&d, 1, 1, 1, 5).is_err());
    }

    #[test]
    fn bgr_to_gray_matches_bt601() {
        let d = [255u8, 0, 0, 0, 255, 0, 0, 0, 255, 255, 255, 255];
        let v = ImageView::new(&d, 4, 1, 12, 3).unwrap();
        let g = v.to_gray();
        assert_eq!(g.data, vec![29, 150, 76, 255]);
    }

    #[test]
    fn bilinear_interpolates() {
        let d = [0u8, 100, 200, 100];
        let v = ImageView::gray(&d, 2, 2).unwrap();
        assert_eq!(sample_bilinear(&v, 0.5, 0.0), Some(50.0));
        assert_eq!(sample_bilinear(&v, 0.5, 0.5), Some(100.0));
        assert_eq!(sample_bilinear(&v, 1.0, 1.0), Some(100.0));
        assert_eq!(sample_bilinear(&v, 1.5, 0.0), None);
    }
}
