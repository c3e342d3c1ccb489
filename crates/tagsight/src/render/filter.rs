//! Image filters for synthetic scenes: separable Gaussian blur and linear motion blur, in place,
//! parallel by rows, borders replicated.

use super::Canvas;
use crate::error::{invalid, Result};
use crate::image::{ImageBuf, ImageView};
use rayon::prelude::*;

/// Copies the canvas into a contiguous f32 buffer (rows of width * channels).
fn to_f32(c: &Canvas) -> Vec<f32> {
    let rl = c.width * c.channels;
    let mut out = vec![0f32; rl * c.height];
    out.par_chunks_mut(rl.max(1)).enumerate().for_each(|(y, dst)| {
        let src = &c.data[y * c.stride..y * c.stride + rl];
        for (d, &s) in dst.iter_mut().zip(src) {
            *d = s as f32;
        }
    });
    out
}

/// Applies a sparse 2-D kernel `(dx, dy, weight)` (weights summing to 1) with replicated borders.
fn convolve_sparse(c: &mut Canvas, taps: &[(isize, isize, f32)]) {
    let (w, h, ch) = (c.width as isize, c.height as isize, c.channels);
    if w == 0 || h == 0 {
        return;
    }
    let src = to_f32(c);
    let rl = c.width * ch;
    let cols = c.width * taps.len();
    c.for_rows(0, c.height, cols, |y, row| {
        let mut acc = vec![0f32; rl];
        for &(dx, dy, wt) in taps {
            let sy = (y as isize + dy).clamp(0, h - 1) as usize;
            let srow = &src[sy * rl..(sy + 1) * rl];
            // Interior columns without clamping, borders clamped.
            let lo = (-dx).clamp(0, w) as usize;
            let hi = (w - dx).clamp(0, w) as usize;
            for x in 0..lo {
                let sx = (x as isize + dx).clamp(0, w - 1) as usize;
                for k in 0..ch {
                    acc[x * ch + k] += wt * srow[sx * ch + k];
                }
            }
            if hi > lo {
                let off = (lo as isize + dx) as usize * ch;
                let n = (hi - lo) * ch;
                for (a, s) in acc[lo * ch..lo * ch + n].iter_mut().zip(&srow[off..off + n]) {
                    *a += wt * s;
                }
            }
            for x in hi.max(lo)..w as usize {
                let sx = (x as isize + dx).clamp(0, w - 1) as usize;
                for k in 0..ch {
                    acc[x * ch + k] += wt * srow[sx * ch + k];
                }
            }
        }
        for (d, a) in row.iter_mut().zip(&acc) {
            *d = (a + 0.5).clamp(0.0, 255.0) as u8;
        }
    });
}

/// Gaussian blur with standard deviation `sigma` pixels (0 = no-op), separable, kernel radius
/// ceil(3σ), borders replicated. Alpha (a 4th channel) is blurred too.
pub fn gaussian_blur(c: &mut Canvas, sigma: f64) -> Result<()> {
    if !(0.0..=200.0).contains(&sigma) {
        return invalid(format!("blur sigma must be in [0, 200] pixels, got {sigma}"));
    }
    if sigma == 0.0 || c.width == 0 || c.height == 0 {
        return Ok(());
    }
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r).map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32).collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    // Horizontal pass from the 8-bit rows into f32, vertical pass from f32 back to 8 bits: one rounding.
    let (w, h, ch, stride) = (c.width, c.height, c.channels, c.stride);
    let rl = w * ch;
    let mut tmp = vec![0f32; rl * h];
    {
        let data = &*c.data;
        tmp.par_chunks_mut(rl).enumerate().for_each(|(y, dst)| {
            let src = &data[y * stride..y * stride + rl];
            for (i, &wt) in (-r..=r).zip(&k) {
                // Columns whose source x + i is inside the row take the contiguous slice, the rest clamp.
                let lo = (-i).clamp(0, w as isize) as usize;
                let hi = (w as isize - i).clamp(0, w as isize) as usize;
                for x in (0..lo).chain(hi.max(lo)..w) {
                    let sx = (x as isize + i).clamp(0, w as isize - 1) as usize;
                    for q in 0..ch {
                        dst[x * ch + q] += wt * src[sx * ch + q] as f32;
                    }
                }
                if hi > lo {
                    let off = (lo as isize + i) as usize * ch;
                    for (d, &v) in dst[lo * ch..hi * ch].iter_mut().zip(&src[off..off + (hi - lo) * ch]) {
                        *d += wt * v as f32;
                    }
                }
            }
        });
    }
    c.for_rows(0, h, rl * k.len(), |y, row| {
        let mut acc = vec![0f32; rl];
        for (i, &wt) in (-r..=r).zip(&k) {
            let sy = (y as isize + i).clamp(0, h as isize - 1) as usize;
            for (a, &v) in acc.iter_mut().zip(&tmp[sy * rl..(sy + 1) * rl]) {
                *a += wt * v;
            }
        }
        for (d, a) in row.iter_mut().zip(&acc) {
            *d = (a + 0.5).clamp(0.0, 255.0) as u8;
        }
    });
    Ok(())
}

/// Linear motion blur: every pixel becomes the mean of the image along a segment of `length` pixels
/// centred on it, at `angle_deg` (0 = along +x, 90 = along +y), bilinear between pixels, borders
/// replicated. `length` < 1 px is a no-op.
pub fn motion_blur(c: &mut Canvas, length: f64, angle_deg: f64) -> Result<()> {
    if !(0.0..=500.0).contains(&length) {
        return invalid(format!("motion blur length must be in [0, 500] pixels, got {length}"));
    }
    if !angle_deg.is_finite() {
        return invalid("motion blur angle must be finite");
    }
    if length < 1.0 || c.width == 0 || c.height == 0 {
        return Ok(());
    }
    let n = length.ceil() as usize + 1;
    let (ca, sa) = (angle_deg.to_radians().cos(), angle_deg.to_radians().sin());
    let mut taps: std::collections::BTreeMap<(isize, isize), f64> = Default::default();
    for j in 0..n {
        let t = -length / 2.0 + length * j as f64 / (n - 1) as f64;
        let (x, y) = (t * ca, t * sa);
        let (x0, y0) = (x.floor(), y.floor());
        let (fx, fy) = (x - x0, y - y0);
        let (ix, iy) = (x0 as isize, y0 as isize);
        for (dx, dy, wt) in
            [(0, 0, (1.0 - fx) * (1.0 - fy)), (1, 0, fx * (1.0 - fy)), (0, 1, (1.0 - fx) * fy), (1, 1, fx * fy)]
        {
            if wt > 1e-9 {
                *taps.entry((ix + dx, iy + dy)).or_insert(0.0) += wt / n as f64;
            }
        }
    }
    let taps: Vec<(isize, isize, f32)> = taps.into_iter().map(|((dx, dy), wt)| (dx, dy, wt as f32)).collect();
    convolve_sparse(c, &taps);
    Ok(())
}

/// Area-average weights of a 1-D resize from `n` to `m` samples: output `j` averages the source
/// interval [j n/m, (j+1) n/m], each source sample weighted by its overlap.
fn area_weights(n: usize, m: usize) -> Vec<Vec<(usize, f32)>> {
    let s = n as f64 / m as f64;
    (0..m)
        .map(|j| {
            let (a, b) = (j as f64 * s, (j + 1) as f64 * s);
            let mut taps = Vec::new();
            let mut i = a.floor() as usize;
            while (i as f64) < b && i < n {
                let w = ((i + 1) as f64).min(b) - (i as f64).max(a);
                if w > 1e-9 {
                    taps.push((i, (w / s) as f32));
                }
                i += 1;
            }
            taps
        })
        .collect()
}

/// Resizes by area averaging (like OpenCV's INTER_AREA when shrinking) to `out_w x out_h`.
pub fn resize_area(src: &ImageView, out_w: usize, out_h: usize) -> Result<ImageBuf> {
    if out_w == 0 || out_h == 0 || src.width == 0 || src.height == 0 {
        return invalid(format!("cannot resize {}x{} to {out_w}x{out_h}", src.width, src.height));
    }
    let ch = src.channels;
    // Sizes come from the caller: allocate fallibly (a MemoryError in Python, not an abort).
    let data = crate::error::try_vec(&[out_w, out_h, ch], 0u8, "resize_area output")?;
    let mut tmp = crate::error::try_vec(&[out_w, ch, src.height], 0f32, "resize_area buffer")?;
    let wx = area_weights(src.width, out_w);
    let wy = area_weights(src.height, out_h);
    // Horizontal pass into f32 rows, then vertical into the output.
    tmp.par_chunks_mut(out_w * ch).enumerate().for_each(|(y, dst)| {
        let row = src.row(y);
        for (j, taps) in wx.iter().enumerate() {
            for c in 0..ch {
                dst[j * ch + c] = taps.iter().map(|&(i, w)| w * row[i * ch + c] as f32).sum();
            }
        }
    });
    let mut out = ImageBuf { data, width: out_w, height: out_h, channels: ch };
    let rl = out_w * ch;
    out.data.par_chunks_mut(rl).enumerate().for_each(|(y, dst)| {
        let mut acc = vec![0f32; rl];
        for &(i, w) in &wy[y] {
            for (a, s) in acc.iter_mut().zip(&tmp[i * rl..(i + 1) * rl]) {
                *a += w * s;
            }
        }
        for (d, a) in dst.iter_mut().zip(&acc) {
            *d = (a + 0.5).clamp(0.0, 255.0) as u8;
        }
    });
    Ok(out)
}

/// Shrinks by an integer factor `f` that divides both sides: each output texel is the mean of an
/// f x f block (integer sums, rounded).
pub(crate) fn shrink_box(src: &ImageView, f: usize) -> ImageBuf {
    let ch = src.channels;
    let (ow, oh) = (src.width / f, src.height / f);
    let mut out = ImageBuf::new(ow, oh, ch);
    let rl = ow * ch;
    let (n, half) = ((f * f) as u32, (f * f / 2) as u32);
    let full = ow * f * ch;
    out.data.par_chunks_mut(rl.max(1)).enumerate().for_each(|(y, dst)| {
        // Sum the f source rows (contiguous, vectorised), then the f texels of each block.
        let mut col = vec![0u32; full];
        for r in 0..f {
            for (a, &v) in col.iter_mut().zip(&src.row(y * f + r)[..full]) {
                *a += v as u32;
            }
        }
        for (j, d) in dst.chunks_exact_mut(ch).enumerate() {
            let block = &col[j * f * ch..(j + 1) * f * ch];
            for (c, o) in d.iter_mut().enumerate() {
                let s: u32 = block.iter().skip(c).step_by(ch).sum();
                *o = ((s + half) / n) as u8;
            }
        }
    });
    out
}

/// SplitMix64: a tiny, fast, well-mixed generator; one stream per row keeps the noise parallel and
/// reproducible.
#[inline]
fn splitmix64(state: &mut u64) -> u64 {
    *state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
    let mut z = *state;
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Adds zero-mean noise of standard deviation `sigma` to every channel (alpha too), reproducibly from
/// `seed`. Each value is an Irwin–Hall sum of four uniforms, rescaled: a close approximation of a
/// Gaussian (exact mean and variance, tails cut at ±3.46 σ), at a fraction of the cost.
pub fn add_noise(c: &mut Canvas, sigma: f64, seed: u64) -> Result<()> {
    if !(0.0..=128.0).contains(&sigma) {
        return invalid(format!("noise sigma must be in [0, 128], got {sigma}"));
    }
    if sigma == 0.0 {
        return Ok(());
    }
    let k = (sigma * 3f64.sqrt()) as f32;
    let cols = c.width * c.channels;
    c.for_rows(0, c.height, cols, |y, row| {
        let mut st = seed ^ (y as u64).wrapping_mul(0xD1B5_4A32_D192_ED03);
        splitmix64(&mut st);
        for v in row.iter_mut() {
            let r = splitmix64(&mut st);
            let s = (r & 0xffff) + ((r >> 16) & 0xffff) + ((r >> 32) & 0xffff) + (r >> 48);
            let z = s as f32 * (1.0 / 65536.0) - 2.0; // mean 0, variance 1/3
            *v = (*v as f32 + z * k + 0.5).clamp(0.0, 255.0) as u8;
        }
    });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn blur_preserves_constant_and_mass() {
        let (w, h) = (41, 31);
        let mut d = vec![90u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        gaussian_blur(&mut c, 2.0).unwrap();
        motion_blur(&mut c, 7.5, 33.0).unwrap();
        assert!(d.iter().all(|&v| v == 90));
        // A white dot in the middle spreads with its mass preserved and a Gaussian profile.
        let mut d = vec![0u8; w * h];
        d[15 * w + 20] = 255;
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        // Scale the dot up to avoid 8-bit rounding wiping it: blur a 5x5 block instead.
        for y in 13..18 {
            for x in 18..23 {
                c.data[y * w + x] = 255;
            }
        }
        gaussian_blur(&mut c, 1.0).unwrap();
        let mass: f64 = d.iter().map(|&v| v as f64).sum();
        assert!((mass - 25.0 * 255.0).abs() < 0.02 * 25.0 * 255.0, "{mass}");
        assert!(d[15 * w + 20] > d[15 * w + 17] && d[15 * w + 17] > d[15 * w + 16] && d[15 * w + 16] > 0);
    }

    #[test]
    fn noise_has_the_right_spread_and_is_reproducible() {
        let (w, h) = (200, 100);
        let mut a = vec![128u8; w * h];
        let mut c = Canvas::contiguous(&mut a, w, h, 1).unwrap();
        add_noise(&mut c, 6.0, 42).unwrap();
        let n = a.len() as f64;
        let mean = a.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sd = (a.iter().map(|&v| (v as f64 - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((mean - 128.0).abs() < 0.1, "{mean}");
        assert!((sd - 6.0).abs() < 0.1, "{sd}");
        let mut b = vec![128u8; w * h];
        let mut c = Canvas::contiguous(&mut b, w, h, 1).unwrap();
        add_noise(&mut c, 6.0, 42).unwrap();
        assert_eq!(a, b);
        let mut c = Canvas::contiguous(&mut b, w, h, 1).unwrap();
        assert!(add_noise(&mut c, -1.0, 0).is_err());
    }

    #[test]
    fn box_shrink_equals_area_resize_for_dividing_factors() {
        let d: Vec<u8> = (0..16 * 8 * 3).map(|i| (i * 37 % 256) as u8).collect();
        let v = ImageView::new(&d, 16, 8, 48, 3).unwrap();
        let a = shrink_box(&v, 4);
        let b = resize_area(&v, 4, 2).unwrap();
        assert_eq!((a.width, a.height), (4, 2));
        for (x, y) in a.data.iter().zip(&b.data) {
            assert!((*x as i32 - *y as i32).abs() <= 1);
        }
    }

    #[test]
    fn area_resize_averages_blocks() {
        // 4x2 → 2x1: each output is the mean of a 2x2 block; 3 → 2 uses fractional overlaps.
        let d = [0u8, 100, 200, 40, 20, 60, 0, 80];
        let v = ImageView::gray(&d, 4, 2).unwrap();
        let r = resize_area(&v, 2, 1).unwrap();
        assert_eq!(r.data, vec![45, 80]);
        let d = [0u8, 90, 180];
        let v = ImageView::gray(&d, 3, 1).unwrap();
        let r = resize_area(&v, 2, 1).unwrap();
        // [0, 1.5] → (0 + 0.5*90)/1.5 = 30; [1.5, 3] → (0.5*90 + 180)/1.5 = 150.
        assert_eq!(r.data, vec![30, 150]);
        assert!(resize_area(&v, 0, 1).is_err());
    }

    #[test]
    fn motion_blur_is_directional() {
        let (w, h) = (40, 40);
        let mut d = vec![0u8; w * h];
        for y in 18..22 {
            for x in 18..22 {
                d[y * w + x] = 255;
            }
        }
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        motion_blur(&mut c, 8.0, 0.0).unwrap();
        // Spread along x, not along y.
        assert!(d[20 * w + 24] > 0 && d[20 * w + 14] > 0);
        assert_eq!(d[24 * w + 20], 0);
        assert_eq!(d[15 * w + 20], 0);
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        assert!(motion_blur(&mut c, -1.0, 0.0).is_err());
        assert!(gaussian_blur(&mut c, f64::NAN).is_err());
    }
}
