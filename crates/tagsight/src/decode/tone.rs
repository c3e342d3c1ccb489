//! The tone-free image-formation model (step 10): could a black ID cell be hidden in what the checks
//! read as a certain tag? Every hypothesis is rendered blurred and compared with the image through the
//! best monotone tone response, whatever its shape.
//!
//! Model: the image at tag point (x, y) (in cells from the tag's top-left corner) is `T(L_H(x, y)) +
//! noise`, where `L_H` is the pattern of hypothesis H (1 white, 0 black; white paper outside the tag)
//! blurred by a Gaussian with standard deviations σx, σy along the tag's axes (defocus, and motion
//! blur where it runs along an axis) or by the same spread with the axes correlated, a narrower
//! Gaussian along a straight streak (motion blur along a diagonal), and `T` is any non-decreasing
//! function: gain, clipping at either end, gamma, an S-curve after blur. The checks cannot see through
//! a steep S-curve applied after blur: it pushes the border's lifts back to black, so the image looks
//! sharp, while a blurred lone black ID cell, lifted past the curve's midpoint, comes out white. Its
//! trace is in the geometry instead: the rounded corners of the white interior, the shrunken black
//! orientation corners, a faint shadow where the cell was. Under this model they are evidence: a sharp
//! ID 15 cannot produce them, a blurred ID 15 with an S-curve produces some, and the true ID with the
//! same blur produces all.
//!
//! `T` is fitted by isotonic regression (pool-adjacent-violators on the samples binned by `L`); the
//! blur and a shift of the quad's edges (blur and a tone curve move the edges the corners were fitted
//! to: on a 37 px S-curve render the quad found was 5% small) by a search over grids, once under the
//! reading and once under its best alternative. A hypothesis's score is its profile log-likelihood
//! under Gaussian noise of unknown level, `−(n/2)·ln(SSE/n + σ0²)`, as in the likelihood reading.
//!
//! On by default (`DecodeParams::tau_certain` = 20 nats), where the tag's corners show a blur a cell
//! could hide in ([`corner_blur`] above `DecodeParams::min_corner_blur` = 0.2 cell: a monotone tone
//! curve keeps the image's level sets, so the corners' bend is the blur's whatever the curve). It
//! leaves none of the 25 wrong certain IDs the checks made on the stress sets (25,000 renders; the
//! last, a diagonal streak at the image's edge, needed the streak and the samples inside the image
//! under every shift) and keeps 373 of `Tag0.mp4`'s 375 certain readings; about one
//! sample per pixel of the cell (4 to 6 per cell), where 4 on every tag had made 63 of Tag0's readings
//! unsure. See docs/detect.md, step 10.

use super::*;

/// Samples per cell along each axis: about one per pixel of the cell, from 4 to 6. Two resolve too little
/// of the geometry: on Tag0 a blur of a cell and a step-like tone response then fit a sharp tag with one
/// black ID cell as well as the truth; 4 on every tag made 63 of Tag0's 375 certain readings unsure, 6
/// on its cells of 11-25 px 5 (finer than a pixel adds only interpolation). The samples cover the tag
/// and half a cell of paper around it (without the paper and the outer half of the border, margins on
/// Tag0 fell from a median of 55 nats to 47 and their 10th percentile from 29 to 3): (GRID + 1) x per
/// positions per axis.
const PER_CELL: (usize, usize) = (4, 6);
/// The blur standard deviations searched, per axis (cells).
const SIGMAS: [f64; 7] = [0.08, 0.2, 0.33, 0.5, 0.7, 0.95, 1.3];
/// The shifts of the quad's edges searched (cells; positive: the tag is smaller than the quad found).
const DELTAS: [f64; 9] = [-0.4, -0.3, -0.2, -0.1, 0.0, 0.1, 0.2, 0.3, 0.4];
/// The correlations between the blur's spread along the two axes searched (either sign): a streak
/// across the axes (motion blur along a diagonal), which a Gaussian along each axis cannot follow.
/// On the S-curve render that needed it (17 px of motion blur at 38° on a 76 px tag), 0.5, 0.8 and
/// 0.95 with points 0.15 cell apart and these two with points 0.25 cell apart gave the same verdict
/// (the truth by 290 and 316 nats).
const STREAKS: [f64; 2] = [0.6, 0.9];
/// The spacing of a streak's points (cells): about the samples' (4 to 6 a cell).
const STREAK_STEP: f64 = 0.25;
/// Hypotheses further than this (nats) below the reading under its own registration are not
/// registered again (see `tone_free_ll`, step 3): twice the largest bias a registration was seen to give.
const REGISTRATION_BIAS: f64 = 110.0;
/// Bins of `L` for the isotonic fit (64 were too coarse: under a steep tone curve the spread of `T`
/// within a bin doubled a 37 px tag's SSE and hid the difference between two IDs).
const BINS: usize = 512;

/// Sample position `i` along an axis, in cells from the tag's top-left corner.
fn pos(i: usize, per: usize) -> f64 {
    -0.5 + (i as f64 + 0.5) / per as f64
}

/// Φ, the standard normal distribution function (Abramowitz and Stegun 7.1.26 for erf; error below
/// 1.5e-7).
fn phi(x: f64) -> f64 {
    let z = x.abs() / std::f64::consts::SQRT_2;
    let t = 1.0 / (1.0 + 0.327_591_1 * z);
    let poly =
        t * (0.254_829_592 + t * (-0.284_496_736 + t * (1.421_413_741 + t * (-1.453_152_027 + t * 1.061_405_429))));
    let erf = 1.0 - poly * (-z * z).exp();
    if x >= 0.0 {
        0.5 * (1.0 + erf)
    } else {
        0.5 * (1.0 - erf)
    }
}

/// The fraction of a 1-D Gaussian of standard deviation `s` centred at each sample position moved by
/// `t` cells that falls in cell `c` (`[c, c + 1]`), for every position and cell.
fn weights(s: f64, per: usize, t: f64) -> Vec<[f64; GRID]> {
    let mut w = vec![[0.0; GRID]; (GRID + 1) * per];
    for (i, row) in w.iter_mut().enumerate() {
        let x = pos(i, per) + t;
        for (c, v) in row.iter_mut().enumerate() {
            *v = phi((x - c as f64) / s) - phi((x - c as f64 - 1.0) / s);
        }
    }
    w
}

/// The least sum of squares of `o` about a non-decreasing function of `l` (both in 0..1): the
/// samples binned by `l`, then pool-adjacent-violators on the bins' means, weighted by their counts.
#[cfg(test)]
fn isotonic_sse(l: &[f64], o: &[f64]) -> f64 {
    isotonic_sse_of(l.iter().copied().zip(o.iter().copied()))
}

/// [`isotonic_sse`] of the pairs `(l, o)` as they come (no buffer: the fit runs some 450 times a tag).
fn isotonic_sse_of(pairs: impl Iterator<Item = (f64, f64)>) -> f64 {
    let mut n = [0.0f64; BINS];
    let mut s = [0.0f64; BINS];
    let mut ss = 0.0;
    for (li, oi) in pairs {
        let b = ((li * BINS as f64) as usize).min(BINS - 1);
        n[b] += 1.0;
        s[b] += oi;
        ss += oi * oi;
    }
    // Blocks of pooled bins: (count, sum). The fitted value of a block is its mean, and
    // SSE = Σo² − Σ_blocks sum²/count.
    let mut blocks = [(0.0f64, 0.0f64); BINS];
    let mut len = 0;
    for b in 0..BINS {
        if n[b] == 0.0 {
            continue;
        }
        let (mut cn, mut cs) = (n[b], s[b]);
        while len > 0 {
            let (pn, ps) = blocks[len - 1];
            // (Means compared without dividing: both counts are positive.)
            if ps * cn <= cs * pn {
                break;
            }
            cn += pn;
            cs += ps;
            len -= 1;
        }
        blocks[len] = (cn, cs);
        len += 1;
    }
    (ss - blocks[..len].iter().map(|&(cn, cs)| cs * cs / cn).sum::<f64>()).max(0.0)
}

/// A cell's size in the image (px): the quad's mean side over the grid.
fn cell_px(corners: &[[f64; 2]; 4]) -> f64 {
    crate::track::quad_size(corners) / GRID as f64
}

/// The blur before the tone response, in cells, as the tag's outer corners show it: the largest, over
/// the four corners, of how far inside the corner of its two edges the image's level set bends away
/// along the bisector.
///
/// A monotone tone response keeps the image's level sets, so their shape is the blur's whatever the
/// curve. At a right-angled corner blurred by a Gaussian of σ, the level set through a straight edge's
/// line (any level from 0.16 to 0.84) cuts the bisector 0.5σ–1.05σ inside the lines' corner; a sharp
/// corner, 0. The level used is halfway between the paper a cell outside each edge and the border a cell
/// inside it; each edge's crossing of it is the median of five profiles along its normal, 0.9–1.3 cells
/// from the corner, so the measure is relative to where the edges' own level lines run, not to where the
/// corners were fitted. `None` when no corner could be measured (covered, outside the image).
pub(crate) fn corner_blur(img: &ImageView, corners: &[[f64; 2]; 4], unknown: &Unknown) -> Option<f64> {
    type V = [f64; 2];
    let (add, sc) = (|a: V, b: V| [a[0] + b[0], a[1] + b[1]], |a: V, k: f64| [a[0] * k, a[1] * k]);
    let dot = |a: V, b: V| a[0] * b[0] + a[1] * b[1];
    let unit = |a: V| {
        let n = dot(a, a).sqrt();
        [a[0] / n, a[1] / n]
    };
    let cell = cell_px(corners);
    if !(cell > 1.0) {
        return None;
    }
    let value = |p: V| sample_bilinear(img, p[0], p[1]);
    let median = |mut v: Vec<f64>| -> Option<f64> {
        if v.is_empty() {
            return None;
        }
        v.sort_unstable_by(f64::total_cmp);
        Some(v[v.len() / 2])
    };
    // Where the image first falls below `lv` going from `p + lo·d` towards `p + hi·d` (0.1 px steps).
    let crossing = |p: V, d: V, lo: f64, hi: f64, lv: f64| -> Option<f64> {
        let n = ((hi - lo) / 0.1) as usize;
        let mut prev = value(add(p, sc(d, lo)))?;
        if prev < lv {
            return None;
        }
        for k in 1..=n {
            let s = lo + k as f64 * 0.1;
            let v = value(add(p, sc(d, s)))?;
            if v < lv {
                return Some(s - 0.1 + 0.1 * (prev - lv) / (prev - v));
            }
            prev = v;
        }
        None
    };
    // The cells at each corner (image order: corner 0 at cell (0, 0), 1 at (0, 7), 2 at (7, 7), 3 at (7, 0)).
    let at = [(0, 0), (0, 7), (7, 7), (7, 0)];
    let mut worst: Option<f64> = None;
    for i in 0..4 {
        let (r0, c0) = at[i];
        if (-1..=1).any(|dr| (-1..=1).any(|dc| unknown.has(r0 + dr, c0 + dc))) {
            continue;
        }
        let p = corners[i];
        let e1 = unit(add(corners[(i + 1) % 4], sc(p, -1.0)));
        let e2 = unit(add(corners[(i + 3) % 4], sc(p, -1.0)));
        let b = unit(add(e1, e2));
        let n1 = unit(add(b, sc(e1, -dot(b, e1))));
        let n2 = unit(add(b, sc(e2, -dot(b, e2))));
        let along = |k: usize| (0.75 + 0.125 * k as f64) * cell;
        let level = |depth: f64| {
            let v: Vec<f64> = [(e1, n1), (e2, n2)]
                .iter()
                .flat_map(|&(e, n)| (0..5).filter_map(move |k| value(add(add(p, sc(e, along(k))), sc(n, depth)))))
                .collect();
            median(v)
        };
        let (Some(white), Some(black)) = (level(-cell), level(cell)) else { continue };
        if white - black < 10.0 {
            continue;
        }
        let lv = 0.5 * (white + black);
        let offset = |e: V, n: V| {
            let v: Vec<f64> = (0..5)
                .filter_map(|k| crossing(add(p, sc(e, (0.9 + 0.1 * k as f64) * cell)), n, -cell, 1.2 * cell, lv))
                .collect();
            median(v)
        };
        let (Some(o1), Some(o2), Some(t)) = (offset(e1, n1), offset(e2, n2), crossing(p, b, -cell, 1.8 * cell, lv))
        else {
            continue;
        };
        // Where the two level lines n1·q = o1, n2·q = o2 meet, along the bisector.
        let det = n1[0] * n2[1] - n1[1] * n2[0];
        if det.abs() < 1e-6 {
            continue;
        }
        let q = [(o1 * n2[1] - o2 * n1[1]) / det, (n1[0] * o2 - n2[0] * o1) / det];
        let bend = (t - dot(q, b)) / cell;
        worst = Some(worst.map_or(bend, |w: f64| w.max(bend)));
    }
    worst
}

/// Under the tone-free model, the log-likelihood (nats) of every ID at rotation `k` (quarter turns
/// clockwise, as [`Decoded::rotation`]) relative to the ID `id` (0 for it; −∞ for IDs not tried), for
/// the IDs in `alternatives` (a bit per ID). The quad's corners are in image order, clockwise on
/// screen, as the checks read them. Samples outside the image under any of the quad's shifts searched
/// are left out. `None` when more than half are (a tag at the image's edge then stays as the checks
/// read it), or the samples show too little contrast.
pub(crate) fn tone_free_ll(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    k: usize,
    id: u32,
    alternatives: u32,
    params: &DecodeParams,
    unknown: &Unknown,
) -> Option<[f64; tag::NUM_IDS as usize]> {
    let h = square_to_quad(corners)?;
    let g = GRID as f64;
    let per = (cell_px(corners).round() as usize).clamp(PER_CELL.0, PER_CELL.1);
    let n_axis = (GRID + 1) * per;
    let pos = |i: usize| pos(i, per);
    let wt = |s: f64| weights(s, per, 0.0);
    // The image at sample (j, i) with the quad's outer edges moved inwards by (dx, dy) cells (outwards
    // when negative): blur and a tone curve move the edges the corners were fitted to.
    let seen = |j: usize, i: usize, dx: f64, dy: f64| -> Option<f64> {
        let x = 0.5 * g + (pos(i) - 0.5 * g) * (1.0 - 2.0 * dx / g);
        let y = 0.5 * g + (pos(j) - 0.5 * g) * (1.0 - 2.0 * dy / g);
        let p = apply(&h, [x / g, y / g])?;
        sample_bilinear(img, p[0], p[1])
    };
    // The sample positions (by index), those in unknown cells left out, and those outside the image
    // under any of the shifts searched: not seen, left out like a cell under an occluder. Every shift
    // and every hypothesis is then scored on the same samples (a sample is inside under every shift
    // when it is under the four extreme ones: as (dx, dy) ranges over their rectangle it ranges over a
    // convex quad in the image, whose corners those are). Kept only where they were inside unshifted, a
    // tag near the image's edge could not be registered larger than its quad: on an S-curve render
    // whose quad was 0.3 cell small and 4 px from the edge, every outward shift was refused, and the tag
    // read 12 instead of 4 by 232 nats.
    let (d_lo, d_hi) = (DELTAS[0], DELTAS[DELTAS.len() - 1]);
    let idx: Vec<(usize, usize)> = (0..n_axis * n_axis)
        .map(|q| (q / n_axis, q % n_axis))
        .filter(|&(j, i)| !unknown.has(pos(j).floor() as i32, pos(i).floor() as i32))
        .filter(|&(j, i)| {
            [(d_lo, d_lo), (d_lo, d_hi), (d_hi, d_lo), (d_hi, d_hi)].iter().all(|&(a, b)| seen(j, i, a, b).is_some())
        })
        .collect();
    if idx.len() < n_axis * n_axis / 2 {
        return None;
    }
    let observe = |dx: f64, dy: f64| -> Option<Vec<f64>> { idx.iter().map(|&(j, i)| seen(j, i, dx, dy)).collect() };
    let raw = observe(0.0, 0.0)?;
    let lo = raw.iter().copied().fold(f64::INFINITY, f64::min);
    let hi = raw.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if hi - lo < params.min_contrast {
        return None;
    }
    let norm = |v: Vec<f64>| -> Vec<f64> { v.into_iter().map(|o| (o - lo) / (hi - lo)).collect() };
    let n = idx.len() as f64;
    // The black cells common to every ID at rotation k (border, black orientation corners), and each
    // hypothesis's black ID cells, in image order.
    let white = tag::rotate_cw(&tag::pattern(15).expect("id in range"), k);
    let ids: Vec<u32> = (0..tag::NUM_IDS).filter(|&x| x == id || alternatives >> x & 1 == 1).collect();
    let up = |x: u32| tag::rotate_cw(&tag::pattern(x).expect("id in range"), k);
    let black_id_cells: Vec<Vec<(usize, usize)>> = ids
        .iter()
        .map(|&x| {
            let p = up(x);
            ID_CELLS.iter().copied().filter(|&(r, c)| !p[r][c]).collect()
        })
        .collect();
    let wts: Vec<Vec<[f64; GRID]>> = SIGMAS.iter().map(|&s| wt(s)).collect();
    // L of the all-white-ID pattern (1 minus the blurred black cells) for blur (σx, σy) = (SIGMAS[a],
    // SIGMAS[b]).
    type W = [[f64; GRID]];
    let base_for = |wx: &W, wy: &W| -> Vec<f64> {
        let mut rows = vec![[0.0; GRID]; n_axis];
        for (i, ri) in rows.iter_mut().enumerate() {
            for (r, v) in ri.iter_mut().enumerate() {
                *v = (0..GRID).filter(|&c| !white[r][c]).map(|c| wx[i][c]).sum();
            }
        }
        idx.iter().map(|&(j, i)| 1.0 - (0..GRID).map(|r| wy[j][r] * rows[i][r]).sum::<f64>()).collect()
    };
    // The SSE of hypothesis h_i (an index into `ids`) against observation `obs` at blur (wx, wy).
    let sse_for = |wx: &W, wy: &W, base: &[f64], h_i: usize, obs: &[f64]| {
        let cells = &black_id_cells[h_i];
        let l = base
            .iter()
            .zip(&idx)
            .map(|(&b, &(j, i))| (b - cells.iter().map(|&(r, c)| wy[j][r] * wx[i][c]).sum::<f64>()).clamp(0.0, 1.0));
        isotonic_sse_of(l.zip(obs.iter().copied()))
    };
    // L of the all-white-ID pattern and of each ID cell alone (in `tag::ID_CELLS` order) under a blur
    // whose spread along the tag's axes is (sx, sy) and whose axes are correlated by ±rho: a Gaussian
    // moved along a straight streak, a uniform motion carrying the share rho of the spread. The motion
    // is the midpoint rule over m points at most STREAK_STEP cells apart (coarser where 12 do not
    // reach), whose variance is (1 − 1/m²) of the continuous streak's: the Gaussian keeps the rest, so
    // the spread along each axis stays (sx, sy).
    let streak = |sx: f64, sy: f64, rho: f64, sign: f64| -> (Vec<f64>, Vec<Vec<f64>>) {
        let half = [(3.0 * rho).sqrt() * sx, sign * (3.0 * rho).sqrt() * sy];
        let m = ((2.0 * half[0].hypot(half[1]) / STREAK_STEP).ceil() as usize).clamp(3, 12);
        let keep = (1.0 - rho * (1.0 - 1.0 / (m * m) as f64)).sqrt();
        let mut base = vec![0.0; idx.len()];
        let mut cells = vec![vec![0.0; idx.len()]; tag::ID_CELLS.len()];
        for k in 0..m {
            let t = (2 * k + 1) as f64 / m as f64 - 1.0;
            let (wx, wy) = (weights(sx * keep, per, t * half[0]), weights(sy * keep, per, t * half[1]));
            for (acc, b) in base.iter_mut().zip(base_for(&wx, &wy)) {
                *acc += b / m as f64;
            }
            for (q, &(r, c)) in tag::ID_CELLS.iter().enumerate() {
                for (acc, &(j, i)) in cells[q].iter_mut().zip(&idx) {
                    *acc += wy[j][r] * wx[i][c] / m as f64;
                }
            }
        }
        (base, cells)
    };
    type Streak = (Vec<f64>, Vec<Vec<f64>>);
    // The SSE of hypothesis h_i against observation `obs` under a streak's maps.
    let streak_sse = |(base, cells): &Streak, h_i: usize, obs: &[f64]| -> f64 {
        let black: Vec<&Vec<f64>> = black_id_cells[h_i]
            .iter()
            .map(|rc| &cells[tag::ID_CELLS.iter().position(|x| x == rc).expect("an ID cell")])
            .collect();
        let l = base.iter().enumerate().map(|(q, &b)| (b - black.iter().map(|m| m[q]).sum::<f64>()).clamp(0.0, 1.0));
        isotonic_sse_of(l.zip(obs.iter().copied()))
    };
    let me = ids.iter().position(|&x| x == id).expect("id among them");
    let argmin = |v: &[f64]| (0..v.len()).min_by(|&a, &b| v[a].total_cmp(&v[b])).unwrap_or(0);
    // 1. The registration under hypothesis h: blur and the edges' shift (isotropic, jointly: they trade
    //    off along a diagonal valley), then the blur over the whole grid and the shift across x, then
    //    across y. Returns the blur's grid indices and the observation on that grid.
    let grid: Vec<(usize, usize)> = (0..SIGMAS.len()).flat_map(|a| (0..SIGMAS.len()).map(move |b| (a, b))).collect();
    let bases: Vec<Vec<f64>> = grid.iter().map(|&(a, b)| base_for(&wts[a], &wts[b])).collect();
    let obs0 = norm(raw);
    type Streaks = Vec<Streak>;
    let register = |h: usize| -> Option<(usize, usize, Vec<f64>, Streaks)> {
        let at = |g_i: usize, o: &Option<Vec<f64>>| match o {
            Some(o) => sse_for(&wts[grid[g_i].0], &wts[grid[g_i].1], &bases[g_i], h, o),
            None => f64::INFINITY, // a shift that cannot be sampled (the homography fails): not tried
        };
        let shifted = |dx: f64, dy: f64| observe(dx, dy).map(norm);
        let (mut d0, mut e0, mut obs) = (0.0, f64::INFINITY, None);
        for &d in &DELTAS {
            let o = if d == 0.0 { Some(obs0.clone()) } else { shifted(d, d) };
            let e = (0..SIGMAS.len()).map(|a| at(a * SIGMAS.len() + a, &o)).fold(f64::INFINITY, f64::min);
            if e < e0 {
                (d0, e0, obs) = (d, e, o);
            }
        }
        let e: Vec<f64> = (0..grid.len()).map(|g_i| at(g_i, &obs)).collect();
        let g_best = argmin(&e);
        let cands: Vec<Option<Vec<f64>>> = DELTAS.iter().map(|&d| shifted(d, d0)).collect();
        let e: Vec<f64> = cands.iter().map(|o| at(g_best, o)).collect();
        let dx = DELTAS[argmin(&e)];
        let mut cands: Vec<Option<Vec<f64>>> = DELTAS.iter().map(|&d| shifted(dx, d)).collect();
        let e: Vec<f64> = cands.iter().map(|o| at(g_best, o)).collect();
        let j = argmin(&e);
        let (sa, sb) = grid[g_best];
        let gauss = e[j];
        let mut obs = cands.swap_remove(j)?;
        // Where a streak at that spread fits this hypothesis better, the shift again under it: the
        // shift found under the Gaussian blur favours the hypothesis it was found for (S-curve render
        // 2833, ID 3, 16.6 px of motion blur at 52°: 15 by 10 nats with the streak only evaluated at
        // each registration, certain as 15 by 24 with its variance exact; 3 by 69 with this).
        let maps: Streaks =
            STREAKS.iter().flat_map(|&rho| [1.0, -1.0].map(|sg| streak(SIGMAS[sa], SIGMAS[sb], rho, sg))).collect();
        let by = |m: &Streak, o: &Option<Vec<f64>>| o.as_ref().map_or(f64::INFINITY, |o| streak_sse(m, h, o));
        let e: Vec<f64> = maps.iter().map(|m| streak_sse(m, h, &obs)).collect();
        let k = argmin(&e);
        if e[k] < gauss {
            let c: Vec<Option<Vec<f64>>> = DELTAS.iter().map(|&d| shifted(d, DELTAS[j])).collect();
            let e: Vec<f64> = c.iter().map(|o| by(&maps[k], o)).collect();
            let dx = DELTAS[argmin(&e)];
            let mut c: Vec<Option<Vec<f64>>> = DELTAS.iter().map(|&d| shifted(dx, d)).collect();
            let e: Vec<f64> = c.iter().map(|o| by(&maps[k], o)).collect();
            obs = c.swap_remove(argmin(&e)).unwrap_or(obs);
        }
        Some((sa, sb, obs, maps))
    };
    // 2. Every hypothesis at the blurs around a registration's, on its grid, each hypothesis's blur then
    //    refined between the grid's values: the vertex of the parabola through its best grid value and
    //    the two beside it, on each axis (the SSE is sensitive to the blur: on a 37 px tag, σ = 0.45
    //    against the grid's 0.33 or 0.5 decided between two IDs).
    let vertex = |x: [f64; 3], y: [f64; 3]| -> f64 {
        // The minimum of the parabola through (x_i, y_i), kept within [x0, x2].
        let (d1, d2) = ((y[1] - y[0]) / (x[1] - x[0]), (y[2] - y[1]) / (x[2] - x[1]));
        let curv = (d2 - d1) / (x[2] - x[0]);
        if curv <= 0.0 {
            return if y[0] < y[2] { x[0] } else { x[2] };
        }
        (0.5 * (x[0] + x[1]) - d1 / (2.0 * curv)).clamp(x[0], x[2])
    };
    let evaluate = |sa: usize, sb: usize, obs: &[f64], maps: &Streaks, which: &[usize]| -> Vec<f64> {
        let (ra, rb) = (sa.clamp(1, SIGMAS.len() - 2), sb.clamp(1, SIGMAS.len() - 2));
        // The blurs of a "+" around the registration's: the centre and one step either way on each axis.
        const PLUS: [(usize, usize); 5] = [(1, 1), (0, 1), (2, 1), (1, 0), (1, 2)];
        let mut table = vec![[[f64::INFINITY; 3]; 3]; ids.len()];
        for &(da, db) in &PLUS {
            let (a, b) = (ra + da - 1, rb + db - 1);
            let base = &bases[a * SIGMAS.len() + b];
            for &h_i in which {
                table[h_i][da][db] = sse_for(&wts[a], &wts[b], base, h_i, obs);
            }
        }
        let xs = [SIGMAS[ra - 1], SIGMAS[ra], SIGMAS[ra + 1]];
        let ys = [SIGMAS[rb - 1], SIGMAS[rb], SIGMAS[rb + 1]];
        let mut out = vec![f64::INFINITY; ids.len()];
        for &h_i in which {
            let t = &table[h_i];
            let s_a = vertex(xs, [t[0][1], t[1][1], t[2][1]]);
            let s_b = vertex(ys, [t[1][0], t[1][1], t[1][2]]);
            let (wa, wb) = (wt(s_a), wt(s_b));
            let grid_best = PLUS.iter().map(|&(da, db)| t[da][db]).fold(f64::INFINITY, f64::min);
            out[h_i] = grid_best.min(sse_for(&wa, &wb, &base_for(&wa, &wb), h_i, obs));
        }
        // The same spread along the tag's axes with a direction: the registration's streaks across
        // them (motion blur not along an axis), each hypothesis taking its best.
        for m in maps {
            for &h_i in which {
                out[h_i] = out[h_i].min(streak_sse(m, h_i, obs));
            }
        }
        out
    };
    // 3. Registered under the reading, then under its best alternative there, every hypothesis taking
    //    the better of the two: a registration fitted under one hypothesis favours it (on a 37 px
    //    S-curve render, true ID 11 read 15, the reading's kept the quad 5% small and 15 won by 54 nats),
    //    so the two contenders get one each.
    let ll = |sse: f64| -0.5 * n * (sse / n + params.noise_floor.powi(2)).ln();
    let everyone: Vec<usize> = (0..ids.len()).collect();
    let (sa, sb, obs, maps) = register(me)?;
    let mut best = evaluate(sa, sb, &obs, &maps, &everyone);
    // The second registration for the hypotheses within REGISTRATION_BIAS nats of the reading (the
    // bias one registration gave its hypothesis reached 54 nats on the stress sets; the rest are out
    // of reach).
    let near: Vec<usize> =
        everyone.iter().copied().filter(|&h| h == me || ll(best[h]) > ll(best[me]) - REGISTRATION_BIAS).collect();
    let alt = near.iter().copied().filter(|&h| h != me).min_by(|&a, &b| best[a].total_cmp(&best[b]));
    if let Some(h) = alt {
        let (sa2, sb2, obs2, maps2) = register(h)?;
        let again = evaluate(sa2, sb2, &obs2, &maps2, &near);
        for &h_i in &near {
            best[h_i] = best[h_i].min(again[h_i]);
        }
    }
    let mut out = [f64::NEG_INFINITY; tag::NUM_IDS as usize];
    for (h_i, &x) in ids.iter().enumerate() {
        out[x as usize] = ll(best[h_i]) - ll(best[me]);
    }
    Some(out)
}

#[cfg(test)]
mod tone_tests {
    use super::*;

    #[test]
    fn phi_matches_known_values() {
        assert!((phi(0.0) - 0.5).abs() < 1e-7);
        assert!((phi(1.0) - 0.841_344_746).abs() < 1e-6);
        assert!((phi(-1.96) - 0.024_997_895).abs() < 1e-6);
    }

    #[test]
    fn isotonic_fit_is_exact_for_a_monotone_relation_and_pools_a_violation() {
        let l = [0.0, 0.2, 0.4, 0.6, 0.8, 0.99];
        let o: Vec<f64> = l.iter().map(|&x: &f64| x.powi(3)).collect();
        assert!(isotonic_sse(&l, &o) < 1e-12);
        // One pair out of order: pooled to its mean, SSE = (0.5 - 0.3)²/2.
        let o2 = [0.0, 0.5, 0.3, 0.6, 0.8, 1.0];
        assert!((isotonic_sse(&l, &o2) - 0.02).abs() < 1e-12);
    }
}
