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
/// no hypothesis shows a tag pattern (the fitted contrast of the best below 0.15).
pub(crate) fn soft_read(g: &Grids, params: &DecodeParams, unknown: &Unknown) -> Option<SoftReading> {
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
                let ll: Vec<f64> = fits
                    .iter()
                    .map(|f| match f {
                        Some(f) => -0.5 * n * (f.sse / n + params.noise_floor.powi(2)).ln(),
                        None => f64::NEG_INFINITY,
                    })
                    .collect();
                let Some(bi) = (0..ll.len()).max_by(|&a, &b| ll[a].total_cmp(&ll[b])) else { continue };
                let hyps = hypotheses();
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
