//! The likelihood reading (step 9): what the checks reject, read by the profile log-likelihood of every
//! hypothesis; reported when its orientation is certain.

use super::*;

/// The "not a tag" test of [`soft_read`]: the worst cell's squared residual under hypothesis `hyp`
/// (coefficients `th`, residuals in units of its fitted contrast) over twice the residuals' robust
/// variance (1.4826 x their median absolute value, at least `floor`), in nats: the log-likelihood a
/// pattern gains by having that one cell differ from the tag.
pub(super) fn cell_anomaly(
    z: &[[f64; GRID]; GRID],
    hyp: &Hypothesis,
    th: &nalgebra::SVector<f64, 5>,
    unknown: &Unknown,
    floor: f64,
) -> f64 {
    let mut r: Vec<f64> = residuals(z, hyp, th, unknown).map(|e| (e / th[1]).abs()).collect();
    r.sort_by(f64::total_cmp);
    let sigma = (1.4826 * r[r.len() / 2]).max(floor);
    0.5 * (r[r.len() - 1] / sigma).powi(2)
}

/// Whether the "no tag" hypothesis ([`blank`]: the 2-cell border around a white inside) fits the
/// normalised cells `z` at least as well as every tag hypothesis, the best of whose log-likelihoods
/// (without any prior) is `ll_tag`: then the quad shows no tag pattern, whatever its orientation. (When
/// the known cells leave the blank's model undetermined, it does not win: the rule only removes readings.) A reading alone can
/// only be oriented when its cells show the pattern, so this matters where a track's prior orients a quad
/// ([`rotation_prior`]): a black frame around blank paper near the prediction is no tag in the predicted
/// rotation. Measured: such a frame (a synthetic hand-held clip, the tag's inside painted white) scores
/// the tag 16–128 nats below the blank; every likelihood reading near the track on `Tag0.mp4` (54, the
/// bloomed orientation corners only notches) scores it 3.1 nats above or more. The rule is the
/// likelihoods' own decision (the blank is the more likely), no threshold beyond it.
fn blank_wins(
    z: &[[f64; GRID]; GRID],
    unknown: &Unknown,
    censor: u64,
    ll_tag: f64,
    n: f64,
    params: &DecodeParams,
) -> bool {
    fit_censored(z, unknown, censor, blank()).is_some_and(|f| profile_ll(f.sse, n, params) >= ll_tag)
}

/// The profile log-likelihood (nats) of a fit with residual sum of squares `sse` over `n` known cells,
/// under Gaussian noise of unknown level floored at [`DecodeParams::noise_floor`] (see [`soft_read`]).
fn profile_ll(sse: f64, n: f64, params: &DecodeParams) -> f64 {
    -0.5 * n * (sse / n + params.noise_floor.powi(2)).ln()
}

/// A quad read by likelihood alone: the orientation its cells support and how well each ID fits.
#[derive(Clone, Debug)]
pub(crate) struct SoftReading {
    /// Quarter turns (clockwise) undone.
    pub rotation: usize,
    /// Corners TL, TR, BR, BL of the upright tag.
    pub corners: [[f64; 2]; 4],
    /// Log-likelihood ratio (nats) of the best rotation to the best of the other three.
    pub llr_orientation: f64,
    /// Log-likelihood (nats) of each ID at that rotation, relative to the best ID (0; −∞ where the
    /// model is undetermined).
    pub ll_id: [f64; tag::NUM_IDS as usize],
}

/// Reads a quad by likelihood alone, the decision rule of issue #10 (docs/detect.md, "Decoding by
/// likelihood"): every hypothesis (16 IDs x 4 rotations) is fitted with the blur model of
/// [`model_decode`] on each grid and white reference the checks try, and scored by its profile
/// log-likelihood under Gaussian noise of unknown level, `−(n/2)·ln(SSE/n + σ0²)` over the n known
/// cells (σ0 = [`DecodeParams::noise_floor`]): whatever the model does not explain (bloom, clipping,
/// a codec) counts as noise, so a tag the model fits badly gets small ratios, never confident ones.
/// Where the sensor clipped cells (raw ≥ [`CLIPPED`]), the hypotheses are also fitted with those cells
/// censored ([`fit_hypotheses_censored`]: a clipped cell read below the model's prediction is no
/// misfit, its true value being at least the reading), so that clipping alone does not count as noise.
/// The reading kept is the one whose orientation is best supported. `None` without contrast, or when
/// no hypothesis shows a tag pattern: the fitted contrast of the best below 0.15, its worst cell an
/// outlier ([`cell_anomaly`]), or the "no tag" pattern fitting at least as well as every tag
/// ([`blank_wins`]).
///
/// `prior`: log-prior (nats) of each rotation k (a video track's prediction of the corners,
/// [`rotation_prior`]), added to every hypothesis of that rotation: `llr_orientation` is then the
/// posterior log-odds.
pub(crate) fn soft_read(
    g: &Grids,
    params: &DecodeParams,
    unknown: &Unknown,
    prior: Option<&[f64; 4]>,
) -> Option<SoftReading> {
    let n = (0..GRID * GRID).filter(|&i| !unknown.has((i / GRID) as i32, (i % GRID) as i32)).count() as f64;
    let mut best: Option<SoftReading> = None;
    for grid in g.grids.iter().flatten() {
        let black = fit_plane(&border_samples(&grid.cells, unknown));
        for white in grid.white_refs() {
            let Some(z) = normalise(&grid.cells, &black, &fit_plane(&white), params.min_contrast) else { continue };
            // Cells the sensor clipped are censored: their true value is at least what they read. Both
            // fits are tried (plain and censored), and the reading kept is the best supported, as for
            // the grids and the white references.
            let clipped =
                (0..GRID * GRID).filter(|&i| grid.cells[i / GRID][i % GRID] >= CLIPPED).fold(0u64, |m, i| m | 1 << i);
            for censor in [0, clipped].into_iter().take(if clipped == 0 { 1 } else { 2 }) {
                let fits = fit_hypotheses_censored(&z, unknown, censor);
                let hyps = hypotheses();
                let ll: Vec<f64> = fits
                    .iter()
                    .zip(hyps.iter())
                    .map(|(f, hyp)| match f {
                        Some(f) => profile_ll(f.sse, n, params) + prior.map_or(0.0, |p| p[hyp.k]),
                        None => f64::NEG_INFINITY,
                    })
                    .collect();
                let Some(bi) = (0..ll.len()).max_by(|&a, &b| ll[a].total_cmp(&ll[b])) else { continue };
                let Some(fit) = &fits[bi] else { continue };
                let th = fit.th;
                if th[1] < 0.15 {
                    continue;
                }
                let k = hyps[bi].k;
                let other = (0..ll.len()).filter(|&i| hyps[i].k != k).map(|i| ll[i]).fold(f64::NEG_INFINITY, f64::max);
                let llr_orientation = ll[bi] - other;
                if best.as_ref().is_some_and(|b| llr_orientation <= b.llr_orientation)
                    || cell_anomaly(&z, &hyps[bi], &th, &unknown.with_cells(fit.completed), params.noise_floor)
                        > params.max_outlier
                {
                    continue;
                }
                // No tag: the blank pattern (the border around a white inside) explains the cells at least
                // as well as every tag does, likelihoods alone (see [`blank_wins`]).
                let ll_tag = (0..ll.len())
                    .map(|i| ll[i] - prior.map_or(0.0, |p| p[hyps[i].k]))
                    .fold(f64::NEG_INFINITY, f64::max);
                if blank_wins(&z, unknown, censor, ll_tag, n, params) {
                    continue;
                }
                let mut ll_id = [f64::NEG_INFINITY; tag::NUM_IDS as usize];
                for (i, hyp) in hyps.iter().enumerate().filter(|(_, hyp)| hyp.k == k) {
                    ll_id[hyp.id as usize] = ll[i] - ll[bi];
                }
                // Upright corner j (TL, TR, BR, BL) is image corner (j + k) % 4.
                let corners = std::array::from_fn(|j| grid.corners[(j + k) % 4]);
                best = Some(SoftReading { rotation: k, corners, llr_orientation, ll_id });
            }
        }
    }
    best
}

/// Log-prior (nats, the best rotation 0) of each rotation k of a quad read with `corners` (in the order
/// its cells were read: upright corner j is corner (j + k) % 4), given `near`, a prediction of its upright
/// corners TL, TR, BR, BL (a video track's): each corner's prediction error Gaussian, with a standard
/// deviation of [`PRIOR_CORNER_SIGMA`] times the prediction's size (mean side), its common shift aside
/// (the track's lag behind a shake moves every corner alike and says nothing of the rotation). A
/// quarter turn moves every corner by a side, so an exact prediction holds 32 nats against it, less
/// than a clear reading's likelihood gives, more than `tau_orientation` (18). `None` when no rotation
/// matches the prediction's shape within [`PRIOR_MATCH`] (RMS over the corners, a fraction of the
/// size): then the quad is not the tracked tag's image (a fragment of a blur streak, another tag), and the track says nothing of it (a square
/// turned in the image plane by 12° from the prediction is that far).
pub(crate) fn rotation_prior(corners: &[[f64; 2]; 4], near: &[[f64; 2]; 4]) -> Option<[f64; 4]> {
    let size = crate::track::quad_size(near);
    let (mc, mn) = (crate::quad::centre(corners), crate::quad::centre(near));
    let sq: [f64; 4] = std::array::from_fn(|k| {
        (0..4)
            .map(|j| {
                let c = corners[(j + k) % 4];
                let (dx, dy) = ((c[0] - mc[0]) - (near[j][0] - mn[0]), (c[1] - mc[1]) - (near[j][1] - mn[1]));
                dx * dx + dy * dy
            })
            .sum()
    });
    let best = sq.iter().copied().fold(f64::INFINITY, f64::min);
    if !(best / 4.0 <= (PRIOR_MATCH * size).powi(2)) {
        return None;
    }
    let var = (PRIOR_CORNER_SIGMA * size).powi(2);
    Some(sq.map(|x| -0.5 * (x - best) / var))
}

/// The rotation prior's corner error, as a fraction of the tag's size (see [`rotation_prior`]): a
/// quarter. On `Tag0.mp4` (hand-held, strong shake) the track's constant-velocity prediction is off by
/// 0.007 of the size in median (RMS over the corners, common shift aside), 0.036 at the 99th
/// percentile, 0.090 at most (530 frames): the prior is far from over-confident.
pub(crate) const PRIOR_CORNER_SIGMA: f64 = 0.25;

/// Largest RMS corner error (common shift aside, a fraction of the size) of a quad the rotation prior
/// applies to (see [`rotation_prior`]): 0.15, above the 0.090 the track's prediction reached on
/// `Tag0.mp4`. The quad a blur streak left at its frame 504 (42 x 9 px where the tag is 52 px) is 0.34
/// off; with the prior applied to it, it was reported and broke the AR tracker's bridge.
pub(crate) const PRIOR_MATCH: f64 = 0.15;
