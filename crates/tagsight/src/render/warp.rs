//! Warping through a homography: supersampled rendering of cell patterns (tags printed on paper) and
//! bilinear template overlay with antialiased edges.

use super::raster::HalfPlanes;
use super::{hmul, prepare_homography, span, Canvas};
use crate::error::{degenerate, invalid, Result};
use crate::image::ImageView;
use nalgebra::Matrix3;

/// How [`render_pattern`] prints a cell pattern.
#[derive(Clone, Debug, PartialEq)]
pub struct PatternStyle {
    /// Intensity of a cell of value 0 (the ink).
    pub black: f64,
    /// Intensity of a cell of value 255 and of the paper around the pattern.
    pub white: f64,
    /// Width of the white paper margin around the pattern, in units of the pattern's side (0 = none).
    pub margin: f64,
    /// Samples per pixel along each axis (k x k per pixel), 1..=16.
    pub supersample: usize,
    /// Lighting gain over the sheet, affine in the tag coordinates: `g0 + gu * u + gv * v` (clamped at
    /// 0), applied to pattern and paper alike. `[1, 0, 0]` is uniform light.
    pub gain: [f64; 3],
}

impl Default for PatternStyle {
    fn default() -> Self {
        Self { black: 0.0, white: 255.0, margin: 0.0, supersample: 4, gain: [1.0, 0.0, 0.0] }
    }
}

impl PatternStyle {
    fn validate(&self) -> Result<()> {
        if !(0.0..=255.0).contains(&self.black) || !(0.0..=255.0).contains(&self.white) {
            return invalid(format!(
                "black and white levels must be in [0, 255], got {} and {}",
                self.black, self.white
            ));
        }
        if !(self.margin >= 0.0 && self.margin <= 100.0) {
            return invalid(format!("paper margin must be in [0, 100] tag sides, got {}", self.margin));
        }
        if !(1..=16).contains(&self.supersample) {
            return invalid(format!("supersample must be 1..=16 samples per axis, got {}", self.supersample));
        }
        if !self.gain.iter().all(|g| g.is_finite()) {
            return invalid("lighting gain must be finite");
        }
        Ok(())
    }
}

/// Renders a `cols x rows` grid of cell values (0..255, row-major, row 0 at the top of the upright
/// pattern) through the homography `h` (pattern square [0,1]² → image), on white paper `style.margin`
/// wide, antialiased by `k x k` supersampling (a rank-1 lattice of k² samples) with an exact cell lookup per sample (a pixel inside one
/// cell is filled directly: a convex pixel footprint with its four corners in one convex cell lies in
/// it). Pixels are blended by coverage with what is already there; only the bounding box of the paper's
/// image is touched. Any grid size works: the 8x8 course tag, a 10x10 tag36h11 bitmap, or a whole
/// image rendered with nearest-cell lookup.
pub fn render_pattern(
    canvas: &mut Canvas,
    h: &Matrix3<f64>,
    cells: &[u8],
    cols: usize,
    rows: usize,
    style: &PatternStyle,
) -> Result<()> {
    style.validate()?;
    if cols == 0 || rows == 0 || cols > 1 << 16 || rows > 1 << 16 {
        return invalid(format!("pattern must have 1 to 65536 cells per side, got {cols}x{rows}"));
    }
    if cells.len() != cols * rows {
        return invalid(format!("pattern of {cols}x{rows} cells needs {} values, got {}", cols * rows, cells.len()));
    }
    let (hn, inv) = prepare_homography(h)?;
    let (w, hgt, ch) = (canvas.width, canvas.height, canvas.channels);
    if w == 0 || hgt == 0 {
        return Ok(());
    }
    let m = style.margin;
    // Bounding box of the paper's image; the whole image when the paper crosses the camera plane.
    let mut bb = [f64::INFINITY, f64::INFINITY, f64::NEG_INFINITY, f64::NEG_INFINITY];
    let mut finite = true;
    for (u, v) in [(-m, -m), (1.0 + m, -m), (1.0 + m, 1.0 + m), (-m, 1.0 + m)] {
        let p = hmul(&hn, u, v);
        if !(p[2] > 0.0) {
            finite = false;
            break;
        }
        let (x, y) = (p[0] / p[2], p[1] / p[2]);
        bb = [bb[0].min(x), bb[1].min(y), bb[2].max(x), bb[3].max(y)];
    }
    let (xa, xb, ya, yb) = if finite {
        let (xa, xb) = span(bb[0], bb[2], w);
        let (ya, yb) = span(bb[1], bb[3], hgt);
        (xa, xb, ya, yb)
    } else {
        (0, w, 0, hgt)
    };
    if xa >= xb || ya >= yb {
        return Ok(());
    }
    let k = style.supersample;
    let kk = (k * k) as f32;
    // k² samples on a rank-1 lattice (x_n = (n + ½)/N, y_n = ((a·n mod N) + ½)/N, N = k², a the integer
    // nearest N/φ² coprime to N): all samples have distinct x and distinct y, so an axis-aligned edge is
    // resolved to 1/k² px (a regular k x k grid: 1/k, a systematic offset of up to 1/(2k) along the
    // whole edge), while edges at other angles see an error as small as the grid's (RMS within 10–25%,
    // half that of an N-rooks shuffle of the grid).
    let n_s = k * k;
    let a = golden_generator(n_s);
    let offs: Vec<(f64, f64)> = (0..n_s)
        .map(|n| ((n as f64 + 0.5) / n_s as f64 - 0.5, (((n * a) % n_s) as f64 + 0.5) / n_s as f64 - 0.5))
        .collect();
    let lut: Vec<f32> =
        cells.iter().map(|&g| (style.black + (style.white - style.black) * g as f64 / 255.0) as f32).collect();
    let white = style.white as f32;
    let [g0, gu, gv] = style.gain;
    let uniform = gu == 0.0 && gv == 0.0;
    let (fc, fr) = (cols as f64, rows as f64);
    let (lo, hi) = (-m, 1.0 + m);

    // Cell index of a tag point, or a negative code: -1 paper margin, -2 off the sheet.
    let classify = move |u: f64, v: f64| -> i64 {
        if (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v) {
            let c = ((u * fc) as usize).min(cols - 1);
            let r = ((v * fr) as usize).min(rows - 1);
            (r * cols + c) as i64
        } else if u >= lo && u <= hi && v >= lo && v <= hi {
            -1
        } else {
            -2
        }
    };
    // Half-planes of the sheet a point is outside of (bit set = outside that edge).
    let outside_bits = move |u: f64, v: f64| -> u8 {
        ((u < lo) as u8) | (((u > hi) as u8) << 1) | (((v < lo) as u8) << 2) | (((v > hi) as u8) << 3)
    };
    let gain = move |u: f64, v: f64| -> f32 {
        if uniform {
            g0.max(0.0) as f32
        } else {
            (g0 + gu * u + gv * v).max(0.0) as f32
        }
    };

    canvas.for_rows(ya, yb, xb - xa, |y, row| {
        let yf = y as f64;
        // Tag coordinates of the pixel corners along the top and bottom edge of this pixel row.
        let n = xb - xa + 1;
        let mut top: Vec<(f64, f64, f64)> = Vec::with_capacity(n);
        let mut bot: Vec<(f64, f64, f64)> = Vec::with_capacity(n);
        for i in 0..n {
            let x = (xa + i) as f64 - 0.5;
            let a = hmul(&inv, x, yf - 0.5);
            let b = hmul(&inv, x, yf + 0.5);
            top.push((a[0] / a[2], a[1] / a[2], a[2]));
            bot.push((b[0] / b[2], b[1] / b[2], b[2]));
        }
        for x in xa..xb {
            let i = x - xa;
            let px = &mut row[x * ch..x * ch + ch];
            let corners = [top[i], top[i + 1], bot[i], bot[i + 1]];
            if corners.iter().all(|c| c.2 > 0.0) {
                let bits = corners.iter().fold(0xffu8, |acc, c| acc & outside_bits(c.0, c.1));
                if bits != 0 {
                    continue; // entirely off the sheet
                }
                let c0 = classify(corners[0].0, corners[0].1);
                if c0 >= 0 && corners[1..].iter().all(|c| classify(c.0, c.1) == c0) {
                    let g = if uniform {
                        gain(0.0, 0.0)
                    } else {
                        let q = hmul(&inv, x as f64, yf);
                        gain(q[0] / q[2], q[1] / q[2])
                    };
                    let val = (lut[c0 as usize] * g).clamp(0.0, 255.0);
                    for c in px.iter_mut().take(ch.min(3)) {
                        *c = (val + 0.5) as u8;
                    }
                    continue;
                }
            }
            // Supersample.
            let mut sum = 0.0f32;
            let mut cnt = 0u32;
            for &(ox, oy) in &offs {
                let (xs, ys) = (x as f64 + ox, yf + oy);
                let q = hmul(&inv, xs, ys);
                if !(q[2] > 0.0) {
                    continue;
                }
                let (u, v) = (q[0] / q[2], q[1] / q[2]);
                let cell = classify(u, v);
                if cell >= 0 {
                    sum += lut[cell as usize] * gain(u, v);
                    cnt += 1;
                } else if cell == -1 {
                    sum += white * gain(u, v);
                    cnt += 1;
                }
            }
            if cnt == 0 {
                continue;
            }
            let rest = kk - cnt as f32;
            for c in px.iter_mut().take(ch.min(3)) {
                *c = ((sum + *c as f32 * rest) / kk).clamp(0.0, 255.0).round() as u8;
            }
        }
    });
    Ok(())
}

/// The lattice generator for `n` samples: the integer nearest n/φ² that is coprime to n.
fn golden_generator(n: usize) -> usize {
    fn gcd(a: usize, b: usize) -> usize {
        if b == 0 {
            a
        } else {
            gcd(b, a % b)
        }
    }
    if n <= 2 {
        return 1;
    }
    let a0 = (n as f64 * 0.381_966_011_250_105_1).round() as usize;
    (0..n).flat_map(|d| [a0 + d, a0.saturating_sub(d)]).find(|&a| a > 0 && a < n && gcd(a, n) == 1).unwrap_or(1)
}

/// Warps `template` (gray, BGR or BGRA, any size) onto the image of the tag square under `h` (tag
/// square [0,1]² → image): upright (the template's top edge along the tag's TL→TR edge), filling the
/// square, by inverse mapping with bilinear interpolation; the quad's boundary pixels are blended by
/// their coverage (signed distance to the quad's edges), the whole by `alpha` (and the template's own
/// alpha channel when it has 4 channels). Only the quad's bounding box is touched. A template with more
/// than 2 texels per pixel is first area-averaged to about one texel per pixel (no aliasing).
///
/// Errors: a singular or non-finite `h`, a tag square that crosses the camera plane (its image is not a
/// bounded quad), alpha outside [0, 1], an empty template or one with 2 channels.
pub fn overlay(canvas: &mut Canvas, h: &Matrix3<f64>, template: &ImageView, alpha: f64) -> Result<()> {
    if !(0.0..=1.0).contains(&alpha) {
        return invalid(format!("alpha must be in [0, 1], got {alpha}"));
    }
    let (tw, th, tc) = (template.width, template.height, template.channels);
    if tw == 0 || th == 0 {
        return invalid(format!("template is empty ({tw}x{th})"));
    }
    if !matches!(tc, 1 | 3 | 4) {
        return invalid(format!("template must have 1, 3 or 4 channels, got {tc}"));
    }
    let (hn, inv) = prepare_homography(h)?;
    let mut quad = [[0.0; 2]; 4];
    for (q, (u, v)) in quad.iter_mut().zip([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]) {
        let p = hmul(&hn, u, v);
        if !(p[2] > 0.0) {
            return degenerate("the homography maps part of the tag square to infinity (it crosses the camera plane)");
        }
        *q = [p[0] / p[2], p[1] / p[2]];
    }
    if alpha == 0.0 || canvas.width == 0 || canvas.height == 0 {
        return Ok(());
    }
    let Some(hp) = HalfPlanes::new(&quad, &[]) else { return Ok(()) };
    let (w, ch) = (canvas.width, canvas.channels);
    let (y0, y1) = hp.rows(canvas.height);
    let (xa, xb) = span(hp.bbox[0] - 1.0, hp.bbox[2] + 1.0, w);
    if y0 >= y1 || xa >= xb {
        return Ok(()); // entirely outside the image
    }
    // Minification: bilinear sampling of a template much larger than the quad aliases (shimmers in
    // video). Above 2 texels per pixel, area-average the template down to about one texel per pixel
    // first. (The Python `Template` keeps a ready pyramid so this rarely runs per frame.)
    let quad_area = {
        let mut a = 0.0;
        for i in 0..4 {
            let (p, q) = (quad[i], quad[(i + 1) % 4]);
            a += p[0] * q[1] - p[1] * q[0];
        }
        (a * 0.5).abs()
    };
    let ratio = ((tw * th) as f64 / quad_area.max(1.0)).sqrt();
    let shrunk;
    let template = if ratio >= 2.0 && tw > 1 && th > 1 {
        // A power-of-two box filter when it divides the template (the common 2^n-sized case: one pass
        // of integer sums), else a general area resize to ~1 texel per pixel.
        let f = 1usize << (ratio.log2().floor() as u32).min(12);
        shrunk = if tw % f == 0 && th % f == 0 {
            super::filter::shrink_box(template, f)
        } else {
            let (nw, nh) = (((tw as f64 / ratio).ceil() as usize).max(1), ((th as f64 / ratio).ceil() as usize).max(1));
            super::filter::resize_area(template, nw, nh)?
        };
        shrunk.view()
    } else {
        *template
    };
    let (tw, th) = (template.width, template.height);
    // Inverse map pre-scaled to template pixel coordinates: sx = U/W, sy = V/W with the template's
    // pixel centres at integers (u = 0 is the left edge of texel 0, i.e. sx = -0.5).
    let (twf, thf) = (tw as f64, th as f64);
    let map = InvMap {
        u: [
            inv[(0, 0)] * twf - 0.5 * inv[(2, 0)],
            inv[(0, 1)] * twf - 0.5 * inv[(2, 1)],
            inv[(0, 2)] * twf - 0.5 * inv[(2, 2)],
        ],
        v: [
            inv[(1, 0)] * thf - 0.5 * inv[(2, 0)],
            inv[(1, 1)] * thf - 0.5 * inv[(2, 1)],
            inv[(1, 2)] * thf - 0.5 * inv[(2, 2)],
        ],
        w: [inv[(2, 0)], inv[(2, 1)], inv[(2, 2)]],
    };
    // Exactly the bytes the template view covers.
    let need = (th - 1) * template.stride + tw * tc;
    #[cfg(target_arch = "x86_64")]
    let avx2 = std::arch::is_x86_feature_detected!("avx2")
        && need + template.stride < (1 << 31)
        && tw < (1 << 15)
        && th < (1 << 15);
    #[cfg(not(target_arch = "x86_64"))]
    let avx2 = false;
    let tpl = Tpl { data: &template.data[..need], w: tw, h: th, stride: template.stride, avx2 };
    let tc = template.channels;
    let a256 = (alpha * 256.0).round() as u32;
    let rows = xb.saturating_sub(xa);
    macro_rules! run {
        ($tc:literal, $ch:literal) => {
            canvas.for_rows(y0, y1, rows, |y, row| overlay_row::<$tc, $ch>(row, y, w, &hp, &map, &tpl, a256))
        };
    }
    match (tc, ch) {
        (1, 1) => run!(1, 1),
        (1, 3) => run!(1, 3),
        (1, 4) => run!(1, 4),
        (3, 1) => run!(3, 1),
        (3, 3) => run!(3, 3),
        (3, 4) => run!(3, 4),
        (4, 1) => run!(4, 1),
        (4, 3) => run!(4, 3),
        _ => run!(4, 4),
    }
    Ok(())
}

/// The inverse homography as three rows (U, V, W) giving template coordinates sx = U/W, sy = V/W.
struct InvMap {
    u: [f64; 3],
    v: [f64; 3],
    w: [f64; 3],
}

impl InvMap {
    /// Template coordinates of image point (x, y) in 16.16 fixed point, clamped to a safe range.
    #[inline]
    fn fixed(&self, x: f64, y: f64) -> (i64, i64) {
        let r = 1.0 / (self.w[0] * x + self.w[1] * y + self.w[2]);
        let sx = (self.u[0] * x + self.u[1] * y + self.u[2]) * r;
        let sy = (self.v[0] * x + self.v[1] * y + self.v[2]) * r;
        const LIM: f64 = (1u64 << 40) as f64;
        ((sx * 65536.0).clamp(-LIM, LIM) as i64, (sy * 65536.0).clamp(-LIM, LIM) as i64)
    }
}

struct Tpl<'a> {
    data: &'a [u8],
    w: usize,
    h: usize,
    stride: usize,
    /// The AVX2 span kernel may run: the CPU has AVX2 and every byte offset and 16.16 coordinate of
    /// this template fits in an i32.
    avx2: bool,
}

#[cfg(target_arch = "x86_64")]
mod simd {
    //! AVX2 kernel for 8 fully covered pixels of an opaque BGR template on a BGR frame: the same
    //! arithmetic as the scalar `bilinear3` (8-bit weights, identical rounding), so results are
    //! bit-identical.
    use std::arch::x86_64::*;

    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn span8_bgr(td: &[u8], ts: usize, sx: i64, sy: i64, dsx: i64, dsy: i64, out: &mut [u8]) {
        debug_assert!(out.len() >= 24);
        let k = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        let cx = _mm256_add_epi32(_mm256_set1_epi32(sx as i32), _mm256_mullo_epi32(_mm256_set1_epi32(dsx as i32), k));
        let cy = _mm256_add_epi32(_mm256_set1_epi32(sy as i32), _mm256_mullo_epi32(_mm256_set1_epi32(dsy as i32), k));
        let x0 = _mm256_srai_epi32(cx, 16);
        let y0 = _mm256_srai_epi32(cy, 16);
        let m255 = _mm256_set1_epi32(255);
        let fx = _mm256_and_si256(_mm256_srli_epi32(cx, 8), m255);
        let fy = _mm256_and_si256(_mm256_srli_epi32(cy, 8), m255);
        let idx = _mm256_add_epi32(
            _mm256_mullo_epi32(y0, _mm256_set1_epi32(ts as i32)),
            _mm256_mullo_epi32(x0, _mm256_set1_epi32(3)),
        );
        let idx_b = _mm256_add_epi32(idx, _mm256_set1_epi32(ts as i32));
        let base = td.as_ptr() as *const i64;
        // Each 64-bit gather brings a horizontal texel pair: bytes 0-2 the left texel, 3-5 the right.
        let gather = |v: __m128i| _mm256_i32gather_epi64::<1>(base, v);
        let (i_lo, i_hi) = (_mm256_castsi256_si128(idx), _mm256_extracti128_si256::<1>(idx));
        let (b_lo, b_hi) = (_mm256_castsi256_si128(idx_b), _mm256_extracti128_si256::<1>(idx_b));
        let z = -128i8; // 0x80: shuffle in a zero byte
        let left = _mm256_setr_epi8(
            0, z, 1, z, 2, z, z, z, 8, z, 9, z, 10, z, z, z, 0, z, 1, z, 2, z, z, z, 8, z, 9, z, 10, z, z, z,
        );
        let right = _mm256_setr_epi8(
            3, z, 4, z, 5, z, z, z, 11, z, 12, z, 13, z, z, z, 3, z, 4, z, 5, z, z, z, 11, z, 12, z, 13, z, z, z,
        );
        // Weights of 4 pixels, each repeated in its four 16-bit lanes.
        let spread = |w: __m128i| {
            let v = _mm256_cvtepu32_epi64(w);
            let v = _mm256_or_si256(v, _mm256_slli_epi64::<16>(v));
            _mm256_or_si256(v, _mm256_slli_epi64::<32>(v))
        };
        let c256 = _mm256_set1_epi16(256);
        let c128 = _mm256_set1_epi16(128);
        let lerp = |a: __m256i, b: __m256i, wb: __m256i| {
            let wa = _mm256_sub_epi16(c256, wb);
            _mm256_srli_epi16::<8>(_mm256_add_epi16(
                _mm256_add_epi16(_mm256_mullo_epi16(a, wa), _mm256_mullo_epi16(b, wb)),
                c128,
            ))
        };
        let compact = _mm_setr_epi8(0, 1, 2, 4, 5, 6, 8, 9, 10, 12, 13, 14, z, z, z, z);
        for half in 0..2 {
            let (it, ib, wx, wy) = if half == 0 {
                (i_lo, b_lo, _mm256_castsi256_si128(fx), _mm256_castsi256_si128(fy))
            } else {
                (i_hi, b_hi, _mm256_extracti128_si256::<1>(fx), _mm256_extracti128_si256::<1>(fy))
            };
            let (t, b) = (gather(it), gather(ib));
            let wxs = spread(wx);
            let top = lerp(_mm256_shuffle_epi8(t, left), _mm256_shuffle_epi8(t, right), wxs);
            let bot = lerp(_mm256_shuffle_epi8(b, left), _mm256_shuffle_epi8(b, right), wxs);
            let v = lerp(top, bot, spread(wy)); // 4 pixels: [B G R 0] in 16-bit lanes
            let packed = _mm256_packus_epi16(v, v); // per 128-bit lane: 2 pixels as BGR0 bytes, twice
            let four = _mm256_castsi256_si128(_mm256_permute4x64_epi64::<0b1000>(packed)); // p0 p1 p2 p3
            let bgr = _mm_shuffle_epi8(four, compact); // 12 bytes BGR x 4
            let dst = out.as_mut_ptr().add(half * 12);
            _mm_storel_epi64(dst as *mut __m128i, bgr);
            let hi = _mm_cvtsi128_si32(_mm_srli_si128::<8>(bgr)) as u32;
            std::ptr::copy_nonoverlapping(hi.to_le_bytes().as_ptr(), dst.add(8), 4);
        }
    }
}

/// Pixels per span over which the inverse map is interpolated linearly between exact end points. The
/// deviation from the exact projective map inside a span is (SPAN²/8)·|s''| — below 0.01 texel for
/// tags viewed up to ~70° off-axis — and saves a division and most float work per pixel.
const SPAN: usize = 8;
const SPAN_SHIFT: u32 = 3;

/// Spreads the 3 low bytes of `w` into 16-bit lanes (B, G, R).
#[inline(always)]
fn spread3(w: u64) -> u64 {
    (w & 0xff) | ((w & 0xff00) << 8) | ((w & 0xff_0000) << 16)
}

/// Bilinear blend of two BGR texel pairs (`w0`: top-left then top-right texel in its low 6 bytes, `w1`:
/// the bottom pair) with 8-bit weights; channels come back in 16-bit lanes.
#[inline(always)]
fn bilinear3(w0: u64, w1: u64, fx: u64, fy: u64) -> u64 {
    const ROUND: u64 = 0x0080_0080_0080;
    const MASK: u64 = 0x00ff_00ff_00ff;
    let top = ((spread3(w0) * (256 - fx) + spread3(w0 >> 24) * fx + ROUND) >> 8) & MASK;
    let bot = ((spread3(w1) * (256 - fx) + spread3(w1 >> 24) * fx + ROUND) >> 8) & MASK;
    ((top * (256 - fy) + bot * fy + ROUND) >> 8) & MASK
}

/// One output row of [`overlay`]: template with `TC` channels onto a canvas with `CH` channels.
#[inline(always)]
fn overlay_row<const TC: usize, const CH: usize>(
    row: &mut [u8],
    y: usize,
    w: usize,
    hp: &HalfPlanes,
    map: &InvMap,
    tpl: &Tpl,
    a256: u32,
) {
    let yf = y as f64;
    let (a, b) = hp.row_range(yf, w);
    if a >= b {
        return;
    }
    // Pixels whose coverage is 1 (every edge at least half a pixel away).
    let (ia, ib) = hp.row_range_inset(yf, w, 1.0);
    let maxx = ((tpl.w - 1) as i64) << 16;
    let maxy = ((tpl.h - 1) as i64) << 16;
    let (tw, th, ts, td) = (tpl.w, tpl.h, tpl.stride, tpl.data);
    let mut x = a;
    let (mut sx, mut sy) = map.fixed(x as f64, yf);
    while x < b {
        let n = SPAN.min(b - x);
        let (ex, ey) = map.fixed((x + n) as f64, yf);
        // Per-pixel steps; a full span divides by a shift (an i64 division costs ~40 cycles).
        let (dsx, dsy) = if n == SPAN {
            ((ex - sx) >> SPAN_SHIFT, (ey - sy) >> SPAN_SHIFT)
        } else {
            let r = 1.0 / n as f64;
            (((ex - sx) as f64 * r) as i64, ((ey - sy) as f64 * r) as i64)
        };
        // Fast path for the common case — an opaque BGR template on a BGR(A) frame, a span of fully
        // covered pixels whose samples all have both bilinear neighbours inside the template: no
        // clamps, no edge cases, each pair of horizontal taps read as one unaligned u64.
        if TC == 3 && CH >= 3 && a256 >= 256 && x >= ia && x + n <= ib {
            let (lx, ly) = (sx + dsx * (n as i64 - 1), sy + dsy * (n as i64 - 1));
            let inside = |v: i64, m: i64| v >= 0 && v < m;
            if inside(sx, maxx) && inside(lx, maxx) && inside(sy, maxy) && inside(ly, maxy) {
                let far = (((sy.max(ly) >> 16) as usize) + 1) * ts + ((sx.max(lx) >> 16) as usize) * 3 + 8;
                if far <= td.len() {
                    #[cfg(target_arch = "x86_64")]
                    if CH == 3 && n == SPAN && tpl.avx2 {
                        let out = &mut row[x * 3..x * 3 + 24];
                        // SAFETY: AVX2 is present (checked at run time into `tpl.avx2`); every gathered
                        // 8-byte read ends at most at `far <= td.len()`; indices fit in i32 (checked
                        // when `tpl.avx2` was set).
                        unsafe { simd::span8_bgr(td, ts, sx, sy, dsx, dsy, out) };
                        x += n;
                        sx = ex;
                        sy = ey;
                        continue;
                    }
                    for k in 0..n {
                        let cx = sx + dsx * k as i64;
                        let cy = sy + dsy * k as i64;
                        let i00 = (cy >> 16) as usize * ts + (cx >> 16) as usize * 3;
                        let fx = ((cx >> 8) & 0xff) as u64;
                        let fy = ((cy >> 8) & 0xff) as u64;
                        let w0 = u64::from_le_bytes(td[i00..i00 + 8].try_into().unwrap());
                        let w1 = u64::from_le_bytes(td[i00 + ts..i00 + ts + 8].try_into().unwrap());
                        let v = bilinear3(w0, w1, fx, fy);
                        let px = &mut row[(x + k) * CH..(x + k) * CH + 3];
                        px[0] = v as u8;
                        px[1] = (v >> 16) as u8;
                        px[2] = (v >> 32) as u8;
                    }
                    x += n;
                    sx = ex;
                    sy = ey;
                    continue;
                }
            }
        }
        for k in 0..n {
            let xi = x + k;
            let mut alpha = a256;
            if !(xi >= ia && xi < ib) {
                let cov = hp.coverage(xi as f64, yf);
                alpha = (cov * a256 as f32 + 0.5) as u32;
            }
            if alpha > 0 {
                let cx = (sx + dsx * k as i64).clamp(0, maxx);
                let cy = (sy + dsy * k as i64).clamp(0, maxy);
                let (x0, y0) = ((cx >> 16) as usize, (cy >> 16) as usize);
                let fx = ((cx >> 8) & 0xff) as u32;
                let fy = ((cy >> 8) & 0xff) as u32;
                let dx1 = if x0 + 1 < tw { TC } else { 0 };
                let dy1 = if y0 + 1 < th { ts } else { 0 };
                let i00 = y0 * ts + x0 * TC;
                let t0 = &td[i00..i00 + dx1 + TC];
                let t1 = &td[i00 + dy1..i00 + dy1 + dx1 + TC];
                // Bilinear in 8-bit fixed point. 3 or 4 channels go through SWAR: one u64 holds the
                // channels in 16-bit lanes, so each lerp is two multiplies for all channels (a lane
                // never exceeds 255 * 256 + 128 < 2^16, so no carries cross lanes).
                let mut texel = [0u32; 4];
                if TC >= 3 {
                    const ROUND: u64 = 0x0080_0080_0080_0080;
                    const MASK: u64 = 0x00ff_00ff_00ff_00ff;
                    let load = |t: &[u8], o: usize| -> u64 {
                        let mut v = t[o] as u64 | (t[o + 1] as u64) << 16 | (t[o + 2] as u64) << 32;
                        if TC == 4 {
                            v |= (t[o + 3] as u64) << 48;
                        }
                        v
                    };
                    let (fx, fy) = (fx as u64, fy as u64);
                    let top = ((load(t0, 0) * (256 - fx) + load(t0, dx1) * fx + ROUND) >> 8) & MASK;
                    let bot = ((load(t1, 0) * (256 - fx) + load(t1, dx1) * fx + ROUND) >> 8) & MASK;
                    let v = ((top * (256 - fy) + bot * fy + ROUND) >> 8) & MASK;
                    texel = [(v & 0xff) as u32, ((v >> 16) & 0xff) as u32, ((v >> 32) & 0xff) as u32, (v >> 48) as u32];
                } else {
                    let top = t0[0] as u32 * (256 - fx) + t0[dx1] as u32 * fx;
                    let bot = t1[0] as u32 * (256 - fx) + t1[dx1] as u32 * fx;
                    texel[0] = (top * (256 - fy) + bot * fy + 32768) >> 16;
                }
                let tap = |c: usize| -> u32 { texel[c] };
                if TC == 4 {
                    alpha = (alpha * tap(3) + 127) / 255;
                }
                if alpha > 0 {
                    let px = &mut row[xi * CH..xi * CH + CH];
                    let mut put = |c: usize, val: u32| {
                        if alpha >= 256 {
                            px[c] = val as u8;
                        } else {
                            let d = px[c] as i32;
                            px[c] = (d + (((val as i32 - d) * alpha as i32 + 128) >> 8)) as u8;
                        }
                    };
                    if TC == 1 {
                        let g = tap(0);
                        put(0, g);
                        if CH > 1 {
                            put(1, g);
                            put(2, g);
                        }
                    } else if CH == 1 {
                        put(0, (1868 * tap(0) + 9617 * tap(1) + 4899 * tap(2) + 8192) >> 14);
                    } else {
                        put(0, tap(0));
                        put(1, tap(1));
                        put(2, tap(2));
                    }
                }
            }
        }
        x += n;
        sx = ex;
        sy = ey;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::tag;

    fn scale_h(s: f64, tx: f64, ty: f64) -> Matrix3<f64> {
        Matrix3::new(s, 0.0, tx, 0.0, s, ty, 0.0, 0.0, 1.0)
    }

    fn tag_cells(id: u32) -> Vec<u8> {
        let p = tag::pattern(id).unwrap();
        p.iter().flat_map(|r| r.iter().map(|&b| if b { 255 } else { 0 })).collect()
    }

    #[test]
    fn pattern_mean_equals_analytic_coverage() {
        // White tag ID 5 rendered at side 37.3 px at a subpixel offset on black, no margin: the sum of
        // intensities / 255 is the white area exactly (up to rounding and supersampling of edge pixels).
        let (w, h) = (64, 64);
        let cells = tag_cells(5);
        let white_cells = cells.iter().filter(|&&c| c == 255).count() as f64;
        let side = 37.3;
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let st = PatternStyle { supersample: 8, ..Default::default() };
        render_pattern(&mut c, &scale_h(side, 10.27, 11.61), &cells, 8, 8, &st).unwrap();
        let area: f64 = d.iter().map(|&v| v as f64).sum::<f64>() / 255.0;
        let want = white_cells * (side / 8.0).powi(2);
        assert!((area - want).abs() / want < 0.005, "{area} vs {want}");
        // Invert: black on white paper with margin: dark area = black cells.
        let mut d = vec![255u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let st = PatternStyle { supersample: 8, margin: 0.1, ..Default::default() };
        render_pattern(&mut c, &scale_h(side, 10.27, 11.61), &cells, 8, 8, &st).unwrap();
        let dark: f64 = d.iter().map(|&v| 255.0 - v as f64).sum::<f64>() / 255.0;
        let want = (64.0 - white_cells) * (side / 8.0).powi(2);
        assert!((dark - want).abs() / want < 0.005, "{dark} vs {want}");
    }

    #[test]
    fn lattice_generators_are_coprime_and_golden() {
        assert_eq!(golden_generator(16), 7);
        assert_eq!(golden_generator(64), 25);
        for n in 1..=256 {
            let a = golden_generator(n);
            let mut ys: Vec<usize> = (0..n).map(|i| (i * a) % n).collect();
            ys.sort();
            assert_eq!(ys, (0..n).collect::<Vec<_>>(), "n = {n}");
        }
    }

    #[test]
    fn edge_coverage_is_quantised_to_one_over_k_squared() {
        // A black square over x in [10.3, 30.3]: pixel 10 is 20% covered, pixel 30 80%.
        let (w, h) = (40, 40);
        for k in [4usize, 8] {
            let mut d = vec![255u8; w * h];
            let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
            let st = PatternStyle { supersample: k, ..Default::default() };
            render_pattern(&mut c, &scale_h(20.0, 10.3, 10.3), &[0], 1, 1, &st).unwrap();
            let cov = |x: usize| (255.0 - d[20 * w + x] as f64) / 255.0;
            let tol = 0.5 / (k * k) as f64 + 0.003;
            assert!((cov(10) - 0.2).abs() <= tol, "k={k}: {}", cov(10));
            assert!((cov(30) - 0.8).abs() <= tol, "k={k}: {}", cov(30));
            assert_eq!(cov(20), 1.0);
        }
    }

    #[test]
    fn pixel_aligned_render_is_exact() {
        // 8 px cells starting at the pixel boundary -0.5: every pixel is inside one cell.
        let (w, h) = (64, 64);
        let cells = tag_cells(9);
        let mut d = vec![77u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        render_pattern(&mut c, &scale_h(64.0, -0.5, -0.5), &cells, 8, 8, &PatternStyle::default()).unwrap();
        for y in 0..h {
            for x in 0..w {
                let want = cells[(y / 8) * 8 + x / 8];
                assert_eq!(&d[(y * w + x) * 3..(y * w + x) * 3 + 3], &[want; 3]);
            }
        }
    }

    #[test]
    fn margin_gain_and_untouched_outside() {
        let (w, h) = (60, 60);
        let cells = vec![0u8; 4];
        let mut d = vec![30u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let st = PatternStyle { margin: 0.25, gain: [0.5, 0.5, 0.0], ..Default::default() };
        render_pattern(&mut c, &scale_h(20.0, 19.5, 19.5), &cells, 2, 2, &st).unwrap();
        // Paper margin spans [14.5, 44.5]; outside untouched.
        assert_eq!(d[5 * w + 5], 30);
        assert_eq!(d[30 * w + 50], 30);
        // Paper on the left (u ≈ -0.2: gain 0.4) vs right (u ≈ 1.2: gain 1.1 → clamps at 255).
        assert_eq!(d[30 * w + 16], (255.0f64 * (0.5 + 0.5 * (-0.175))).round() as u8);
        assert_eq!(d[30 * w + 43], 255);
        assert_eq!(d[30 * w + 30], 0);
    }

    #[test]
    fn degenerate_and_off_image_geometry() {
        let (w, h) = (40, 30);
        let cells = tag_cells(0);
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        let st = PatternStyle::default();
        assert!(render_pattern(&mut c, &Matrix3::zeros(), &cells, 8, 8, &st).is_err());
        assert!(render_pattern(&mut c, &scale_h(10.0, 0.0, 0.0), &cells, 8, 7, &st).is_err());
        assert!(render_pattern(
            &mut c,
            &scale_h(10.0, 0.0, 0.0),
            &cells,
            8,
            8,
            &PatternStyle { supersample: 0, ..st.clone() }
        )
        .is_err());
        // Far off the image, huge, and crossing the horizon: fine, no panic.
        render_pattern(&mut c, &scale_h(10.0, 1e9, -1e9), &cells, 8, 8, &st).unwrap();
        render_pattern(&mut c, &scale_h(1e7, -5e6, -5e6), &cells, 8, 8, &st).unwrap();
        let horizon = Matrix3::new(30.0, 0.0, 5.0, 0.0, 30.0, 5.0, 0.0, 1.5, -0.4);
        render_pattern(&mut c, &horizon, &cells, 8, 8, &PatternStyle { supersample: 2, ..st.clone() }).unwrap();
        let tpl = vec![200u8; 16];
        let tv = ImageView::gray(&tpl, 4, 4).unwrap();
        assert!(overlay(&mut c, &horizon, &tv, 1.0).is_err());
        assert!(overlay(&mut c, &Matrix3::zeros(), &tv, 1.0).is_err());
        assert!(overlay(&mut c, &scale_h(10.0, 0.0, 0.0), &tv, 2.0).is_err());
        overlay(&mut c, &scale_h(1e8, -1e7, -1e7), &tv, 1.0).unwrap();
        overlay(&mut c, &scale_h(10.0, -1e12, 0.0), &tv, 1.0).unwrap();
    }

    #[test]
    fn overlay_constant_template() {
        let (w, h) = (80, 60);
        let tpl: Vec<u8> = (0..5 * 7).flat_map(|_| [10u8, 120, 250]).collect();
        let tv = ImageView::new(&tpl, 5, 7, 15, 3).unwrap();
        let mut d = vec![0u8; w * h * 3];
        let mut c = Canvas::contiguous(&mut d, w, h, 3).unwrap();
        // A perspective quad.
        let hm = Matrix3::new(40.0, 5.0, 20.0, -3.0, 35.0, 10.0, 0.002, 0.003, 1.0);
        overlay(&mut c, &hm, &tv, 1.0).unwrap();
        let centre = hmul(&hm, 0.5, 0.5);
        let (cx, cy) = ((centre[0] / centre[2]).round() as usize, (centre[1] / centre[2]).round() as usize);
        assert_eq!(&d[(cy * w + cx) * 3..(cy * w + cx) * 3 + 3], &[10, 120, 250]);
        // Every pixel is a blend of the constant and black: channel ratios fixed; some are partial.
        let mut partial = 0;
        let mut covered = 0.0;
        for p in d.chunks(3) {
            if p[2] > 0 && p[2] < 250 {
                partial += 1;
                assert!((p[1] as f64 - p[2] as f64 * 120.0 / 250.0).abs() <= 1.0, "{p:?}");
            }
            covered += p[2] as f64 / 250.0;
        }
        assert!(partial > 20);
        // Covered area = the quad's area.
        let q: Vec<[f64; 2]> = [(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]
            .iter()
            .map(|&(u, v)| {
                let p = hmul(&hm, u, v);
                [p[0] / p[2], p[1] / p[2]]
            })
            .collect();
        let area: f64 =
            (0..4).map(|i| q[i][0] * q[(i + 1) % 4][1] - q[i][1] * q[(i + 1) % 4][0]).sum::<f64>().abs() / 2.0;
        assert!((covered - area).abs() < 2.0, "{covered} vs {area}");
    }

    #[test]
    fn minified_template_is_area_averaged() {
        // A 1-texel checkerboard of 256x256 onto a 32 px square: without prefiltering the result would
        // be a moiré of 0s and 255s; with it every interior pixel is close to the mean, 127.5.
        let tpl: Vec<u8> = (0..256 * 256).map(|i| if (i % 256 + i / 256) % 2 == 0 { 0 } else { 255 }).collect();
        let tv = ImageView::gray(&tpl, 256, 256).unwrap();
        let (w, h) = (48, 48);
        let mut d = vec![0u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        overlay(&mut c, &Matrix3::new(32.0, 3.0, 7.3, -2.0, 31.0, 8.1, 0.0, 0.0, 1.0), &tv, 1.0).unwrap();
        for y in 14..30 {
            for x in 14..30 {
                assert!((d[y * w + x] as i32 - 128).abs() <= 3, "({x},{y}) = {}", d[y * w + x]);
            }
        }
    }

    #[test]
    fn fast_and_general_paths_agree() {
        // A BGR template through the fast span path vs the same through the general path (a BGRA
        // template with opaque alpha takes the general one): identical pixels.
        let (tw, th) = (37, 23);
        let bgr: Vec<u8> = (0..tw * th * 3).map(|i| (i * 53 % 256) as u8).collect();
        let bgra: Vec<u8> = bgr.chunks(3).flat_map(|p| [p[0], p[1], p[2], 255]).collect();
        let hm = Matrix3::new(52.0, 7.0, 9.3, -4.0, 47.0, 8.1, 0.001, -0.002, 1.0);
        let (w, h) = (80, 70);
        let mut a = vec![0u8; w * h * 3];
        let mut b = vec![0u8; w * h * 3];
        overlay(
            &mut Canvas::contiguous(&mut a, w, h, 3).unwrap(),
            &hm,
            &ImageView::new(&bgr, tw, th, tw * 3, 3).unwrap(),
            1.0,
        )
        .unwrap();
        overlay(
            &mut Canvas::contiguous(&mut b, w, h, 3).unwrap(),
            &hm,
            &ImageView::new(&bgra, tw, th, tw * 4, 4).unwrap(),
            1.0,
        )
        .unwrap();
        assert_eq!(a, b);
        assert!(a.iter().filter(|&&v| v > 0).count() > 1000);
    }

    #[test]
    fn overlay_is_upright_and_interpolates() {
        // A 2x2 template: top-left 0, top-right 100, bottom 200 / 200; on an axis-aligned 40 px square.
        let tpl = [0u8, 100, 200, 200];
        let tv = ImageView::gray(&tpl, 2, 2).unwrap();
        let (w, h) = (60, 60);
        let mut d = vec![255u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        overlay(&mut c, &scale_h(40.0, 9.5, 9.5), &tv, 1.0).unwrap();
        // Template pixel centres are at u = 0.25, 0.75 → image x = 19.5, 39.5.
        assert_eq!(d[12 * w + 12], 0);
        assert_eq!(d[12 * w + 47], 100);
        assert_eq!(d[47 * w + 12], 200);
        // Halfway between the top two texel centres (x = 29.5 → between pixels 29 and 30).
        let mid = (d[12 * w + 29] as f64 + d[12 * w + 30] as f64) / 2.0;
        assert!((mid - 50.0).abs() <= 1.0, "{mid}");
        // Outside untouched; half-alpha blends.
        assert_eq!(d[5 * w + 5], 255);
        let mut d = vec![255u8; w * h];
        let mut c = Canvas::contiguous(&mut d, w, h, 1).unwrap();
        overlay(&mut c, &scale_h(40.0, 9.5, 9.5), &tv, 0.5).unwrap();
        assert_eq!(d[12 * w + 12], 128);
    }
}
