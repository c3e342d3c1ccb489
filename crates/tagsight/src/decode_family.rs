//! Stage 4 for the standard marker families (AprilTag, ArUco, custom dictionaries): soft-decision
//! decoding of a refined quad by maximum likelihood over the family's codebook.
//!
//! The course tag keeps its own decoder ([`crate::decode`]); every other [`Family`] is read here:
//!
//! 1. **Cells.** Each cell of the layout is the mean of 3x3 bilinear samples over its central 40%,
//!    through the homography of the detected square (the cell's centre from [`Family::cell_centre`]).
//! 2. **Levels and noise.** The cells whose colour is known whatever the ID — the layout's black and
//!    white cells, and for families whose detected square is the outer edge of a black border (ArUco's)
//!    the ring of quiet-zone cells just outside it — give a black plane and a white plane over the
//!    marker (a lighting gradient moves both) and the noise: the RMS residual of those cells about their
//!    planes, at least `min_noise` of the contrast (blur makes neighbours bleed into each other, which
//!    the residuals of the border cells measure too).
//! 3. **Per-bit evidence.** Under the two-level Gaussian model a data cell reading `x` where the local
//!    levels are `b` and `w` has the log-likelihood ratio white : black
//!    `LLR = (w - b) (x - (b + w) / 2) / σ²`, clipped to `±max_cell_llr` so that one cell (a specular
//!    highlight, a smudge) cannot outvote the others.
//! 4. **Maximum likelihood.** The log-likelihood of code `c` read at rotation `k` is, up to a constant,
//!    `½ Σ_i s_i LLR_i` (`s_i = ±1` its bits): the best hypothesis is the one that minimises the sum of
//!    `|LLR_i|` over the bits where it disagrees with the hard reading. Every code is precomputed in its
//!    four rotations once per family ([`FamilyDecoder::new`]); a popcount pass finds the hypotheses
//!    within `max(min_hamming, max_hamming + 1)` bits of the hard reading, whose penalties are summed
//!    exactly. Any other hypothesis disagrees in more bits, so its penalty is at least the sum of that
//!    many + 1 smallest `|LLR_i|`: `llr_margin`, the log-likelihood ratio of the best hypothesis to the
//!    runner-up, is exact when the runner-up is within that distance and a lower bound otherwise.
//!
//! A quad is accepted when its contrast is at least `min_contrast`, at most `max_structure_errors` of
//! the known cells read the wrong colour, the chosen code's hard-bit Hamming distance is at most the
//! family's maximum correction (`max_hamming`, see [`FamilyDecodeParams`]), the evidence against the
//! corrected bits is at most `max_correction_llr`, the data cells are on average within `max_misfit`
//! of their code's levels and the `llr_margin` is at least `min_llr_margin`.

use crate::decode::{fit_plane, plane_at};
use crate::family::{Cell, Family};
use crate::homography::{apply, square_to_quad};
use crate::image::{sample_bilinear, ImageView};
use nalgebra::Matrix3;
use std::sync::Arc;

crate::params! {
    /// Parameters of the family decode stage ([`crate::decode_family`]).
    pub struct FamilyDecodeParams {
        /// Largest number of hard-bit errors corrected; -1 = the family's default: AprilTag 3's 2 for its
        /// families, OpenCV's `maxCorrectionBits` for its dictionaries, each capped at
        /// `(min_hamming - 1) / 2` so that a correction is never ambiguous.
        max_hamming: i32 = -1,
        /// Smallest log-likelihood ratio (nats) of the best code and rotation to the runner-up: 15, one and
        /// a half sure cells (`max_cell_llr`). Chosen on the decoys of tests/test_family_detect.py: at 10
        /// (one sure cell) tag16h5 read OpenCV's 4x4 markers as its own with two corrections, and random
        /// textures gave aruco_4x4_250 readings one cell from two codes.
        min_llr_margin: f64 = 15.0,
        /// Clip of one cell's log-likelihood ratio (nats).
        max_cell_llr: f64 = 10.0,
        /// Largest total |LLR| (nats) of the corrected bits: one sure cell (`max_cell_llr`) and a weak one,
        /// or several weak ones (blur, noise). A clean marker of another family with the same grid lies
        /// sure bits away from any code: at 25 (two sure cells) tag36h11 markers were read by
        /// aruco_mip_36h12 (which corrects 5 bits) and OpenCV's 5x5 markers by tag25h9.
        max_correction_llr: f64 = 15.0,
        /// Noise floor: the model's sigma is at least this fraction of the black-to-white contrast.
        min_noise: f64 = 0.15,
        /// Minimum white-minus-black contrast (gray levels) of the known cells.
        min_contrast: f64 = 20.0,
        /// The refine stage stops after its first pass for a quad whose reading there is more than the
        /// maximum correction plus this many data cells, each reading clearly the other colour, from
        /// every code (`FamilyDecoder::could_read`): refining further cannot make it read. Chosen on the
        /// bench sets: at 0 or 1, one 29 px marker of the hard set's background (read with one
        /// corrected bit after the full refinement) was lost; at 2 every set and photo reads as without
        /// the gate, and the detector takes 0.82-0.85x the time on the tag36h11 sets (most quads are
        /// texture, and the later passes were most of their time). A border that does not read as the
        /// family's is judged by the same count (its data cells are read all the same): on six synthetic
        /// sets and `apriltag_test` that stopped 80% of the quads that were refined in full and then
        /// did not read, and no marker (docs/families.md).
        first_pass_bits: u32 = 2,
        /// Largest fraction of the known cells (border, white ring) allowed to read the wrong colour.
        max_structure_errors: f64 = 0.15,
        /// Largest mean distance of the data cells from the level their code gives them (0 black .. 1
        /// white, after sharpening; beyond the level counts as on it): a grid of another size (a 5x5 marker sampled as a 4x4 one) puts many
        /// cells between two and reads half-tones that no code explains.
        max_misfit: f64 = 0.25,
        /// Largest fraction of the data cells whose 3x3 samples (over the central 40%) spread over more than
        /// half the contrast, for cells of at least 4 px: a grid of another size puts cell edges inside
        /// the sampled cells (tag36h11 seen as aruco_4x4_50 reads a third of its data cells on edges).
        max_cell_spread: f64 = 0.3,
        /// Once the ID is known, measure the edges again only where the border is two cells thick (the cell
        /// inside it has its colour), against the blurred inner edge of a one-cell border pulling the
        /// outer edge's centroid (detector stage; see `FamilyDecoder::thick_border`). Off: on the tag36h11
        /// synth sets it gave no gain (hard: corner RMS median 0.110 -> 0.127 px, hard_tilted 0.153 ->
        /// 0.149, standard 0.0105 -> 0.013; exact on crisp blurred sheets either way).
        thick_border_refine: bool = false,
        /// The search's threshold level (1/256 of the way from a neighbourhood's min to its max) when the
        /// course tag is not among the families read (with it, `threshold_level_256`, 44%, applies).
        /// 128 = AprilTag's midpoint: decimated by 2, the one-cell black border of a 22-26 px marker next
        /// to white data cells averages to about the 44% level and breaks up; at 50% the search keeps 7 more
        /// of the 30 ChArUco markers of aruco_photos, +3% recall on hard_tilted, 2 fewer of the 47
        /// apriltag_test tags.
        threshold_level_256: u32 = 128,
        /// Sharpening of the cell values before they are read: each cell plus this times the sum of its
        /// differences from its 4 neighbours (AprilTag 3's `decode_sharpening`, 0.25 there too).
        sharpening: f64 = 0.25,
        /// Also read markers cut by the image's edge (the dark families): found from the lines of their
        /// sides inside the image (each at least half seen; a corner outside is where its sides' lines
        /// meet), the cells outside the image unknown: no evidence, as under a cover.
        read_cut: bool = true,
    }
}

/// A family prepared for decoding: its known cells, data cells and every code in its four rotations.
#[derive(Debug, Clone)]
pub struct FamilyDecoder {
    /// The family.
    pub family: Arc<Family>,
    /// (rotated code, id, rotation) of every distinct hypothesis: a code equal to one of its own
    /// rotations appears once.
    table: Vec<(u64, u32, u8)>,
    /// (quad u, quad v) of every cell of the layout grown by one cell each way, row-major.
    grid: Vec<(f64, f64)>,
    /// (quad u, quad v, data bit, grid index) of every data cell.
    data: Vec<(f64, f64, u16, usize)>,
    /// (quad u, quad v, white, grid index) of every cell of known colour in the layout.
    known: Vec<(f64, f64, bool, usize)>,
    /// (quad u, quad v, grid index) of the quiet-zone cells (white by convention; only for families whose
    /// square is the outer edge of a black border).
    quiet: Vec<(f64, f64, usize)>,
}

/// A marker read by [`FamilyDecoder::decode`].
#[derive(Clone, Debug, PartialEq)]
pub struct FamilyDecoded {
    /// The ID.
    pub id: u32,
    /// Quarter turns (clockwise) of the marker in the image relative to the quad's first corner.
    pub rotation: usize,
    /// Corners TL, TR, BR, BL of the upright marker (the detected square's).
    pub corners: [[f64; 2]; 4],
    /// Hard-bit disagreements between the reading and the chosen code.
    pub hamming: u32,
    /// AprilTag's decision margin (gray levels): the smaller of the mean distance of the white-read data
    /// bits above the local threshold and of the black-read ones below it.
    pub decision_margin: f64,
    /// Log-likelihood ratio (nats) of the chosen code and rotation to the next best (a lower bound,
    /// see the module documentation).
    pub llr_margin: f64,
    /// The weakest data cell's distance from the local threshold relative to the contrast, scaled to
    /// 0..1 (1 = every cell as black or white as the known cells), as the course decoder's margin.
    pub margin: f64,
}

/// A data cell reads clearly one colour below this (0 black .. 1 white) or above one minus it (see
/// [`FamilyDecoder::could_read`]).
const CLEAR_LO: f64 = 0.25;

/// Mean and spread (max - min) of 3x3 bilinear samples over the central 40% of the cell centred at
/// quad coordinates (u, v), cells `cell` wide (quad units).
fn cell_mean(img: &ImageView, h: &Matrix3<f64>, u: f64, v: f64, cell: f64) -> Option<(f64, f64)> {
    let mut acc = 0.0;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    // The samples' homogeneous points step by fixed vectors across the 3x3 pattern: one product here,
    // then additions (the grid is read for every candidate quad).
    let d = 0.2 * cell;
    let row = |k: usize| [h[(k, 0)], h[(k, 1)], h[(k, 2)]];
    let (r0, r1, r2) = (row(0), row(1), row(2));
    let at = |r: [f64; 3], a: f64, b: f64| r[0] * a + r[1] * b + r[2];
    let base = [at(r0, u - d, v - d), at(r1, u - d, v - d), at(r2, u - d, v - d)];
    let (su, sv) = ([r0[0] * d, r1[0] * d, r2[0] * d], [r0[1] * d, r1[1] * d, r2[1] * d]);
    let mut pts = [[0.0f64; 2]; 9];
    for j in 0..3 {
        for i in 0..3 {
            let (fi, fj) = (i as f64, j as f64);
            let q = |k: usize| base[k] + fi * su[k] + fj * sv[k];
            let w = q(2);
            if !(w.abs() > 1e-12) {
                return None;
            }
            pts[3 * j + i] = [q(0) / w, q(1) / w];
        }
    }
    // All inside (the usual case): sampled without a test and an `Option` per sample.
    let inside = crate::image::inside_for_bilinear(img, &pts.map(|p| p[0]), &pts.map(|p| p[1]));
    for p in pts {
        let x = if inside { crate::image::bilinear_inside(img, p[0], p[1]) } else { sample_bilinear(img, p[0], p[1])? };
        acc += x;
        lo = lo.min(x);
        hi = hi.max(x);
    }
    Some((acc / 9.0, hi - lo))
}

impl FamilyDecoder {
    /// Prepares `family`: its cells in the detected square's coordinates and its codes in four rotations.
    pub fn new(family: Arc<Family>) -> Self {
        let fam = &*family;
        let mut data = Vec::with_capacity(fam.nbits);
        let mut known = Vec::new();
        let mut quiet = Vec::new();
        let mut grid = Vec::new();
        let n = fam.size;
        let (q, off) = (fam.quad_cells as f64, fam.quad_offset as f64);
        // The layout grown by a ring of cells: the quiet zone of ArUco-style markers, the neighbours of
        // the outer cells for the sharpening.
        for gr in 0..n + 2 {
            for gc in 0..n + 2 {
                let (u, v) = ((gc as f64 - 0.5 - off) / q, (gr as f64 - 0.5 - off) / q);
                let gi = grid.len();
                grid.push((u, v));
                if gr == 0 || gc == 0 || gr == n + 1 || gc == n + 1 {
                    if !fam.reversed && fam.quad_offset == 0 {
                        quiet.push((u, v, gi));
                    }
                    continue;
                }
                match fam.cell(gr - 1, gc - 1) {
                    Cell::Black => known.push((u, v, false, gi)),
                    Cell::White => known.push((u, v, true, gi)),
                    Cell::Bit(b) => data.push((u, v, b, gi)),
                    Cell::Ignore => {}
                }
            }
        }
        let mut table = Vec::with_capacity(4 * fam.ncodes());
        for (id, &code) in fam.codes.iter().enumerate() {
            let rots = [0, 1, 2, 3].map(|k| fam.rotated_code(code, k));
            for k in 0..4 {
                if rots[..k].contains(&rots[k]) {
                    continue;
                }
                table.push((rots[k], id as u32, k as u8));
            }
        }
        Self { family, table, grid, data, known, quiet }
    }

    /// Keeps only the codes of `ids` as hypotheses (the IDs in use, as choosing a smaller dictionary:
    /// the maximum-likelihood choice among fewer codes corrects more, and other IDs are never reported).
    /// Returns how many of `ids` are IDs of this family.
    pub fn restrict(&mut self, ids: &[u32]) -> usize {
        let n = self.family.ncodes() as u32;
        self.table.retain(|(_, id, _)| ids.contains(id));
        ids.iter().filter(|&&i| i < n).count()
    }

    /// The maximum correction in force: `max_hamming` if >= 0, else the family's default (its
    /// `max_correction`, at most `(min_hamming - 1) / 2`).
    pub fn max_hamming(&self, params: &FamilyDecodeParams) -> u32 {
        if params.max_hamming >= 0 {
            params.max_hamming as u32
        } else {
            self.family.max_correction.min(self.family.min_hamming.saturating_sub(1) / 2)
        }
    }

    /// Where along the detected square's edges the cell just inside its outer ring has the ring's
    /// colour (a black border two cells thick, or a reversed family's white ring with a white data cell
    /// inside it), for marker `id` whose upright corners are `corners`: `keep(edge, point)` for
    /// [`crate::refine::refine_where`] on those corners (edge 0 = top, TL to TR; 1 = right; 2 = bottom;
    /// 3 = left). A point within 0.3 cell of a cell of the other colour is not kept. None for an
    /// unknown ID or a degenerate quad.
    pub fn thick_border(&self, id: u32, corners: &[[f64; 2]; 4]) -> Option<impl Fn(usize, [f64; 2]) -> bool> {
        let fam = &*self.family;
        let cells = fam.cells_of(id as usize, 0).ok()?;
        let hinv = square_to_quad(corners)?.try_inverse()?;
        let (n, o, q) = (fam.size, fam.quad_offset, fam.quad_cells);
        Some(move |edge: usize, p: [f64; 2]| {
            let Some([u, v]) = apply(&hinv, p) else { return false };
            let t = match edge {
                0 => u,
                1 => v,
                2 => 1.0 - u,
                _ => 1.0 - v,
            };
            let qf = q as f64;
            [-0.3, 0.0, 0.3].iter().all(|dt| {
                let k = t * qf + dt;
                // Near the corners the ring runs along the edge: only the middle cells count.
                if !(1.0..qf - 1.0).contains(&k) {
                    return false;
                }
                let k = k as usize;
                // (ring cell, inner cell) at step k along the edge.
                let (ring, inner) = match edge {
                    0 => ((o, o + k), (o + 1, o + k)),
                    1 => ((o + k, o + q - 1), (o + k, o + q - 2)),
                    2 => ((o + q - 1, o + q - 1 - k), (o + q - 2, o + q - 1 - k)),
                    _ => ((o + q - 1 - k, o), (o + q - 1 - k, o + 1)),
                };
                let ring = cells[ring.0 * n + ring.1];
                ring.is_some() && ring == cells[inner.0 * n + inner.1]
            })
        })
    }

    /// The cell means of the grown grid (`None` outside the image), sharpened: each cell plus
    /// `sharpening` times its difference from its 4-neighbours (AprilTag 3's `decode_sharpening`), which
    /// undoes part of the blur that pulls a lone cell towards its neighbours' colour.
    fn read_grid(&self, img: &ImageView, h: &Matrix3<f64>, cell: f64, sharpening: f64) -> (Vec<Option<f64>>, Vec<f64>) {
        let both: Vec<Option<(f64, f64)>> = self.grid.iter().map(|&(u, v)| cell_mean(img, h, u, v, cell)).collect();
        let spread: Vec<f64> = both.iter().map(|b| b.map_or(0.0, |b| b.1)).collect();
        let raw: Vec<Option<f64>> = both.iter().map(|b| b.map(|b| b.0)).collect();
        if sharpening == 0.0 {
            return (raw, spread);
        }
        let m = self.family.size + 2;
        let mut out = raw.clone();
        for r in 0..m {
            for c in 0..m {
                let Some(x) = raw[r * m + c] else { continue };
                let mut acc = 0.0;
                let mut k = 0.0;
                let nbrs = [(r.wrapping_sub(1), c), (r + 1, c), (r, c.wrapping_sub(1)), (r, c + 1)];
                for (rr, cc) in nbrs {
                    if rr < m && cc < m {
                        if let Some(y) = raw[rr * m + cc] {
                            acc += x - y;
                            k += 1.0;
                        }
                    }
                }
                if k > 0.0 {
                    out[r * m + c] = Some(x + sharpening * acc * 4.0 / k);
                }
            }
        }
        (out, spread)
    }

    /// A cheap test before refinement: the known black cells are darker than the known white ones (or
    /// the quiet zone) by at least 0.8 `min_contrast`, on medians of one sample per cell.
    pub fn quick_check(&self, img: &ImageView, corners: &[[f64; 2]; 4], min_contrast: f64) -> bool {
        let Some(h) = square_to_quad(corners) else { return false };
        let value = |u: f64, v: f64| apply(&h, [u, v]).and_then(|p| sample_bilinear(img, p[0], p[1]));
        let mut black = Vec::with_capacity(self.known.len());
        let mut white = Vec::with_capacity(self.known.len() + self.quiet.len());
        for &(u, v, wh, _) in &self.known {
            // Cells outside the image (a marker cut by its edge) say nothing; the decoder decides.
            let Some(x) = value(u, v) else { continue };
            if wh {
                white.push(x);
            } else {
                black.push(x);
            }
        }
        for &(u, v, _) in &self.quiet {
            if let Some(x) = value(u, v) {
                white.push(x);
            }
        }
        if black.is_empty() || white.is_empty() {
            return false;
        }
        median(&mut white) - median(&mut black) > 0.8 * min_contrast
    }

    /// Decodes the refined quad `corners` (clockwise on screen, any first corner); the error says why
    /// it is not a marker of this family.
    pub fn decode(
        &self,
        img: &ImageView,
        corners: &[[f64; 2]; 4],
        params: &FamilyDecodeParams,
    ) -> Result<FamilyDecoded, &'static str> {
        self.decode_hidden(img, corners, &[None; 4], params)
    }

    /// [`FamilyDecoder::decode`] with parts of the border covered (an occluder, see
    /// [`crate::quad::Quad::hidden`]: side i from corner i to corner i + 1 of `corners`, stretch `[t0, t1]`
    /// in fractions of the side): the cells under each hidden stretch, grown by a cell along the side and
    /// from a cell and a half outside it to two cells in (a cover at most 1.5 cells deep, half a cell of
    /// blur), are unknown — left out of the level planes and the structure check, and their bits carry no
    /// evidence (LLR 0, left out of the Hamming count), so a code that differs from the reading only there
    /// ties with it rather than losing.
    pub fn decode_hidden(
        &self,
        img: &ImageView,
        corners: &[[f64; 2]; 4],
        hidden: &[Option<[f64; 2]>; 4],
        params: &FamilyDecodeParams,
    ) -> Result<FamilyDecoded, &'static str> {
        self.read(img, corners, hidden, params).map_err(|e| e.0)
    }

    /// Whether refining `corners` further could make the quad read: false only when its reading is far
    /// from every code — more than the maximum correction even counting only the data cells that read
    /// clearly one colour (in the outer quarters of the black-to-white range), which corners moved by a
    /// fraction of a pixel do not turn; the error is then the reading's reason. The detector asks this
    /// of the refine stage's first pass.
    pub fn could_read(
        &self,
        img: &ImageView,
        corners: &[[f64; 2]; 4],
        hidden: &[Option<[f64; 2]>; 4],
        params: &FamilyDecodeParams,
    ) -> Result<(), &'static str> {
        match self.read(img, corners, hidden, params) {
            Err((e, Some(clear))) if clear > self.max_hamming(params) + params.first_pass_bits => Err(e),
            _ => Ok(()),
        }
    }

    /// [`FamilyDecoder::decode_hidden`]; a rejection also carries, once the data cells were read, the
    /// fewest data cells that read clearly the other colour than some code's (see [`Self::could_read`]).
    fn read(
        &self,
        img: &ImageView,
        corners: &[[f64; 2]; 4],
        hidden: &[Option<[f64; 2]>; 4],
        params: &FamilyDecodeParams,
    ) -> Result<FamilyDecoded, (&'static str, Option<u32>)> {
        let fam = &*self.family;
        let h = square_to_quad(corners).ok_or(("degenerate quad", None))?;
        let cell = 1.0 / fam.quad_cells as f64;
        let covered = |u: f64, v: f64| -> bool {
            hidden.iter().enumerate().any(|(side, st)| {
                let Some([t0, t1]) = *st else { return false };
                let (t, depth) = match side {
                    0 => (u, v),
                    1 => (v, 1.0 - u),
                    2 => (1.0 - u, 1.0 - v),
                    _ => (1.0 - v, u),
                };
                (t0 - cell..=t1 + cell).contains(&t) && (-1.5 * cell..=2.0 * cell).contains(&depth)
            })
        };
        let (g, spread) = self.read_grid(img, &h, cell, params.sharpening);
        // A marker with a stretch of its border unseen may be cut by the image's edge: its cells outside
        // the image are unknown, as those under a cover (one seen whole has none outside: an error below).
        let cut = hidden.iter().any(Option::is_some);
        let outside: Vec<bool> = g.iter().map(|x| cut && x.is_none()).collect();
        let covered = |u: f64, v: f64, gi: usize| covered(u, v) || outside[gi];
        // Known cells and quiet zone.
        let mut black = Vec::with_capacity(self.known.len());
        let mut white = Vec::with_capacity(self.known.len() + self.quiet.len());
        for &(u, v, wh, gi) in self.known.iter().filter(|k| !covered(k.0, k.1, k.3)) {
            let Some(x) = g[gi] else {
                if wh {
                    continue;
                }
                return Err(("marker cells outside the image", None));
            };
            if wh {
                white.push((u, v, x));
            } else {
                black.push((u, v, x));
            }
        }
        let nknown = white.len();
        for &(u, v, gi) in self.quiet.iter().filter(|q| !covered(q.0, q.1, q.2)) {
            if let Some(x) = g[gi] {
                white.push((u, v, x));
            }
        }
        if black.len() < 3 || white.len() < 3 {
            return Err(("too few cells of known colour in the image", None));
        }
        let bp = fit_plane(&black);
        let wp = fit_plane(&white);
        let (bu, bv) = mean_uv(&black);
        let (wu, wv) = mean_uv(&white);
        let contrast =
            0.5 * (plane_at(&wp, bu, bv) - plane_at(&bp, bu, bv) + plane_at(&wp, wu, wv) - plane_at(&bp, wu, wv));
        if !(contrast >= params.min_contrast) {
            return Err(("too little contrast", None));
        }
        // Structure: the layout's own known cells on the right side of the local threshold.
        let mut wrong = 0usize;
        let mut ss = 0.0;
        for &(u, v, x) in &black {
            let (b, w) = (plane_at(&bp, u, v), plane_at(&wp, u, v));
            wrong += (x > 0.5 * (b + w)) as usize;
            ss += (x - b) * (x - b);
        }
        for (k, &(u, v, x)) in white.iter().enumerate() {
            let (b, w) = (plane_at(&bp, u, v), plane_at(&wp, u, v));
            if k < nknown {
                wrong += (x < 0.5 * (b + w)) as usize;
            }
            ss += (x - w) * (x - w);
        }
        let nk = black.len() + nknown;
        // A border that does not read as the family's is the verdict, but only once the data cells are
        // read too: the refine stage's gate asks how far they are from every code (`could_read`), and a
        // scout pass's corners can leave a real marker's border wrong where its data cells are not.
        let structure_bad = wrong as f64 > params.max_structure_errors * nk as f64;
        let dof = (black.len() + white.len()).saturating_sub(6).max(1) as f64;
        let sigma = (ss / dof).sqrt().max(params.min_noise * contrast).max(1.0);
        let inv_var = 1.0 / (sigma * sigma);
        // Data cells: hard bits, clipped LLRs, AprilTag's decision margin, the weakest cell.
        let nb = fam.nbits;
        let mut llr = [0.0f64; 64];
        let mut z = [0.0f64; 64];
        let mut hard = 0u64;
        let (mut wsum, mut wn, mut bsum, mut bn) = (0.0, 0usize, 0.0, 0usize);
        let mut weakest = f64::INFINITY;
        let mut known_bits = u64::MAX >> (64 - nb);
        let mut clear_bits = 0u64;
        for &(u, v, bit, gi) in &self.data {
            if covered(u, v, gi) {
                known_bits &= !(1u64 << (nb - 1 - bit as usize));
                z[bit as usize] = f64::NAN;
                continue;
            }
            let x = g[gi].ok_or(("marker cells outside the image", None))?;
            let (b, w) = (plane_at(&bp, u, v), plane_at(&wp, u, v));
            let d = x - 0.5 * (b + w);
            let l = ((w - b) * d * inv_var).clamp(-params.max_cell_llr, params.max_cell_llr);
            llr[bit as usize] = l;
            z[bit as usize] = (x - b) / (w - b).max(1e-9);
            if d > 0.0 {
                hard |= 1u64 << (nb - 1 - bit as usize);
                wsum += d;
                wn += 1;
            } else {
                bsum -= d;
                bn += 1;
            }
            weakest = weakest.min(d.abs() / (w - b).max(1e-9));
            let zc = z[bit as usize];
            if !(CLEAR_LO..=1.0 - CLEAR_LO).contains(&zc) {
                clear_bits |= 1u64 << (nb - 1 - bit as usize);
            }
        }
        let decision_margin = match (wn, bn) {
            (0, 0) => 0.0,
            (0, _) => bsum / bn as f64,
            (_, 0) => wsum / wn as f64,
            _ => (wsum / wn as f64).min(bsum / bn as f64),
        };
        let max_h = self.max_hamming(params);
        let cut = fam.min_hamming.max(max_h + 1);
        // Penalty of a hypothesis: sum of |LLR| over the bits where it disagrees with the hard reading.
        let penalty = |mask: u64| -> f64 {
            let mut m = mask;
            let mut s = 0.0;
            while m != 0 {
                let i = m.trailing_zeros() as usize;
                s += llr[nb - 1 - i].abs();
                m &= m - 1;
            }
            s
        };
        let mut best: Option<(f64, usize, u32)> = None; // (penalty, table index, hamming)
        let mut second = f64::INFINITY;
        let mut min_hard = u32::MAX;
        let mut min_clear = u32::MAX;
        for (t, &(code, _, _)) in self.table.iter().enumerate() {
            let mask = (hard ^ code) & known_bits;
            let d = mask.count_ones();
            min_hard = min_hard.min(d);
            min_clear = min_clear.min((mask & clear_bits).count_ones());
            if d > cut {
                continue;
            }
            let p = penalty(mask);
            match best {
                Some((bp, _, _)) if p >= bp => second = second.min(p),
                _ => {
                    if let Some((bp, _, _)) = best {
                        second = second.min(bp);
                    }
                    best = Some((p, t, d));
                }
            }
        }
        if structure_bad {
            return Err(("the border does not read as the family's", Some(min_clear)));
        }
        if min_hard > max_h {
            return Err(("no code within the maximum correction", Some(min_clear)));
        }
        let (p1, t, d1) = best.ok_or(("no code within the maximum correction", Some(min_clear)))?;
        if d1 > max_h {
            return Err(("the most likely code needs more than the maximum correction", Some(min_clear)));
        }
        if p1 > params.max_correction_llr {
            return Err(("the corrected cells read clearly the other colour", Some(min_clear)));
        }
        // Hypotheses farther than `cut` bits: at least the cut + 1 smallest |LLR|.
        let mut mags: Vec<f64> = self.data.iter().map(|&(_, _, b, _)| llr[b as usize].abs()).collect();
        mags.sort_unstable_by(|a, b| a.partial_cmp(b).unwrap());
        let bound: f64 = mags.iter().take(cut as usize + 1).sum();
        let llr_margin = second.min(bound) - p1;
        if !(llr_margin >= params.min_llr_margin) {
            return Err(("the runner-up code is too likely", Some(min_clear)));
        }
        let (code, id, k) = self.table[t];
        let k = k as usize;
        let seen = (0..nb).filter(|&i| !z[i].is_nan());
        let misfit =
            seen.clone().map(|i| (z[i].clamp(0.0, 1.0) - ((code >> (nb - 1 - i)) & 1) as f64).abs()).sum::<f64>()
                / seen.count().max(1) as f64;
        if misfit > params.max_misfit {
            return Err(("the data cells fit neither level", Some(min_clear)));
        }
        // Cells of at least 4 px: their central 40% is uniform on a marker of this grid, whatever the
        // blur; smaller cells are not tested (blur alone makes their samples spread).
        let side = (0..4)
            .map(|i| {
                ((corners[i][0] - corners[(i + 1) % 4][0]).powi(2) + (corners[i][1] - corners[(i + 1) % 4][1]).powi(2))
                    .sqrt()
            })
            .fold(f64::INFINITY, f64::min);
        if side / fam.quad_cells as f64 >= 4.0 {
            let split = self.data.iter().filter(|d| !covered(d.0, d.1, d.3) && spread[d.3] > 0.5 * contrast).count();
            if split as f64 > params.max_cell_spread * nb as f64 {
                return Err(("cells split by edges: not this family's grid", Some(min_clear)));
            }
        }
        let mut out = *corners;
        for (j, o) in out.iter_mut().enumerate() {
            *o = corners[(j + k) % 4];
        }
        Ok(FamilyDecoded {
            id,
            rotation: k,
            corners: out,
            hamming: d1,
            decision_margin,
            llr_margin,
            margin: (2.0 * weakest).min(1.0),
        })
    }
}

fn mean_uv(pts: &[(f64, f64, f64)]) -> (f64, f64) {
    let n = pts.len().max(1) as f64;
    (pts.iter().map(|p| p.0).sum::<f64>() / n, pts.iter().map(|p| p.1).sum::<f64>() / n)
}

fn median(a: &mut [f64]) -> f64 {
    a.sort_unstable_by(|x, y| x.partial_cmp(y).unwrap());
    a[a.len() / 2]
}

#[cfg(test)]
pub(crate) mod tests_support {
    use super::*;
    use nalgebra::Vector3;

    /// Renders marker `id` of `fam` turned `rotation` quarter turns, its detected square mapped to the
    /// image by `h`, 8x8 supersampled, black 30 / white 220, paper (220) around it.
    pub fn render_marker(w: usize, hgt: usize, fam: &Family, id: usize, rotation: usize, h: &Matrix3<f64>) -> Vec<u8> {
        let cells = fam.cells_of(id, rotation).unwrap();
        let hi = h.try_inverse().unwrap();
        let (n, q, off) = (fam.size as f64, fam.quad_cells as f64, fam.quad_offset as f64);
        crate::testutil::supersample(w, hgt, 8, |sx, sy| {
            let p = hi * Vector3::new(sx, sy, 1.0);
            let (c, r) = (p.x / p.z * q + off, p.y / p.z * q + off);
            let white = if (0.0..n).contains(&c) && (0.0..n).contains(&r) {
                cells[r as usize * fam.size + c as usize].unwrap_or(true)
            } else {
                true
            };
            if white {
                220.0
            } else {
                30.0
            }
        })
    }
}

#[cfg(test)]
mod tests {
    use super::tests_support::render_marker;
    use super::*;
    use crate::family::lookup;

    fn decoder(name: &str) -> FamilyDecoder {
        FamilyDecoder::new(Arc::new(lookup(name).unwrap().clone()))
    }

    #[test]
    fn cells_under_a_cover_are_unknown() {
        // tag36h11 ID 5 with a black cover over the top-left corner, 2 cells deep and 3.5 cells along
        // both sides: several white data cells read black, more than the 2 bits AprilTag corrects. As
        // evidence they reject the marker; as unknown cells (the quad's hidden stretches) they let it read,
        // with no bit counted against it.
        let dec = decoder("tag36h11");
        let fam = &dec.family;
        let s = 80.0 * fam.quad_cells as f64 / (fam.size + 2) as f64;
        let base = [
            [48.0 - s / 2.0, 48.0 - s / 2.0],
            [48.0 + s / 2.0, 48.0 - s / 2.0],
            [48.0 + s / 2.0, 48.0 + s / 2.0],
            [48.0 - s / 2.0, 48.0 + s / 2.0],
        ];
        let h = square_to_quad(&base).unwrap();
        let mut img = render_marker(96, 96, fam, 5, 0, &h);
        let cell = s / fam.quad_cells as f64;
        // An L-shaped cover, from a cell outside the corner to 2 cells in, 3.5 cells along each side.
        for y in 0..96usize {
            for x in 0..96usize {
                let (u, v) = ((x as f64 - base[0][0]) / cell, (y as f64 - base[0][1]) / cell);
                if (-1.0..3.5).contains(&u) && (-1.0..3.5).contains(&v) && (u < 2.0 || v < 2.0) {
                    img[y * 96 + x] = 30;
                }
            }
        }
        let view = ImageView::gray(&img, 96, 96).unwrap();
        let p = FamilyDecodeParams::default();
        assert!(dec.decode(&view, &base, &p).is_err(), "the cover as evidence");
        let t = 3.5 / fam.quad_cells as f64;
        let hidden = [Some([0.0, t]), None, None, Some([1.0 - t, 1.0])];
        let d = dec.decode_hidden(&view, &base, &hidden, &p).expect("the cover as unknown cells");
        assert_eq!((d.id, d.hamming), (5, 0));
    }

    #[test]
    fn decodes_ids_in_every_rotation_and_start() {
        for name in ["tag36h11", "aruco_4x4_50", "tag16h5", "aruco_original", "tagstandard41h12", "tagcircle21h7"] {
            let dec = decoder(name);
            let fam = &dec.family;
            // The detected square, slightly warped, with the whole layout and a cell of paper inside.
            let s = 80.0 * fam.quad_cells as f64 / (fam.size + 2) as f64;
            let base = [
                [48.0 - s / 2.0, 47.0 - s / 2.0],
                [49.0 + s / 2.0, 46.0 - s / 2.0],
                [47.5 + s / 2.0, 48.0 + s / 2.0],
                [47.0 - s / 2.0, 49.0 + s / 2.0],
            ];
            let h = square_to_quad(&base).unwrap();
            let ids: Vec<usize> = (0..fam.ncodes()).step_by((fam.ncodes() / 7).max(1)).collect();
            for &id in &ids {
                for rot in 0..4 {
                    let img = render_marker(96, 96, fam, id, rot, &h);
                    let view = ImageView::gray(&img, 96, 96).unwrap();
                    for start in 0..4 {
                        let mut q = base;
                        q.rotate_left(start);
                        let d = dec.decode(&view, &q, &FamilyDecodeParams::default());
                        if fam.symmetric.contains(&(id as u32)) {
                            assert!(d.is_err(), "{name} symmetric id {id} has no orientation");
                            continue;
                        }
                        // One bit from another hypothesis (ARUCO_ORIGINAL has 10 such IDs): a single
                        // cell cannot give the margin required.
                        let code = fam.codes[id];
                        let near = dec.table.iter().any(|&(c, i, _)| i as usize != id && (c ^ code).count_ones() < 2);
                        if near {
                            assert!(d.is_err(), "{name} id {id}");
                            continue;
                        }
                        let d = d.unwrap_or_else(|e| panic!("{name} id {id} rot {rot} start {start}: {e}"));
                        assert_eq!(d.id as usize, id, "{name}");
                        assert_eq!(d.hamming, 0);
                        // The marker turned `rot` clockwise: its TL is at base corner `rot`.
                        let mut want = base;
                        want.rotate_left(rot);
                        assert_eq!(d.corners, want, "{name} id {id} rot {rot} start {start}");
                        assert!(d.llr_margin >= 8.0 && d.decision_margin > 50.0, "{d:?}");
                    }
                }
            }
        }
    }

    #[test]
    fn thick_border_mask_keeps_the_two_cell_parts() {
        let base = [[20.3, 18.2], [78.1, 22.4], [75.6, 80.2], [17.2, 75.1]];
        let h = square_to_quad(&base).unwrap();
        let dec = decoder("tag36h11");
        let fam = dec.family.clone();
        let img = render_marker(96, 96, &fam, 13, 0, &h);
        let view = ImageView::gray(&img, 96, 96).unwrap();
        let keep = dec.thick_border(13, &base).unwrap();
        // ID 13's cell (2, 3) is white, (2, 2) black: the top edge is kept above (2, 2), not above (2, 3).
        let at = |r: usize, c: usize, dv: f64| {
            let (u, v) = fam.cell_centre(r, c);
            apply(&h, [u, v + dv]).unwrap()
        };
        let up = -1.5 / fam.quad_cells as f64;
        assert!(keep(0, at(2, 2, up)) && !keep(0, at(2, 3, up)));
        let c = crate::refine::refine_where(&view, &base, &crate::refine::RefineParams::default(), &keep).unwrap();
        for i in 0..4 {
            assert!((c[i][0] - base[i][0]).hypot(c[i][1] - base[i][1]) < 0.05, "corner {i}: {:?}", c[i]);
        }
    }

    #[test]
    fn corrects_flipped_cells_and_rejects_noise() {
        let base = [[20.0, 18.0], [78.0, 22.0], [75.0, 80.0], [17.0, 75.0]];
        let h = square_to_quad(&base).unwrap();
        let dec = decoder("tag36h11");
        let fam = dec.family.clone();
        let mut img = render_marker(96, 96, &fam, 7, 0, &h);
        // Paint two data cells the opposite colour (cells (2,2) and (4,5) of the layout).
        for (r, c) in [(2usize, 2usize), (4, 5)] {
            let (u, v) = fam.cell_centre(r, c);
            let p = apply(&h, [u, v]).unwrap();
            let val = img[p[1].round() as usize * 96 + p[0].round() as usize];
            let new = if val > 128 { 30 } else { 220 };
            for dy in -2i32..=2 {
                for dx in -2i32..=2 {
                    img[(p[1].round() as i32 + dy) as usize * 96 + (p[0].round() as i32 + dx) as usize] = new;
                }
            }
        }
        let view = ImageView::gray(&img, 96, 96).unwrap();
        // Two sure errors: more evidence against the code than the default budget (one sure cell and
        // a weak one); read with a larger budget, not with a correction of 1 bit.
        assert!(dec.decode(&view, &base, &FamilyDecodeParams::default()).is_err());
        let lax = FamilyDecodeParams { max_correction_llr: 25.0, ..Default::default() };
        let d = dec.decode(&view, &base, &lax).unwrap();
        assert_eq!((d.id, d.hamming), (7, 2));
        let strict = FamilyDecodeParams { max_hamming: 1, ..lax };
        assert!(dec.decode(&view, &base, &strict).is_err());
        // Random cells inside a black border: never a marker.
        let mut rng = crate::testutil::Rng(99);
        let mut fp = 0;
        for _ in 0..300 {
            let mut img = render_marker(96, 96, &fam, 0, 0, &h);
            for r in 2..8 {
                for c in 2..8 {
                    let (u, v) = fam.cell_centre(r, c);
                    let p = apply(&h, [u, v]).unwrap();
                    let val = (rng.uniform() * 255.0) as u8;
                    for dy in -3i32..=3 {
                        for dx in -3i32..=3 {
                            img[(p[1].round() as i32 + dy) as usize * 96 + (p[0].round() as i32 + dx) as usize] = val;
                        }
                    }
                }
            }
            let view = ImageView::gray(&img, 96, 96).unwrap();
            fp += dec.decode(&view, &base, &FamilyDecodeParams::default()).is_ok() as usize;
        }
        assert_eq!(fp, 0);
    }

    #[test]
    fn could_read_stops_only_readings_far_from_every_code() {
        let base = [[20.0, 18.0], [78.0, 22.0], [75.0, 80.0], [17.0, 75.0]];
        let h = square_to_quad(&base).unwrap();
        let dec = decoder("tag36h11");
        let fam = dec.family.clone();
        let p = FamilyDecodeParams::default();
        let paint = |img: &mut Vec<u8>, r: usize, c: usize, val: u8| {
            let (u, v) = fam.cell_centre(r, c);
            let q = apply(&h, [u, v]).unwrap();
            for dy in -3i32..=3 {
                for dx in -3i32..=3 {
                    img[(q[1].round() as i32 + dy) as usize * 96 + (q[0].round() as i32 + dx) as usize] = val;
                }
            }
        };
        // Marker 7 with k data cells turned the other colour: up to the maximum correction plus
        // first_pass_bits, refining on could still make it read.
        let cells = [(2usize, 2usize), (4, 5), (6, 3), (3, 7), (7, 6), (5, 2)];
        let limit = (dec.max_hamming(&p) + p.first_pass_bits) as usize;
        for k in 0..cells.len() {
            let mut img = render_marker(96, 96, &fam, 7, 0, &h);
            for &(r, c) in &cells[..k] {
                let (u, v) = fam.cell_centre(r, c);
                let q = apply(&h, [u, v]).unwrap();
                let white = img[q[1].round() as usize * 96 + q[0].round() as usize] > 128;
                paint(&mut img, r, c, if white { 30 } else { 220 });
            }
            let view = ImageView::gray(&img, 96, 96).unwrap();
            let hidden = [None; 4];
            assert_eq!(dec.could_read(&view, &base, &hidden, &p).is_ok(), k <= limit, "{k} cells turned");
        }
        // Random clear cells inside a black border (texture): almost always far from every code (a
        // random 36-bit word lies within 4 bits of one of the 2,348 rotated codes with probability 0.002).
        // A border that does not read as the family's: 12 of its 64 known cells turned, over
        // `max_structure_errors`.
        let border: Vec<(usize, usize)> = (2..8).map(|c| (1, c)).chain((2..8).map(|r| (r, 8))).collect();
        let turn_border = |img: &mut Vec<u8>| {
            for &(r, c) in &border {
                paint(img, r, c, 220);
            }
        };
        // How many of `n` random textures of clear cells inside the border (turned or not) are stopped.
        let mut rng = crate::testutil::Rng(7);
        let mut stopped = |n: usize, turned: bool| {
            (0..n)
                .filter(|_| {
                    let mut img = render_marker(96, 96, &fam, 0, 0, &h);
                    if turned {
                        turn_border(&mut img);
                    }
                    for r in 2..8 {
                        for c in 2..8 {
                            paint(&mut img, r, c, if rng.uniform() < 0.5 { 30 } else { 220 });
                        }
                    }
                    let view = ImageView::gray(&img, 96, 96).unwrap();
                    dec.could_read(&view, &base, &[None; 4], &p).is_err()
                })
                .count()
        };
        let s = stopped(300, false);
        assert!(s >= 295, "{s} of 300 stopped");
        // A wrong border still leaves the verdict to the data cells: marker 7's go on refining (a scout
        // pass's corners can turn a foreshortened marker's border cells), random ones stop.
        let mut img = render_marker(96, 96, &fam, 7, 0, &h);
        turn_border(&mut img);
        let view = ImageView::gray(&img, 96, 96).unwrap();
        assert_eq!(dec.decode(&view, &base, &p).err(), Some("the border does not read as the family's"));
        assert!(dec.could_read(&view, &base, &[None; 4], &p).is_ok());
        let s = stopped(100, true);
        assert!(s >= 98, "{s} of 100 wrong-border textures stopped");
    }
}
