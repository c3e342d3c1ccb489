//! The checks (steps 2-8): the threshold reading, the hidden-cell bound, the toe, crushed blacks and
//! the agreement of the two readings.

use super::*;

/// The plain reading: a threshold in the gap between the known-black border cells and the
/// known-white ring cells, every orientation and ID cell at least `min_margin` from it.
pub(super) fn threshold_decode(
    z: &[[f64; GRID]; GRID],
    params: &DecodeParams,
    unknown: &Unknown,
) -> Result<(u32, usize, f64), Reject> {
    // The threshold sits in the gap between the known-black (border) and known-white (ring) cells.
    // Blur and bloom lift the border cells next to white ones, so the gap's midpoint, not the
    // black/white midpoint, is the threshold; the gap must be wide.
    let mut max_black = f64::NEG_INFINITY;
    for (r, row) in z.iter().enumerate() {
        for (c, &zc) in row.iter().enumerate() {
            if tag::is_border(r, c) && !unknown.has(r as i32, c as i32) {
                max_black = max_black.max(zc);
            }
        }
    }
    let min_white = RING_CELLS.iter().map(|&(r, c)| z[r][c]).fold(f64::INFINITY, f64::min);
    let gap = min_white - max_black;
    if gap < params.min_gap {
        return Err(if max_black > 0.5 { Reject::BorderCellNotBlack } else { Reject::RingCellNotWhite });
    }
    let tau = 0.5 * (min_white + max_black);
    let mut min_abs = 0.5 * gap;
    // Orientation: exactly one white corner of the inner 4x4 (in image order TL, TR, BR, BL).
    let mut white_corner = None;
    for (i, &(r, c)) in ORIENT_CELLS.iter().enumerate() {
        let m = z[r][c] - tau;
        if m.abs() < params.min_margin {
            return Err(Reject::OrientationCellAmbiguous);
        }
        min_abs = min_abs.min(m.abs());
        if m > 0.0 {
            if white_corner.is_some() {
                return Err(Reject::SeveralWhiteOrientationCells);
            }
            white_corner = Some(i);
        }
    }
    let wc = white_corner.ok_or(Reject::NoWhiteOrientationCell)?;
    // In the image, the white corner is at ORIENT_CELLS[wc]; upright it is at index 2 (BR). The image
    // shows the upright tag turned clockwise by k = (wc + 2) % 4 quarter turns (TL->TR->BR->BL).
    let k = (wc + 2) % 4;
    let mut bits = [false; 4];
    for (b, bit) in bits.iter_mut().enumerate() {
        // Upright ID cell b sits, in the image, at ID position (b + k) % 4.
        let (ri, ci) = ID_CELLS[(b + k) % 4];
        let m = z[ri][ci] - tau;
        if m.abs() < params.min_margin {
            return Err(Reject::IdCellAmbiguous);
        }
        min_abs = min_abs.min(m.abs());
        *bit = m > 0.0;
    }
    let id = bits.iter().enumerate().map(|(b, &on)| (on as u32) << b).sum();
    Ok((id, k, (2.0 * min_abs).min(1.0)))
}

/// The brightest a black ID cell could read (normalised cells `z`), whatever the blur: an upper bound
/// measured on the border. Model: the image is the tag blurred by any point-spread function (motion,
/// defocus, both), then passed through a monotone response that is concave above black (gain and
/// clipping, gamma; a toe that crushes the blacks is not, see `read_with`), possibly blurred again
/// (codec). A black cell surrounded by white loses, at a sample point, the fraction of
/// the PSF that lands outside the cell; by the union bound that is at most the sum of the fractions
/// beyond its left, right, top and bottom edges. Each of those is what the border reads at the mirrored
/// depth inside its inner edge (the border cells next to the middle ring cells, which have the white
/// ring on one side and, two cells away, the paper). A concave response keeps sums subadditive, so
/// the bound survives it: a black ID cell reads at most `L + R + T + B`, those four being the
/// readings of the border cells beside the ring on each side (the larger of each pair). A cell on
/// the wrong side of the grid by a fraction of a cell reads brighter than the bound says; hence the
/// gap [`DecodeParams::min_hidden_gap`]. So does blur wider than about a cell: the border cell's white
/// side then also holds black orientation corners, and the bound falls short by up to 0.08 (isotropic
/// σ = 1.25 cells). Cells with black neighbours read darker than a lone one.
///
/// `y` must be normalised from a level at or below the true black: a black level lifted by β
/// (normalised) would lower the bound by about 3β, so [`read_with`] passes cells normalised from the
/// darkest border cell, not from the fitted black plane.
#[cfg(test)]
pub(crate) fn hidden_cell_bound(y: &[[f64; GRID]; GRID]) -> f64 {
    hidden_cell_bound_known(y, &Unknown::NONE)
}

/// [`hidden_cell_bound`] from the known cells only (see [`one_sided_lifts`]).
pub(super) fn hidden_cell_bound_known(y: &[[f64; GRID]; GRID], unknown: &Unknown) -> f64 {
    one_sided_lifts(y, unknown).iter().sum()
}

/// The lifts the border shows on each side, named by where the white is: [east, west, south, north]
/// (the border cells left of, right of, above and below the middle ring cells; the larger of each pair).
/// Unknown cells (under an occluder) are left out; a side with both cells unknown takes the largest
/// lift of the other sides.
pub(super) fn one_sided_lifts(y: &[[f64; GRID]; GRID], unknown: &Unknown) -> [f64; 4] {
    let val = |a: (usize, usize)| (!unknown.has(a.0 as i32, a.1 as i32)).then(|| y[a.0][a.1]);
    let side = |a: (usize, usize), b: (usize, usize)| match (val(a), val(b)) {
        (None, None) => None,
        (x, z) => Some(x.unwrap_or(f64::NEG_INFINITY).max(z.unwrap_or(f64::NEG_INFINITY)).max(0.0)),
    };
    let s = [side((3, 1), (4, 1)), side((3, 6), (4, 6)), side((1, 3), (1, 4)), side((6, 3), (6, 4))];
    let fallback = s.iter().flatten().copied().fold(0.0f64, f64::max);
    s.map(|v| v.unwrap_or(fallback))
}

/// Whether the tone response looks convex at the dark end (a toe), which the hidden-cell bound may not
/// survive: everything white around a black orientation corner lies beyond one of its two inner edges,
/// so under blur and a concave response its lift is at most the sum of the two one-sided lifts the
/// border shows (the border cells beside the ring, as in [`hidden_cell_bound`]). A corner lifted more
/// than that, by `tol`, means small lifts were squeezed (a toe) relative to larger ones.
#[cfg(test)]
pub(crate) fn response_has_toe(y: &[[f64; GRID]; GRID], tol: f64) -> bool {
    response_has_toe_known(y, tol, &Unknown::NONE)
}

pub(super) fn response_has_toe_known(y: &[[f64; GRID]; GRID], tol: f64, unknown: &Unknown) -> bool {
    let [east, west, south, north] = one_sided_lifts(y, unknown);
    // Orientation corners (image order TL, TR, BR, BL) and the two directions their white lies in.
    let sums = [east + south, west + south, west + north, east + north];
    let corners = [y[2][2], y[2][5], y[5][5], y[5][2]];
    // The white orientation corner reads white, far above any sum; only black ones can show a toe.
    corners.iter().zip(sums).any(|(&c, s)| c < 0.5 && c > s + tol)
}

/// A suspect reading (a black ID cell could be hidden): rejected without a prior, with one marked
/// `degraded` so that the prior decides the ID.
pub(super) fn suspect(expect: Option<u32>, degraded: &mut bool, why: Reject) -> Result<(), Reject> {
    if expect.is_none() {
        return Err(why);
    }
    *degraded = true;
    Ok(())
}

/// Normalises the cells between the border's black plane and the given white samples' plane, then
/// reads them both ways.
#[allow(clippy::too_many_arguments)]
pub(super) fn read_with(
    grid: &Grid,
    white_samples: &[(f64, f64, f64)],
    params: &DecodeParams,
    expect: Option<u32>,
    bloomed: bool,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    let (cells, corners) = (&grid.cells, &grid.corners);
    let known = |r: usize, c: usize| !unknown.has(r as i32, c as i32);
    let border = border_samples(cells, unknown);
    let black = fit_plane(&border);
    let white = fit_plane(white_samples);
    let floor = border.iter().map(|b| b.2).fold(f64::INFINITY, f64::min);
    // The hidden-cell bound's white is the brightest cell when that is above the fitted white (blur
    // greys the paper beside the border; a cell above "white" would make the gap look wider than it is).
    let top = (0..GRID * GRID)
        .filter(|&i| known(i / GRID, i % GRID))
        .map(|i| cells[i / GRID][i % GRID])
        .fold(f64::NEG_INFINITY, f64::max);
    // Normalised cell values: `z`, 0 at the local black level, 1 at the local white level; `y`, the
    // same from the darkest border cell (the crushed-blacks check); `yb`, as `y` but with the brightest
    // cell as white where that is above the fitted white (the hidden-cell bound and the toe test).
    let z = normalise(cells, &black, &white, params.min_contrast).ok_or(Reject::TooLittleContrast)?;
    let mut y = [[0.0; GRID]; GRID];
    let mut yb = [[0.0; GRID]; GRID];
    for r in 0..GRID {
        for c in 0..GRID {
            let (u, v) = cell_centre(r as f64, c as f64);
            let w = plane_at(&white, u, v);
            y[r][c] = (cells[r][c] - floor) / (w - floor).max(1e-9);
            yb[r][c] = (cells[r][c] - floor) / (w.max(top) - floor).max(1e-9);
        }
    }
    // Two readings: the plain threshold one and the blur-aware model. A tag is accepted when one of
    // them reads it cleanly and the other's best guess is the same tag; any disagreement rejects it.
    // (Blur lifts black cells among white ones past a fixed threshold — the model sees through it;
    // bloom and saturation in real footage are not linear — the threshold reading copes.)
    let (guess, model) = model_decode(&z, params.max_residual, params.max_ratio, unknown);
    // Every ID cell that reads white (tag `id` seen at rotation `k`) is brighter than any black cell
    // could read here, by `min_hidden_gap`.
    let bound = hidden_cell_bound_known(&yb, unknown);
    let toe = response_has_toe_known(&yb, params.max_toe, unknown);
    let clears_hidden = |id: u32, k: usize| {
        !toe && (0..4).all(|b| {
            let (ri, ci) = ID_CELLS[(b + k) % 4];
            (id >> b) & 1 == 0 || yb[ri][ci] >= bound + params.min_hidden_gap
        })
    };
    let plain = threshold_decode(&z, params, unknown);
    let mut degraded = false; // suspect, with a prior to decide the ID
    let (id, k, margin) = match (plain, model) {
        (Ok((sid, sk, sm)), Ok((mid, mk, mm))) => {
            if (sid, sk) != (mid, mk) {
                return Err(Reject::ReadingsDisagree);
            }
            (sid, sk, sm.max(mm))
        }
        (Ok((sid, sk, sm)), Err(why)) => {
            // The model sees two tags fitting equally well and a toe makes the bound unreliable: the
            // threshold reading would be a guess between them.
            if toe && why == Reject::TwoTagsFit {
                suspect(expect, &mut degraded, why)?;
            }
            // A clean threshold reading outvotes the model's different guess only if none of its white
            // ID cells could be a black one lifted by blur (a lone black cell can read 0.75 and clear
            // the threshold by a wide margin while the model, rightly, prefers the black reading).
            if guess != Some((sid, sk)) && (sm < params.sure_margin || !clears_hidden(sid, sk)) {
                return Err(why);
            }
            (sid, sk, sm)
        }
        (Err(_), Ok((mid, mk, mm))) => (mid, mk, mm),
        (Err(why), Err(_)) => return Err(why),
    };
    // Blur lifts a black cell among white ones (clipped whites lift it all the way to white), and a
    // lone black ID cell (four white neighbours) is lifted about twice as much as a black orientation
    // corner (two white ring neighbours, two border ones). So the black corners must stay dark enough
    // that a lone black ID cell would still have read black; otherwise a white ID reading is a guess.
    // The same goes for strong bloom. Either suspicion is lifted when the white ID cells are measurably
    // brighter than the hidden-cell bound: no black cell could have read that bright.
    let white_corner = (2 + k) % 4; // image index of the upright BR corner
    let lifted =
        ORIENT_CELLS.iter().enumerate().any(|(i, &(r, c))| i != white_corner && z[r][c] > params.max_corner_lift);
    if (bloomed || lifted) && !clears_hidden(id, k) {
        suspect(expect, &mut degraded, if bloomed { Reject::Bloomed } else { Reject::CornersLifted })?;
    }
    // A white ID cell whose centre lies below the four points around it is a black cell that blur and
    // clipping (or a steep tone curve) turned white: a white cell's centre is its brightest point.
    let dipped = (0..4).any(|b| {
        let pos = (b + k) % 4;
        let (r, c) = ID_CELLS[pos];
        let (u, v) = cell_centre(r as f64, c as f64);
        let contrast = plane_at(&white, u, v) - plane_at(&black, u, v);
        (id >> b) & 1 == 1 && known(r, c) && grid.dips[pos] > params.max_dip * contrast
    });
    if dipped {
        suspect(expect, &mut degraded, Reject::CellDip)?;
    }
    // Crushed blacks: when the darkest border cells sit at the image's floor, a tone curve (levels, a
    // contrast stretch) has clipped the dark side. That erases the lift blur gives the border and the
    // black corners, which the checks above and the hidden-cell bound read, while a lone black ID cell,
    // lifted about twice as much, can come through as white (and a white ID cell between black ones
    // can go black). So with clipped blacks any sign of blur (a border cell lifted, a ring cell
    // darkened, a cell half-way) makes the reading a guess, and the bound cannot clear it.
    let at_floor = border.iter().filter(|b| b.2 <= floor + 2.0).count();
    if floor <= 2.0 && at_floor >= 4 {
        let half_way = |v: f64| v > 0.08 && v < 0.85;
        let border_lift = (0..GRID * GRID)
            .filter(|&i| tag::is_border(i / GRID, i % GRID) && known(i / GRID, i % GRID))
            .map(|i| y[i / GRID][i % GRID])
            .fold(f64::NEG_INFINITY, f64::max);
        let ring_dip = RING_CELLS.iter().map(|&(r, c)| y[r][c]).fold(f64::INFINITY, f64::min);
        let inner_half_way = ORIENT_CELLS.iter().chain(ID_CELLS.iter()).any(|&(r, c)| half_way(y[r][c]));
        if border_lift > 0.08 || ring_dip < 0.85 || inner_half_way {
            suspect(expect, &mut degraded, Reject::CrushedBlacks)?;
        }
    }
    let id_from_prior = degraded; // (only ever set with a prior)
    let id = match (degraded, expect) {
        (true, Some(x)) => {
            // Bits that read black are black (bit b of an ID is white = 1): x may only add black bits.
            if x >= tag::NUM_IDS {
                return Err(Reject::BadExpectedId);
            }
            if (x | id) != id {
                return Err(Reject::ContradictsExpected);
            }
            x
        }
        _ => id,
    };
    // Upright corner j (TL, TR, BR, BL) is image corner (j + k) % 4.
    let mut out = [[0.0; 2]; 4];
    for (j, o) in out.iter_mut().enumerate() {
        *o = corners[(j + k) % 4];
    }
    Ok(Decoded { id, corners: out, margin, rotation: k, id_from_prior })
}
