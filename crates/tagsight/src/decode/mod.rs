//! Stage 4 — decoding: reads the 8x8 cells of a candidate quad at full resolution and says which tag it
//! is, how sure that is, or why it is no tag. The steps (docs/detect.md, "Decoding never lies") by file:
//!
//! * `sampling` — each cell's value (the mean of 3x3 bilinear samples over its central 40%), the
//!   paper one cell around the tag, the bloom estimate and the grids it gives (`Grids`, read once per
//!   quad), the black and white level planes;
//! * `model` — the blur-aware reading: every hypothesis (16 IDs x 4 rotations) fitted with a linear
//!   cross-talk model of each cell and its neighbours;
//! * `checks` — the threshold reading and the checks that no black ID cell could be hidden (bloom, the
//!   hidden-cell bound, corner lift, a toe in the tone curve, crushed blacks), and the two readings'
//!   agreement: a reading they accept is certain;
//! * `likelihood` — what the checks reject, read by the profile log-likelihood of every hypothesis:
//!   reported, with an unsure ID, when its orientation beats the other rotations by `tau_orientation`.
//!
//! The entry points are [`decode`] (and, in the crate, `decode_masked` with a prior and the cells
//! under an occluder unknown, `decode_grids` on cells already read, `soft_read`). Corners come back
//! TL, TR, BR, BL of the upright tag.

use crate::error::Reject;
use crate::homography::{apply, square_to_quad};
use crate::image::{sample_bilinear, ImageView};
use crate::tag::{self, GRID, ID_CELLS, ORIENT_CELLS, RING_CELLS};
use nalgebra::{Matrix3, Vector3};

mod checks;
mod likelihood;
mod model;
mod sampling;
#[cfg(test)]
mod tests;
mod tone;

use checks::*;
pub(crate) use likelihood::{rotation_prior, soft_read};
use model::*;
use sampling::*;
pub(crate) use sampling::{estimate_bloom, fit_plane, plane_at, quick_check, read_cells, Grids};
pub(crate) use tone::{corner_blur, tone_free_ll};

crate::params! {
    /// Parameters of the decode stage.
    pub struct DecodeParams {
        /// Minimum local white-minus-black contrast (gray levels) at the tag.
        min_contrast: f64 = 20.0,
        /// The quick test before the refine stage (`sampling::quick_check`, on the search's coarse
        /// corners): every one of the 8 always-white ring cells must have a point within `quick_reach`
        /// of its centre that reads at least this far from the border's level towards the ring's (0 ..
        /// 1, medians of one sample per cell). A dark patch where the white ring must be is no course
        /// tag, and most dark texture blobs the search returns have one: at 0.1 it rejects about a third
        /// of the quads that passed the contrast test (at 0.3 half), before their edge fit and reading,
        /// which were most of the time spent on them. Chosen on data: the found tags of the synthetic
        /// sets read 0.5 and more (0.74 and more on `hard_tilted`), but blurred and clipped stress
        /// renders that are still read, unsure, go lower: at 0.3, 19 of the stress sets' 11,357 unsure
        /// readings were lost, at 0.15 2, at 0.1 none; every synthetic set and Tag0.mp4 read the same at
        /// all three (docs/detect.md).
        quick_min_ring: f64 = 0.1,
        /// How far from a ring cell's centre (decimated pixels of the search: the coarse corners' error)
        /// the quick test looks for its white (a 3x3 pattern at this spacing). With centre samples alone
        /// (0), 14 px tilted tags' ring cells read the border (lowest value -0.15 on `hard_tilted`).
        quick_reach: f64 = 0.5,
        /// Minimum distance of every orientation and ID cell from the threshold, in units of the local
        /// black-to-white contrast.
        min_margin: f64 = 0.12,
        /// Minimum gap between the brightest border cell and the darkest ring cell, same units.
        min_gap: f64 = 0.25,
        /// Model decoding: the largest cell residual allowed, relative to the fitted cell contrast.
        max_residual: f64 = 0.45,
        /// Model decoding: the largest allowed ratio of RMS residuals, best hypothesis to runner-up.
        max_ratio: f64 = 0.6,
        /// A threshold reading this clean (margin, 0..1) stands even when the model cannot read the tag
        /// (strong bloom and saturation are outside the model).
        sure_margin: f64 = 0.4,
        /// Largest bloom (see `sampling::estimate_bloom`, measured-square units) at which a reading is trusted as
        /// it is. Over-exposure plus blur makes white grow into black; past about a third of a cell (0.04)
        /// a lone black ID cell between white ones can vanish altogether and read white, so the ID would
        /// be a guess (e.g. ID 14 read as 15). Past it the reading stands only if the hidden-cell bound
        /// clears it (`min_hidden_gap`); otherwise the quad is rejected rather than misread.
        max_bloom: f64 = 0.04,
        /// The largest normalised value (0 black .. 1 white) a black orientation corner may read. Blur
        /// lifts a lone black ID cell about twice as much (four white neighbours against two), and with
        /// clipped whites past the point where it reads white; 0.25 keeps such a cell below the midpoint.
        max_corner_lift: f64 = 0.25,
        /// A quad past `max_bloom` or `max_corner_lift` is still read when every ID cell that reads white
        /// is brighter, by this much (normalised units), than any black cell could read there (the bound
        /// measured on the border, see `checks::hidden_cell_bound`).
        min_hidden_gap: f64 = 0.15,
        /// How much more than the sum of its two one-sided border lifts a black orientation corner may read
        /// before the tone response is taken to have a toe (convex at the dark end), under which the
        /// hidden-cell bound is not trusted (see `checks::response_has_toe`).
        max_toe: f64 = 0.05,
        /// The deepest a white ID cell's centre may lie below the four points around it
        /// (`sampling::centre_dip`), as a fraction of the local contrast, before the cell is taken for a
        /// black one lost to blur and clipping (the reading is then suspect, as with bloom). The order
        /// of those five points survives any monotone tone curve. 0.06 on the stress sets (docs/detect.md):
        /// wrong certain IDs under S-curves 13 -> 10 in 900 renders, nothing else changed.
        max_dip: f64 = 0.06,
        /// Read the quads the checks above reject by likelihood (`likelihood::soft_read`): reported, with an unsure
        /// ID, when their orientation is certain; the checks' own unsure readings then need a certain
        /// orientation too. Off: the checks alone (their unsure readings without that condition).
        likelihood: bool = true,
        /// Likelihood reading (a quad the checks above reject): the orientation is accepted, and the tag
        /// reported with its candidate IDs, when the best rotation's log-likelihood beats every other
        /// rotation's by this many nats (see `likelihood::soft_read`; chosen on data for about 3e-6 false reports per
        /// candidate quad, docs/detect.md).
        tau_orientation: f64 = 18.0,
        /// Likelihood reading: the IDs within this many nats of the best one are its candidates (with the
        /// IDs it could be with black cells hidden). Such a reading is never certain on its own: a prior
        /// among the candidates, or one ID in use, makes it so. 50: on the stress sets every unsure reading
        /// then had the truth among its candidates (at 25, 17 of 434 did not).
        tau_id: f64 = 50.0,
        /// Likelihood reading: the largest anomaly (nats) one cell may show, its squared residual under the
        /// best hypothesis over twice the residuals' robust variance. A pattern that differs from a tag
        /// in one cell (a decoy) fits every other cell tightly and that one not at all (55-1400 nats on the
        /// synthetic decoys); blur the model does not capture spreads its misfit over many cells (at most
        /// 22 on Tag0, 46 on over-exposed renders).
        max_outlier: f64 = 20.0,
        /// Likelihood reading: the noise floor (fraction of the contrast) under the model's residuals, so
        /// that a crisp render's near-zero residuals do not make every ratio infinite.
        noise_floor: f64 = 0.02,
        /// A reading the checks accept is certain only when, under the tone-free image-formation model
        /// (`tone::tone_free_ll`: blur, a shift of the quad's edges, then any monotone tone response),
        /// every ID in use that it could be with black ID cells hidden fits worse by at least this many
        /// nats; otherwise those IDs are its candidates and it is unsure (0 = off). Run only where the
        /// tag's corners show a blur that could hide a cell (`min_corner_blur`). At 20, on the stress
        /// sets: 0 wrong certain IDs in 25,000 renders (25 with it off); on `Tag0.mp4` 373 of the 375
        /// certain readings stay certain (docs/detect.md, step 10).
        tau_certain: f64 = 20.0,
        /// The tone-free test (`tau_certain`) runs only where the tag's outer corners show a blur before
        /// the tone response above this (cells; `tone::corner_blur`: how far the image's level set
        /// through the edges bends inside each corner, as a tone curve cannot change). The 25 S-curve
        /// readings the checks got wrong bend 0.28-0.52 cells; Tag0's certain readings 0.15 in median,
        /// 0.24 at p90 and 0.35 at most; 0.2 keeps a margin of 0.08 below the smallest wrong one and
        /// tests 82 of Tag0's 375 (at 0.25: 34 tested, but a margin of 0.03; at 0.3 two wrong IDs get
        /// through).
        min_corner_blur: f64 = 0.2,
    }
}

/// A decoded tag.
#[derive(Clone, Debug, PartialEq)]
pub struct Decoded {
    /// The tag's ID (0..15).
    pub id: u32,
    /// Corners TL, TR, BR, BL of the upright tag.
    pub corners: [[f64; 2]; 4],
    /// Smallest distance of a cell (or half the border/ring gap) from the threshold, scaled to 0..1.
    pub margin: f64,
    /// Number of quarter turns (clockwise) that were undone.
    pub rotation: usize,
    /// The reading alone could not rule out IDs with hidden black cells; the ID is the expected one
    /// (`decode_expecting`).
    pub id_from_prior: bool,
}

/// Cells under an occluder (see [`crate::quad`]'s occluded borders): unknown, so excluded from the
/// level fits, the model fit and every score rather than counted as evidence. Bit `(r + 1) * 10 + (c + 1)`
/// is cell (r, c) for r, c in -1..=8: the tag's 8x8 cells and the ring of paper one cell outside it.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Unknown(pub u128);

impl Unknown {
    /// Every cell known.
    pub const NONE: Unknown = Unknown(0);

    /// Whether cell (r, c) (-1..=8 each) is unknown.
    #[inline]
    pub fn has(&self, r: i32, c: i32) -> bool {
        (-1..=8).contains(&r) && (-1..=8).contains(&c) && self.0 >> ((r + 1) * 10 + (c + 1)) & 1 == 1
    }

    /// Marks cell (r, c) unknown.
    pub fn set(&mut self, r: i32, c: i32) {
        if (-1..=8).contains(&r) && (-1..=8).contains(&c) {
            self.0 |= 1u128 << ((r + 1) * 10 + (c + 1));
        }
    }

    /// This set with the tag cells of `mask` added (bit r * 8 + c is cell (r, c) of the 8x8).
    pub(crate) fn with_cells(&self, mask: u64) -> Unknown {
        let mut u = *self;
        for i in (0..GRID * GRID).filter(|&i| mask >> i & 1 == 1) {
            u.set((i / GRID) as i32, (i % GRID) as i32);
        }
        u
    }

    /// The cells under the hidden stretches of the quad's sides (side i from corner i to corner i + 1 of
    /// the quad as given to the decoder, stretch `[t0, t1]` in fractions of the side, grown by `grow`):
    /// the paper cell outside and the two border cells inside along each stretch (an occluder at most
    /// 1.5 cells deep covers no more).
    pub fn from_hidden(hidden: &[Option<[f64; 2]>; 4], grow: f64) -> Unknown {
        let mut u = Unknown::NONE;
        let g = GRID as f64;
        for (side, h) in hidden.iter().enumerate() {
            let Some([t0, t1]) = *h else { continue };
            let (t0, t1) = (t0 - grow, t1 + grow);
            for j in -1..=8i32 {
                // Cell j along the side spans t in [j/8, (j+1)/8] measured from the side's first corner.
                let (a, b) = (j as f64 / g, (j + 1) as f64 / g);
                if b <= t0 || a >= t1 {
                    continue;
                }
                for depth in -1..=1i32 {
                    let (r, c) = match side {
                        0 => (depth, j),
                        1 => (j, 7 - depth),
                        2 => (7 - depth, 7 - j),
                        _ => (7 - j, depth),
                    };
                    u.set(r, c);
                }
            }
        }
        u
    }
}

/// Stage entry point: decodes the quad with corners clockwise on screen (any starting corner).
pub fn decode(img: &ImageView, corners: &[[f64; 2]; 4], params: &DecodeParams) -> Option<Decoded> {
    decode_verbose(img, corners, params).ok()
}

/// [`decode`], saying why a quad was rejected.
pub(crate) fn decode_verbose(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
) -> Result<Decoded, Reject> {
    decode_expecting(img, corners, params, None)
}

/// [`decode_verbose`] with prior knowledge: tag `expect` is known to be here (a tracker's prediction).
/// A quad too degraded to tell its ID from IDs with hidden black cells (strong bloom or lifted black
/// corners the hidden-cell bound cannot clear, crushed blacks, a toe in the tone curve; see
/// `read_with`) is then read anyway and accepted as `expect` when the reading is compatible with it:
/// the same orientation, and every ID cell that reads black black in `expect` too. Clean quads decode
/// as without a prior.
pub(crate) fn decode_expecting(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
    expect: Option<u32>,
) -> Result<Decoded, Reject> {
    decode_masked(img, corners, params, expect, &Unknown::NONE)
}

/// [`decode_expecting`] with the cells under an occluder unknown ([`Unknown`], cells as seen through
/// `corners` in the order given): left out of the level fits, the model and every check.
pub(crate) fn decode_masked(
    img: &ImageView,
    corners: &[[f64; 2]; 4],
    params: &DecodeParams,
    expect: Option<u32>,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    decode_grids(&Grids::read(img, corners, params, unknown)?, params, expect, unknown)
}

/// [`decode_masked`] on cells already read.
pub(crate) fn decode_grids(
    g: &Grids,
    params: &DecodeParams,
    expect: Option<u32>,
    unknown: &Unknown,
) -> Result<Decoded, Reject> {
    let mut first_err = None;
    for grid in &g.grids {
        let r = grid.as_ref().map_err(|e| *e).and_then(|grid| {
            let mut first = None;
            for white in grid.white_refs() {
                match read_with(grid, &white, params, expect, g.bloomed, unknown) {
                    Ok(d) => return Ok(d),
                    Err(e) => {
                        first.get_or_insert(e);
                    }
                }
            }
            Err(first.unwrap_or(Reject::NoWhiteReference))
        });
        match r {
            Ok(d) => return Ok(d),
            Err(e) => {
                first_err.get_or_insert(e);
            }
        }
    }
    Err(first_err.unwrap_or(Reject::CellsOutsideImage))
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;

    /// Renders tag `id` through `h` (unit square -> image), 8x8 supersampling, black 30 / white 220,
    /// with a white margin of one cell around it.
    pub fn render_tag(w: usize, hgt: usize, id: u32, h: &Matrix3<f64>) -> Vec<u8> {
        let pat = tag::pattern(id).unwrap();
        let hi = h.try_inverse().unwrap();
        crate::testutil::supersample(w, hgt, 8, |sx, sy| {
            let p = hi * Vector3::new(sx, sy, 1.0);
            let (u, v) = (p.x / p.z, p.y / p.z);
            if (0.0..1.0).contains(&u) && (0.0..1.0).contains(&v) && !pat[(v * 8.0) as usize][(u * 8.0) as usize] {
                30.0
            } else {
                220.0
            }
        })
    }
}
