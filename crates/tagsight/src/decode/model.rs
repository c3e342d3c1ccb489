//! The blur-aware model reading (step 4): every tag hypothesis (16 IDs x 4 rotations) fitted with a
//! linear cross-talk model of each cell and its neighbours.

use super::*;

/// One hypothesis of the model reading: a tag (id, rotation k), or the "no tag" pattern ([`blank`]), its
/// 64x5 design matrix and the inverse of its normal matrix — both independent of the image, so they are
/// built once for all 65 hypotheses.
pub(super) struct Hypothesis {
    pub(super) id: u32,
    pub(super) k: usize,
    pub(super) feats: [[f64; 5]; GRID * GRID],
    pub(super) inv: nalgebra::SMatrix<f64, 5, 5>,
}

pub(super) fn hypotheses() -> &'static [Hypothesis] {
    static H: std::sync::OnceLock<Vec<Hypothesis>> = std::sync::OnceLock::new();
    H.get_or_init(|| {
        let mut out = Vec::with_capacity(64);
        for id in 0..tag::NUM_IDS {
            let up = tag::pattern(id).expect("id in range");
            for k in 0..4 {
                out.extend(hypothesis(&tag::rotate_cw(&up, k), id, k));
            }
        }
        out
    })
}

/// The "no tag" hypothesis of the likelihood reading ([`super::likelihood::soft_read`]): the 2-cell black
/// border around a white inside, no orientation or ID cell black (a black frame on blank paper, or a tag
/// whose every black inside cell is gone). Its `id` is [`tag::NUM_IDS`], its rotation 0 (it has none).
pub(super) fn blank() -> &'static Hypothesis {
    static B: std::sync::OnceLock<Hypothesis> = std::sync::OnceLock::new();
    B.get_or_init(|| {
        let mut p = [[false; GRID]; GRID];
        for row in p.iter_mut().take(GRID - 2).skip(2) {
            for cell in row.iter_mut().take(GRID - 2).skip(2) {
                *cell = true;
            }
        }
        hypothesis(&p, tag::NUM_IDS, 0).expect("the blank pattern determines the model")
    })
}

/// The hypothesis of pattern `p` (true: white; rows top to bottom): its design matrix (each cell's own
/// value and its vertical, horizontal and diagonal neighbours' means, paper white outside the tag) and the
/// inverse of its normal matrix; `None` when the pattern leaves the model undetermined.
fn hypothesis(p: &[[bool; GRID]; GRID], id: u32, k: usize) -> Option<Hypothesis> {
    use nalgebra::{SMatrix, SVector};
    let at = |r: i32, c: i32| -> f64 {
        if r < 0 || c < 0 || r >= GRID as i32 || c >= GRID as i32 {
            1.0
        } else {
            p[r as usize][c as usize] as u8 as f64
        }
    };
    let mut feats = [[0.0f64; 5]; GRID * GRID];
    let mut ata = SMatrix::<f64, 5, 5>::zeros();
    for r in 0..GRID as i32 {
        for c in 0..GRID as i32 {
            // Vertical and horizontal neighbours apart: motion blur mixes along one direction.
            let nv = (at(r - 1, c) + at(r + 1, c)) / 2.0;
            let nh = (at(r, c - 1) + at(r, c + 1)) / 2.0;
            let nd = (at(r - 1, c - 1) + at(r - 1, c + 1) + at(r + 1, c - 1) + at(r + 1, c + 1)) / 4.0;
            let f = SVector::<f64, 5>::new(1.0, at(r, c), nv, nh, nd);
            feats[(r as usize) * GRID + c as usize] = [f[0], f[1], f[2], f[3], f[4]];
            ata += f * f.transpose();
        }
    }
    ata.try_inverse().map(|inv| Hypothesis { id, k, feats, inv })
}

/// The model of [`model_decode`] fitted under every hypothesis (index as [`hypotheses`]): its residual
/// sum of squares over the known cells and its coefficients, `None` where the known cells leave it
/// undetermined. Unknown cells (under an occluder) are left out of the fit: weight 0.
pub(super) fn fit_hypotheses(
    z: &[[f64; GRID]; GRID],
    unknown: &Unknown,
) -> Vec<Option<(f64, nalgebra::SVector<f64, 5>)>> {
    hypotheses()
        .iter()
        .map(|hyp| {
            let (inv, atb, zz) = normal_equations(z, hyp, unknown)?;
            let th = inv * atb;
            // Least squares: the residual sum of squares is z·z − (Aᵀz)·θ.
            Some(((zz - atb.dot(&th)).max(0.0), th))
        })
        .collect()
}

/// The least-squares system of one hypothesis over the known cells: (AᵀA)⁻¹, Aᵀz and z·z.
fn normal_equations(
    z: &[[f64; GRID]; GRID],
    hyp: &Hypothesis,
    unknown: &Unknown,
) -> Option<(nalgebra::SMatrix<f64, 5, 5>, nalgebra::SVector<f64, 5>, f64)> {
    use nalgebra::SVector;
    let known = |i: usize| !unknown.has((i / GRID) as i32, (i % GRID) as i32);
    let masked = unknown.0 != 0;
    let mut atb = SVector::<f64, 5>::zeros();
    let mut ata = nalgebra::SMatrix::<f64, 5, 5>::zeros();
    let mut zz = 0.0;
    for (i, f) in hyp.feats.iter().enumerate() {
        if !known(i) {
            continue;
        }
        let zi = z[i / GRID][i % GRID];
        zz += zi * zi;
        for j in 0..5 {
            atb[j] += f[j] * zi;
        }
        if masked {
            let fv = SVector::<f64, 5>::from(*f);
            ata += fv * fv.transpose();
        }
    }
    let inv = if masked { ata.try_inverse()? } else { hyp.inv };
    Some((inv, atb, zz))
}

/// A hypothesis fitted with clipped cells censored ([`fit_hypotheses_censored`]).
pub(super) struct CensoredFit {
    /// Residual sum of squares over the known cells (a censored cell the model predicts brighter than
    /// it reads adds nothing).
    pub(super) sse: f64,
    /// The model's coefficients.
    pub(super) th: nalgebra::SVector<f64, 5>,
    /// The censored cells taken at their prediction (bit r * 8 + c): they carry no residual.
    pub(super) completed: u64,
}

/// [`fit_hypotheses`] with the `clipped` cells (bit r * 8 + c: cells the sensor clipped) censored: the
/// true value of a clipped cell is at least what it reads, so a prediction above the reading is no
/// misfit. Solved by active sets: the clipped cells the fit predicts above their reading are left out
/// and the rest refitted, until that set no longer changes (at most 8 rounds; 2–3 in practice). The
/// fit is then exact: every cell left in is fitted by least squares, every one left out is predicted at
/// least as bright as it reads. Without clipped cells, the plain fit.
pub(super) fn fit_hypotheses_censored(
    z: &[[f64; GRID]; GRID],
    unknown: &Unknown,
    clipped: u64,
) -> Vec<Option<CensoredFit>> {
    hypotheses().iter().map(|hyp| fit_censored(z, unknown, clipped, hyp)).collect()
}

/// One hypothesis of [`fit_hypotheses_censored`].
pub(super) fn fit_censored(
    z: &[[f64; GRID]; GRID],
    unknown: &Unknown,
    clipped: u64,
    hyp: &Hypothesis,
) -> Option<CensoredFit> {
    let cells =
        (0..GRID * GRID).filter(|&i| clipped >> i & 1 == 1 && !unknown.has((i / GRID) as i32, (i % GRID) as i32));
    let (inv, atb, zz) = normal_equations(z, hyp, unknown)?;
    let mut th = inv * atb;
    let mut sse = (zz - atb.dot(&th)).max(0.0);
    let mut completed = 0u64;
    for _ in 0..8 {
        let above = cells
            .clone()
            .filter(|&i| (0..5).map(|j| th[j] * hyp.feats[i][j]).sum::<f64>() > z[i / GRID][i % GRID])
            .fold(0u64, |m, i| m | 1 << i);
        if above == completed {
            break;
        }
        // Too few cells left to determine the model: keep the last fit.
        let Some((inv, atb, zz)) = normal_equations(z, hyp, &unknown.with_cells(above)) else { break };
        th = inv * atb;
        sse = (zz - atb.dot(&th)).max(0.0);
        completed = above;
    }
    Some(CensoredFit { sse, th, completed })
}

/// The residuals (observed minus predicted, normalised cells) of hypothesis `hyp` with coefficients
/// `th` over the known cells.
pub(super) fn residuals<'a>(
    z: &'a [[f64; GRID]; GRID],
    hyp: &'a Hypothesis,
    th: &'a nalgebra::SVector<f64, 5>,
    unknown: &'a Unknown,
) -> impl Iterator<Item = f64> + 'a {
    (0..GRID * GRID).filter(|&i| !unknown.has((i / GRID) as i32, (i % GRID) as i32)).map(move |i| {
        let pred: f64 = (0..5).map(|j| th[j] * hyp.feats[i][j]).sum();
        z[i / GRID][i % GRID] - pred
    })
}

/// A reading's verdict: (id, rotation, margin) or why it failed.
pub(super) type Reading = Result<(u32, usize, f64), Reject>;

/// Blur-aware decoding: every valid tag (16 IDs x 4 rotations) is a hypothesis for the whole 8x8
/// grid, and each is fitted to the normalised cell values with a linear cross-talk model
/// `z = a + b·P + c·NV + d·NH + e·ND`, where P is the hypothesis' own cell (1 = white), NV, NH and ND
/// the means of its vertical, horizontal and diagonal neighbours (the white paper outside the tag counts as white). Blur mixes each
/// cell with its neighbours — the model predicts exactly how much from the known cells — so a black
/// ID cell among white ones, lifted above a fixed threshold, still fits "black" better than "white".
/// Returns (id, rotation k, margin) when the best hypothesis explains every cell (largest residual
/// below `max_residual`·b) and is clearly better than the runner-up.
pub(super) fn model_decode(
    z: &[[f64; GRID]; GRID],
    max_residual: f64,
    max_ratio: f64,
    unknown: &Unknown,
) -> (Option<(u32, usize)>, Reading) {
    use nalgebra::SVector;
    let fits = fit_hypotheses(z, unknown);
    let mut best: Option<(f64, usize, SVector<f64, 5>)> = None; // (sse, hypothesis index, theta)
    let mut second = f64::INFINITY;
    for (hi, fit) in fits.iter().enumerate() {
        let Some((sse, th)) = *fit else { continue };
        match best {
            Some((bs, ..)) if sse >= bs => second = second.min(sse),
            _ => {
                if let Some((bs, ..)) = best {
                    second = second.min(bs);
                }
                best = Some((sse, hi, th));
            }
        }
    }
    let Some((sse, hi, th)) = best else { return (None, Err(Reject::NoHypothesisFits)) };
    let hyp = &hypotheses()[hi];
    let (id, k, b) = (hyp.id, hyp.k, th[1]);
    let worst = residuals(z, hyp, &th, unknown).map(f64::abs).fold(0.0, f64::max);
    let verdict = if b < 0.15 {
        Err(Reject::NoTagPattern)
    } else if worst > max_residual * b {
        Err(Reject::CellContradicts)
    } else {
        let ratio = (sse / second.max(1e-12)).sqrt();
        if ratio > max_ratio {
            Err(Reject::TwoTagsFit)
        } else {
            Ok((id, k, 1.0 - ratio))
        }
    };
    (Some((id, k)), verdict)
}
