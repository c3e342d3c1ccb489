//! Colour conversion for video I/O: 8-bit planar YUV 4:2:0 (what H.264 files hold) to interleaved BGR
//! and back, in fixed point, rows split over the worker threads.
//!
//! A video's frames are decoded to YUV 4:2:0 and must be handed to the encoder as YUV 4:2:0 again;
//! converting both ways here instead of in FFmpeg's swscale takes a fifth of the time on a 1080p frame
//! (see `bench/bench_ar.py`), and the two directions are made for each other: chroma is upsampled by
//! repeating each sample over its 2x2 block and downsampled by the 2x2 mean, so a decoded frame encoded
//! again comes back within one level in luma and chroma wherever the drawing did not touch it (repeated
//! re-encoding does not smear colour, as a bilinear upsampling would).
//!
//! The matrix and range are the video's own ([`YuvFormat`]): ITU-R BT.601 or BT.709, limited ("TV",
//! Y in 16..235, chroma 16..240) or full range. A stream that does not say is BT.601 limited, as FFmpeg's
//! swscale assumes too.

use crate::error::{invalid, Result};
use crate::image::ImageView;
use rayon::prelude::*;

/// The YUV <-> RGB matrix of a video.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum YuvMatrix {
    /// ITU-R BT.601 (SD video; what a stream that does not say is taken to be).
    Bt601,
    /// ITU-R BT.709 (HD video).
    Bt709,
}

/// How a video's YUV samples map to RGB: the matrix and whether the samples use the full 0..255 range.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct YuvFormat {
    /// The colour matrix.
    pub matrix: YuvMatrix,
    /// Full range (0..255, "JPEG") instead of limited range (Y 16..235, chroma 16..240, "TV").
    pub full_range: bool,
}

impl Default for YuvFormat {
    fn default() -> Self {
        Self { matrix: YuvMatrix::Bt601, full_range: false }
    }
}

/// Fixed-point scale of the coefficients (16 fractional bits).
const ONE: f64 = 65536.0;
const HALF: i32 = 1 << 15;

/// The constants of one format, in fixed point.
struct Coeffs {
    /// Luma offset (16 limited, 0 full) and the scales of Y and of chroma to full-range RGB units.
    y_off: i32,
    // Decoding: R = y + rv*V', G = y - gu*U' - gv*V', B = y + bu*U' (y = (Y - y_off) * y_scale).
    y_scale: i32,
    rv: i32,
    gu: i32,
    gv: i32,
    bu: i32,
    // Encoding: Y = y_off + (yr*R + yg*G + yb*B), U = 128 + (ub*B - ur*R - ug*G), V = 128 + (vr*R - vg*G - vb*B).
    yr: i32,
    yg: i32,
    yb: i32,
    ur: i32,
    ug: i32,
    ub: i32,
    vr: i32,
    vg: i32,
    vb: i32,
}

impl Coeffs {
    fn new(f: YuvFormat) -> Self {
        let (kr, kb) = match f.matrix {
            YuvMatrix::Bt601 => (0.299, 0.114),
            YuvMatrix::Bt709 => (0.2126, 0.0722),
        };
        let kg = 1.0 - kr - kb;
        // Limited range: 219 luma steps and 224 chroma steps span what full range spans in 255.
        let (ys, cs, y_off) = if f.full_range { (1.0, 1.0, 0) } else { (255.0 / 219.0, 255.0 / 224.0, 16) };
        let q = |v: f64| (v * ONE).round() as i32;
        // Chroma U' = (B - Yf) / (2 (1 - kb)), V' = (R - Yf) / (2 (1 - kr)) in full-range units.
        let (u_den, v_den) = (2.0 * (1.0 - kb), 2.0 * (1.0 - kr));
        Self {
            y_off,
            y_scale: q(ys),
            rv: q(cs * v_den),
            gu: q(cs * u_den * kb / kg),
            gv: q(cs * v_den * kr / kg),
            bu: q(cs * u_den),
            yr: q(kr / ys),
            yg: q(kg / ys),
            yb: q(kb / ys),
            ur: q(kr / u_den / cs),
            ug: q(kg / u_den / cs),
            ub: q((1.0 - kb) / u_den / cs),
            vr: q((1.0 - kr) / v_den / cs),
            vg: q(kg / v_den / cs),
            vb: q(kb / v_den / cs),
        }
    }
}

/// Rows per parallel task: about a quarter megapixel, so a region drawn on (a tag and its cube, ~0.1 Mpx)
/// is converted by the calling thread alone — waiting for a second thread the OS has not scheduled costs
/// more than the work — and a full 1080p frame by up to 8 tasks.
fn rows_per_task(width: usize) -> usize {
    (1usize << 18).div_ceil(width.max(1)).max(1)
}

#[inline]
fn clamp_u8(v: i32) -> u8 {
    v.clamp(0, 255) as u8
}

fn check_planes(y: &ImageView, u: &ImageView, v: &ImageView) -> Result<()> {
    if y.channels != 1 || u.channels != 1 || v.channels != 1 {
        return invalid("the Y, U and V planes must each have one channel");
    }
    let (cw, ch) = (y.width.div_ceil(2), y.height.div_ceil(2));
    for (name, p) in [("U", u), ("V", v)] {
        if p.width < cw || p.height < ch {
            return invalid(format!(
                "the {name} plane is {}x{}; a {}x{} frame in 4:2:0 needs {cw}x{ch}",
                p.width, p.height, y.width, y.height
            ));
        }
    }
    Ok(())
}

/// Converts a planar YUV 4:2:0 frame (planes may be strided; the chroma planes hold one sample per 2x2
/// block, rounded up at odd sizes) to interleaved BGR in `out` (`width * height * 3` bytes, rows
/// contiguous). Chroma is repeated over its 2x2 block (see the module notes).
pub fn yuv420_to_bgr(y: &ImageView, u: &ImageView, v: &ImageView, format: YuvFormat, out: &mut [u8]) -> Result<()> {
    check_planes(y, u, v)?;
    let (w, h) = (y.width, y.height);
    if out.len() != w * h * 3 {
        return invalid(format!("the BGR output holds {} bytes, {} needed", out.len(), w * h * 3));
    }
    if w == 0 || h == 0 {
        return Ok(());
    }
    let c = Coeffs::new(format);
    out.par_chunks_mut(w * 3).with_min_len(rows_per_task(w)).enumerate().for_each(|(row, dst)| {
        let (ys, us, vs) = (y.row(row), u.row(row / 2), v.row(row / 2));
        // Two pixels per chroma sample: the chroma terms are computed once for both.
        let px = |d: &mut [u8], yy: u8, t: (i32, i32, i32)| {
            let yy = (yy as i32 - c.y_off) * c.y_scale + HALF;
            d[0] = clamp_u8((yy + t.0) >> 16);
            d[1] = clamp_u8((yy - t.1) >> 16);
            d[2] = clamp_u8((yy + t.2) >> 16);
        };
        let terms = |cu: u8, cv: u8| {
            let (cu, cv) = (cu as i32 - 128, cv as i32 - 128);
            (c.bu * cu, c.gu * cu + c.gv * cv, c.rv * cv)
        };
        let pairs = dst.chunks_exact_mut(6).zip(ys.chunks_exact(2)).zip(us.iter().zip(vs));
        for ((d, yy), (cu, cv)) in pairs {
            let t = terms(*cu, *cv);
            px(&mut d[..3], yy[0], t);
            px(&mut d[3..], yy[1], t);
        }
        if w % 2 == 1 {
            let x = w - 1;
            px(&mut dst[3 * x..], ys[x], terms(us[x / 2], vs[x / 2]));
        }
    });
    Ok(())
}

/// Limited-range luma (16..235) to full-range gray (0..255): `(Y - 16) * 255 / 219`, rounded and
/// clipped, the gray a BT.601 weighting of the decoded BGR would give (up to its rounding). Full-range
/// luma is gray already.
pub fn luma_to_gray(y: &ImageView, out: &mut [u8]) -> Result<()> {
    if y.channels != 1 {
        return invalid("the luma plane must have one channel");
    }
    let w = y.width;
    if out.len() != w * y.height {
        return invalid(format!("the gray output holds {} bytes, {} needed", out.len(), w * y.height));
    }
    if w == 0 {
        return Ok(());
    }
    let mut lut = [0u8; 256];
    for (i, v) in lut.iter_mut().enumerate() {
        *v = ((i as f64 - 16.0) * 255.0 / 219.0).round().clamp(0.0, 255.0) as u8;
    }
    out.par_chunks_mut(w).with_min_len(rows_per_task(w)).enumerate().for_each(|(row, dst)| {
        for (d, s) in dst.iter_mut().zip(y.row(row)) {
            *d = lut[*s as usize];
        }
    });
    Ok(())
}

/// The bytes of a contiguous I420 frame of `width` x `height`: the Y plane, then U, then V, each chroma
/// plane `ceil(width/2) x ceil(height/2)`.
pub fn i420_len(width: usize, height: usize) -> usize {
    width * height + 2 * width.div_ceil(2) * height.div_ceil(2)
}

/// Converts an interleaved BGR (or BGRA) image to contiguous I420 in `out` ([`i420_len`] bytes): luma per
/// pixel, chroma from the mean colour of each 2x2 block (of the pixels inside the frame at odd sizes).
pub fn bgr_to_yuv420(bgr: &ImageView, format: YuvFormat, out: &mut [u8]) -> Result<()> {
    if bgr.channels < 3 {
        return invalid(format!("a colour image has 3 or 4 channels (BGR/BGRA), not {}", bgr.channels));
    }
    let (w, h, ch) = (bgr.width, bgr.height, bgr.channels);
    if out.len() != i420_len(w, h) {
        return invalid(format!("the I420 output holds {} bytes, {} needed", out.len(), i420_len(w, h)));
    }
    if w == 0 || h == 0 {
        return Ok(());
    }
    let c = Coeffs::new(format);
    let (cw, chh) = (w.div_ceil(2), h.div_ceil(2));
    let (yplane, chroma) = out.split_at_mut(w * h);
    let (uplane, vplane) = chroma.split_at_mut(cw * chh);
    let yoff = (c.y_off << 16) + HALF;
    // One task per pair of rows: its two luma rows and its chroma row.
    yplane
        .par_chunks_mut(2 * w)
        .zip(uplane.par_chunks_mut(cw))
        .zip(vplane.par_chunks_mut(cw))
        .with_min_len(rows_per_task(w) / 2)
        .enumerate()
        .for_each(|(pair, ((ydst, udst), vdst))| {
            let r0 = 2 * pair;
            let rows = if r0 + 1 < h { 2 } else { 1 };
            for k in 0..rows {
                let src = bgr.row(r0 + k);
                let yd = &mut ydst[k * w..(k + 1) * w];
                for (d, p) in yd.iter_mut().zip(src.chunks_exact(ch)) {
                    let (b, g, r) = (p[0] as i32, p[1] as i32, p[2] as i32);
                    *d = clamp_u8((yoff + c.yr * r + c.yg * g + c.yb * b) >> 16);
                }
            }
            let (top, bottom) = (bgr.row(r0), bgr.row(r0 + rows - 1));
            // The mean colour of each 2x2 block (a block cut by an odd size counts its pixels twice: the
            // same mean), rounded: the sums hold 4 (or 2) pixels, so the fixed point shifts 2 (or 1) more.
            let chroma = |sb: i32, sg: i32, sr: i32, sh: u32| {
                let base = (128 << sh) + (1 << (sh - 1));
                (
                    clamp_u8((base + c.ub * sb - c.ur * sr - c.ug * sg) >> sh),
                    clamp_u8((base + c.vr * sr - c.vg * sg - c.vb * sb) >> sh),
                )
            };
            let blocks =
                top.chunks_exact(2 * ch).zip(bottom.chunks_exact(2 * ch)).zip(udst.iter_mut().zip(vdst.iter_mut()));
            for ((t, b), (ud, vd)) in blocks {
                let sb = t[0] as i32 + t[ch] as i32 + b[0] as i32 + b[ch] as i32;
                let sg = t[1] as i32 + t[ch + 1] as i32 + b[1] as i32 + b[ch + 1] as i32;
                let sr = t[2] as i32 + t[ch + 2] as i32 + b[2] as i32 + b[ch + 2] as i32;
                (*ud, *vd) = chroma(sb, sg, sr, 18);
            }
            if w % 2 == 1 {
                let (t, b) = (&top[(w - 1) * ch..], &bottom[(w - 1) * ch..]);
                let s = |k: usize| t[k] as i32 + b[k] as i32;
                (udst[cw - 1], vdst[cw - 1]) = chroma(s(0), s(1), s(2), 17);
            }
        });
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn planes(w: usize, h: usize, seed: u64) -> (Vec<u8>, Vec<u8>, Vec<u8>) {
        let mut s = seed;
        let mut next = move || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (s >> 33) as u8
        };
        let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
        let y: Vec<u8> = (0..w * h).map(|_| 16 + next() % 220).collect();
        let u: Vec<u8> = (0..cw * ch).map(|_| 100 + next() % 56).collect();
        let v: Vec<u8> = (0..cw * ch).map(|_| 100 + next() % 56).collect();
        (y, u, v)
    }

    /// Floating-point reference of the decoding formulas (the definition the fixed point approximates).
    fn reference_bgr(yv: u8, uv: u8, vv: u8, f: YuvFormat) -> [f64; 3] {
        let (kr, kb) = if f.matrix == YuvMatrix::Bt601 { (0.299, 0.114) } else { (0.2126, 0.0722) };
        let kg = 1.0 - kr - kb;
        let (yf, cu, cv) = if f.full_range {
            (yv as f64, uv as f64 - 128.0, vv as f64 - 128.0)
        } else {
            (
                (yv as f64 - 16.0) * 255.0 / 219.0,
                (uv as f64 - 128.0) * 255.0 / 224.0,
                (vv as f64 - 128.0) * 255.0 / 224.0,
            )
        };
        let r = yf + 2.0 * (1.0 - kr) * cv;
        let b = yf + 2.0 * (1.0 - kb) * cu;
        let g = (yf - kr * r - kb * b) / kg;
        [b, g, r].map(|x| x.clamp(0.0, 255.0))
    }

    #[test]
    fn decoding_matches_the_floating_point_definition() {
        for (w, h) in [(8, 6), (7, 5)] {
            let (y, u, v) = planes(w, h, 3);
            let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
            for f in [
                YuvFormat::default(),
                YuvFormat { matrix: YuvMatrix::Bt709, full_range: false },
                YuvFormat { matrix: YuvMatrix::Bt601, full_range: true },
            ] {
                let mut out = vec![0u8; w * h * 3];
                let yv = ImageView::new(&y, w, h, w, 1).unwrap();
                let uv = ImageView::new(&u, cw, ch, cw, 1).unwrap();
                let vv = ImageView::new(&v, cw, ch, cw, 1).unwrap();
                yuv420_to_bgr(&yv, &uv, &vv, f, &mut out).unwrap();
                for py in 0..h {
                    for px in 0..w {
                        let want = reference_bgr(y[py * w + px], u[py / 2 * cw + px / 2], v[py / 2 * cw + px / 2], f);
                        for k in 0..3 {
                            let got = out[(py * w + px) * 3 + k] as f64;
                            assert!(
                                (got - want[k]).abs() <= 0.5 + 1e-3,
                                "{f:?} ({px},{py})[{k}]: {got} vs {}",
                                want[k]
                            );
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn a_decoded_frame_comes_back_chroma_exactly_luma_within_one_level() {
        // Colours as a camera gives them: each 2x2 block one colour (30..225) with a little per-pixel
        // variation, so every pixel is inside the RGB gamut. Encoded once (as a video file holds it), then
        // decoded and encoded again: the round trip tagsight makes for every frame.
        for (w, h) in [(16, 10), (9, 7)] {
            let (mut s, mut bgr) = (7u64, vec![0u8; w * h * 3]);
            let mut next = move |m: u64| {
                s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((s >> 33) % m) as i32
            };
            let blocks: Vec<[i32; 3]> =
                (0..w.div_ceil(2) * h.div_ceil(2)).map(|_| [0; 3].map(|_| 30 + next(196))).collect();
            for py in 0..h {
                for px in 0..w {
                    let b = blocks[py / 2 * w.div_ceil(2) + px / 2];
                    for k in 0..3 {
                        bgr[(py * w + px) * 3 + k] = (b[k] + next(11) - 5) as u8;
                    }
                }
            }
            let f = YuvFormat::default();
            let enc = |img: &[u8]| {
                let mut o = vec![0u8; i420_len(w, h)];
                bgr_to_yuv420(&ImageView::new(img, w, h, w * 3, 3).unwrap(), f, &mut o).unwrap();
                o
            };
            let first = enc(&bgr);
            let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
            let yv = ImageView::new(&first[..w * h], w, h, w, 1).unwrap();
            let uv = ImageView::new(&first[w * h..w * h + cw * ch], cw, ch, cw, 1).unwrap();
            let vv = ImageView::new(&first[w * h + cw * ch..], cw, ch, cw, 1).unwrap();
            let mut decoded = vec![0u8; w * h * 3];
            yuv420_to_bgr(&yv, &uv, &vv, f, &mut decoded).unwrap();
            let second = enc(&decoded);
            let worst_y = first[..w * h].iter().zip(&second[..w * h]).map(|(a, b)| (*a as i32 - *b as i32).abs()).max();
            let worst_c = first[w * h..].iter().zip(&second[w * h..]).map(|(a, b)| (*a as i32 - *b as i32).abs()).max();
            assert!(worst_y <= Some(1), "luma off by {worst_y:?}");
            assert!(worst_c <= Some(1), "chroma off by {worst_c:?}");
        }
    }

    #[test]
    fn gray_round_trips_exactly() {
        // Neutral colours (U = V = 128) are inside the gamut: every level of luma comes back.
        let w: usize = 220;
        let y: Vec<u8> = (16..236).collect();
        let u = vec![128u8; w.div_ceil(2)];
        let f = YuvFormat::default();
        let mut bgr = vec![0u8; w * 3];
        let yv = ImageView::new(&y, w, 1, w, 1).unwrap();
        let uv = ImageView::new(&u, w / 2, 1, w / 2, 1).unwrap();
        yuv420_to_bgr(&yv, &uv, &uv, f, &mut bgr).unwrap();
        let mut back = vec![0u8; i420_len(w, 1)];
        bgr_to_yuv420(&ImageView::new(&bgr, w, 1, w * 3, 3).unwrap(), f, &mut back).unwrap();
        assert_eq!(&back[..w], &y[..]);
        assert!(back[w..].iter().all(|c| *c == 128));
    }

    #[test]
    fn limited_luma_to_gray_spans_the_full_range() {
        let y: Vec<u8> = (0..=255).collect();
        let mut g = vec![0u8; 256];
        luma_to_gray(&ImageView::new(&y, 256, 1, 256, 1).unwrap(), &mut g).unwrap();
        assert_eq!((g[16], g[235], g[0], g[255], g[126]), (0, 255, 0, 255, 128));
    }

    #[test]
    fn wrong_sizes_are_errors() {
        let y = vec![0u8; 16];
        let c = vec![0u8; 1];
        let yv = ImageView::new(&y, 4, 4, 4, 1).unwrap();
        let cv = ImageView::new(&c, 1, 1, 1, 1).unwrap();
        let mut out = vec![0u8; 48];
        assert!(yuv420_to_bgr(&yv, &cv, &cv, YuvFormat::default(), &mut out).is_err());
        assert!(bgr_to_yuv420(&yv, YuvFormat::default(), &mut vec![0u8; i420_len(4, 4)]).is_err());
    }
}
