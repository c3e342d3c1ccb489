//! The detector: runs the stages in order —
//! decimate → [`threshold`](crate::threshold) → [`segment`](crate::segment) → [`quad`](crate::quad)
//! → [`refine`](crate::refine) (full resolution) → [`decode`](crate::decode) (full resolution)
//! → de-duplication → optional [`pose`](crate::pose).
//!
//! The families to read are chosen with [`Detector::with_families`] (default: the course tag). The
//! course tag is read by [`decode`](crate::decode), every other family by
//! [`decode_family`](crate::decode_family). Families whose detected square is light on a dark
//! surround ([`Family::reversed`]: tagCircle21h7, tagStandard41h12, tagStandard52h13) are searched and
//! refined on the inverted image, then read on the image itself.
//!
//! Only the cheap search stages run on the decimated image; every measurement that ends up in a
//! detection (edges, cells) is made on the full-resolution image, so decimation costs recall on tiny
//! tags but no accuracy.

use crate::decode::{self, DecodeParams};
use crate::decode_family::{FamilyDecodeParams, FamilyDecoder};
use crate::error::Reject;
use crate::error::{invalid, Result};
use crate::family::Family;
use crate::image::{ImageBuf, ImageView};
use crate::quad::{self, QuadParams};
use crate::refine::{self, RefineParams};
use crate::segment::{self, SegmentParams};
use crate::threshold::{self, ThresholdParams};
use nalgebra::Matrix3;
use rayon::prelude::*;
use std::collections::HashSet;
use std::sync::Arc;
crate::params! {
    /// Parameters of the whole detector: its own and each stage's (flattened for Python as
    /// `threshold_tile_size`, `decode_min_contrast`, ...; see [`crate::params`]).
    pub struct DetectorParams {
        /// Integer decimation of the search stages (1 = full resolution). 2 finds tags from about 14 px.
        decimate: usize = 2,
        /// Smallest tag to report (full-resolution pixels): the square root of its area in the image,
        /// its side when seen square-on. A tag seen at a slant is as small as its area, not its shortest
        /// side (AprilTag 3 bounds the area too): a side may be down to half this size.
        min_tag_size: f64 = 12.0,
        /// Subpixel edge refinement (off: corners straight from the decimated quad fit).
        refine_edges: bool = true,
        /// Worker threads (0 = all cores, 1 = run on the calling thread only).
        threads: usize = 0,
        /// The course tag's IDs in use, as a bit mask (bit i = ID i; default all 16): only these are
        /// hypotheses, the analogue of choosing an ArUco dictionary. A clean reading of another ID is
        /// rejected; a quad too degraded to read on its own is reported with the IDs in use its reading is
        /// compatible with as candidates (one: certain).
        ids: u32 = 0xFFFF,
        ;
        /// The threshold stage.
        nested threshold: ThresholdParams,
        /// The quad stage.
        nested quad: QuadParams,
        /// The refine stage.
        nested refine: RefineParams,
        /// The decode stage (course tag).
        nested decode: DecodeParams,
        /// The decode stage of the other marker families.
        nested family: FamilyDecodeParams,
    }
}

/// What the caller knows of a tag it looks for (a video track): its course-tag ID and, from
/// [`Detector::detect_near`], where its upright corners should be.
#[derive(Clone, Copy, Debug)]
struct Expect {
    id: u32,
    near: Option<[[f64; 2]; 4]>,
}

/// One detected tag.
#[derive(Clone, Debug, PartialEq)]
pub struct Detection {
    /// The marker family's canonical name ("course", "tag36h11", "aruco_4x4_50", ...).
    pub family: Arc<str>,
    /// The tag's ID (0..15 for the course tag).
    pub id: u32,
    /// Outer corners of the black border, TL, TR, BR, BL of the upright tag (pixel centres at integers).
    pub corners: [[f64; 2]; 4],
    /// Homography from the unit tag square ((0,0)=TL, (1,0)=TR, (1,1)=BR, (0,1)=BL) to the image.
    pub homography: Matrix3<f64>,
    /// Decoding margin in 0..1: the weakest cell's distance from the black/white midpoint, relative to
    /// the tag's own contrast (1 = every cell fully black or white).
    pub margin: f64,
    /// The ID comes from the caller's prior ([`Detector::detect_expecting`], a video track's ID): the quad
    /// was found and read here, but its reading alone could not rule out IDs with hidden black cells.
    pub id_from_track: bool,
    /// Hard-bit disagreements between the reading and the code (0 for the course tag, which corrects none).
    pub hamming: u32,
    /// AprilTag's decision margin (gray levels; see [`crate::decode_family::FamilyDecoded`]); for the
    /// course tag its margin times its contrast is not kept, so `margin` x 255.
    pub decision_margin: f64,
    /// Log-likelihood ratio (nats) of the code to the next best ([`crate::decode_family`]); infinite
    /// for the course tag (its decoder does not compute it).
    pub llr_margin: f64,
    /// Per-corner standard deviation of each coordinate (px), from the edge fits (see
    /// [`refine::Refined`]), or from the pattern fit's covariance where it placed the corners
    /// ([`refine::PatternFit`]): the noise level a pose from these corners is judged against.
    pub corner_sigma: [f64; 4],
    /// The course tag's IDs this tag could be, as a bit mask (bit i = ID i): just `id` when the reading
    /// is certain; several when blur and clipping could have hidden black ID cells and no prior settles
    /// it (then `id` is the reading as read, the candidate with the most white cells). 0 for the other
    /// families, whose codes correct errors instead (see `hamming`, `llr_margin`). See
    /// [`Detection::id_certain`].
    pub id_candidates: u32,
    /// Part of the black border was covered (a thumb, a coin on it): the tag was found from the lines
    /// fitted to the visible parts of its sides (see [`crate::quad`]), and the cells under the cover
    /// were read as unknown.
    pub occluded: bool,
    /// Corners TL, TR, BR, BL (of the upright tag, like `corners`) that were covered: not seen, each
    /// the intersection of the lines of its two sides. All false for a tag seen whole (and for one whose
    /// cover reaches no corner).
    pub occluded_corners: [bool; 4],
}

impl Detection {
    /// The reading rules out every other ID in use (at most one candidate).
    pub fn id_certain(&self) -> bool {
        self.id_candidates.count_ones() <= 1
    }
}

/// A configured detector with its worker threads; reuse it across frames.
pub struct Detector {
    /// The parameters it was made with (validated).
    pub params: DetectorParams,
    pool: Option<rayon::ThreadPool>,
    /// Read the course tag (with [`decode`](crate::decode)).
    course: bool,
    /// The other families whose square is dark on light paper.
    dark: Vec<FamilyDecoder>,
    /// The families whose square is light on a dark surround (searched on the inverted image).
    light: Vec<FamilyDecoder>,
}

const COURSE: &str = "course";

impl Detector {
    /// Validates the parameters and starts the worker threads (`threads` > 1). Reads the course tag.
    pub fn new(params: DetectorParams) -> Result<Self> {
        Self::with_families(params, &[])
    }

    /// [`new`](Self::new) reading the given families (empty = the course tag only); the built-in
    /// course family selects the course decoder. Two families of the same name are an error.
    pub fn with_families(params: DetectorParams, families: &[Arc<Family>]) -> Result<Self> {
        Self::with_families_and_ids(params, families, None)
    }

    /// [`with_families`](Self::with_families) with the IDs in use (None: all): each family reads only
    /// those of `ids` that are its IDs (the course tag: those of 0..15, replacing `params.ids`). An error
    /// when a family has none of them, naming the family and its ID range.
    pub fn with_families_and_ids(
        params: DetectorParams,
        families: &[Arc<Family>],
        ids: Option<&[u32]>,
    ) -> Result<Self> {
        let mut det = Self::checked(params)?;
        let mut seen: Vec<&str> = Vec::new();
        for f in families {
            if seen.contains(&f.name.as_str()) {
                return invalid(format!("family {} is selected twice", f.name));
            }
            seen.push(&f.name);
        }
        if !families.is_empty() {
            det.course = false;
        }
        for f in families {
            if f.name == COURSE && f.source != "custom dictionary" {
                det.course = true;
            } else if f.reversed {
                det.light.push(FamilyDecoder::new(f.clone()));
            } else {
                det.dark.push(FamilyDecoder::new(f.clone()));
            }
        }
        if let Some(ids) = ids {
            if ids.is_empty() {
                return invalid("ids: the set of IDs in use is empty");
            }
            if det.course {
                let mask = ids.iter().filter(|&&i| i < 16).fold(0u32, |m, &i| m | 1 << i);
                if mask == 0 {
                    return invalid("ids: none of them is a course tag ID (0..15)");
                }
                det.params.ids = mask;
            }
            for d in det.dark.iter_mut().chain(det.light.iter_mut()) {
                if d.restrict(ids) == 0 {
                    return invalid(format!(
                        "ids: none of them is an ID of {} (0..{})",
                        d.family.name,
                        d.family.ncodes().saturating_sub(1)
                    ));
                }
            }
        }
        if !(0..=255).contains(&det.params.threshold.level_clipped_256) {
            return invalid("threshold_level_clipped_256 must be 0..=255 (0: no second search)");
        }
        if !(1..=255).contains(&det.params.family.threshold_level_256) {
            return invalid("family threshold_level_256 must be 1..=255");
        }
        if det.params.family.max_hamming < -1 {
            return invalid("family max_hamming must be -1 (the family's default) or at least 0");
        }
        if !(det.params.family.max_cell_llr > 0.0) || !(det.params.family.min_noise > 0.0) {
            return invalid("family max_cell_llr and min_noise must be positive");
        }
        Ok(det)
    }

    /// The canonical names of the families this detector reads.
    pub fn family_names(&self) -> Vec<String> {
        let mut out: Vec<String> = if self.course { vec![COURSE.to_string()] } else { Vec::new() };
        out.extend(self.dark.iter().chain(self.light.iter()).map(|d| d.family.name.clone()));
        out
    }

    fn checked(params: DetectorParams) -> Result<Self> {
        if !(1..=8).contains(&params.decimate) {
            return invalid(format!("decimate must be 1..=8, not {}", params.decimate));
        }
        if !(params.min_tag_size.is_finite() && params.min_tag_size >= 6.0) {
            return invalid(format!("min_tag_size must be at least 6 px, not {}", params.min_tag_size));
        }
        if params.threshold.tile_size == 0 || params.threshold.tile_size > 64 {
            return invalid(format!("tile_size must be 1..=64, not {}", params.threshold.tile_size));
        }
        if !(params.refine.search_radius > 0.0 && params.refine.search_radius <= 16.0) {
            return invalid("refine search radius must be in (0, 16] px");
        }
        if !(params.refine.max_radius > 0.0 && params.refine.max_radius <= 64.0) {
            return invalid(format!("refine_max_radius must be in (0, 64] px, not {}", params.refine.max_radius));
        }
        if !(0.0..0.5).contains(&params.decode.min_margin) {
            return invalid("decode min_margin must be in [0, 0.5)");
        }
        if params.ids == 0 || params.ids > 0xFFFF {
            return invalid(format!(
                "ids must be a non-empty set of IDs 0..15 (a mask 1..=0xFFFF), not {:#x}",
                params.ids
            ));
        }
        let pool = if params.threads == 0 { None } else { Some(crate::parallel::new_pool(params.threads)?) };
        Ok(Self { params, pool, course: true, dark: Vec::new(), light: Vec::new() })
    }

    /// Detects all tags in an 8-bit image (1 to 4 channels; BGR(A) is converted to gray).
    pub fn detect(&self, img: &ImageView) -> Vec<Detection> {
        self.detect_expecting(img, None)
    }

    /// [`detect`](Self::detect) with prior knowledge that tag `expect` is in the image (a tracker's
    /// crop around its prediction): quads too degraded to tell that ID from IDs with hidden black
    /// cells are accepted as `expect` when their reading is compatible (see
    /// [`decode::decode_expecting`]). Clean quads decode as usual, whatever their ID.
    pub fn detect_expecting(&self, img: &ImageView, expect: Option<u32>) -> Vec<Detection> {
        self.detect_with(img, expect.map(|id| Expect { id, near: None }))
    }

    fn detect_with(&self, img: &ImageView, expect: Option<Expect>) -> Vec<Detection> {
        img.with_gray(|gray| match &self.pool {
            Some(p) if self.params.threads > 1 => p.install(|| self.run(gray, true, expect)),
            Some(_) => self.run(gray, false, expect),
            None => self.run(gray, rayon::current_num_threads() > 1, expect),
        })
    }

    /// Detects in a region of interest of `img`: the window [`crop_around`] `quad` (a tag's predicted
    /// corners) grown by `grow` times its size each way. Corners and homographies are in `img`'s
    /// coordinates. A tag touching the window's edge (not the image's) may be cut by it and is not
    /// reported. `expect` as in [`detect_expecting`](Self::detect_expecting); with it, `quad` is also
    /// the prior on the tag's orientation (its corners TL, TR, BR, BL of the upright tag, as a track
    /// predicts them): a quad the likelihood reading cannot orient alone (the orientation corners
    /// bloomed away) is oriented by its posterior ([`decode::rotation_prior`], docs/detect.md, "The
    /// track's prior"), and where the search finds no tag of that ID near `quad`, `quad` itself seeds the
    /// quad stage (`quad::fit_near`: a border a bright band cut into pieces, found by its sides' edges).
    pub fn detect_near(&self, img: &ImageView, quad: &[[f64; 2]; 4], grow: f64, expect: Option<u32>) -> Vec<Detection> {
        let Some(roi) = crop_around(quad, grow, img.width, img.height) else { return Vec::new() };
        let Ok(sub) = img.crop(roi.x0, roi.y0, roi.x1 - roi.x0, roi.y1 - roi.y0) else { return Vec::new() };
        let (ox, oy) = (roi.x0 as f64, roi.y0 as f64);
        let shift = Matrix3::new(1.0, 0.0, ox, 0.0, 1.0, oy, 0.0, 0.0, 1.0);
        let cut = |d: &Detection| {
            d.corners.iter().any(|c| {
                (c[0] < 2.0 && roi.x0 > 0)
                    || (c[1] < 2.0 && roi.y0 > 0)
                    || (c[0] > (roi.x1 - roi.x0) as f64 - 3.0 && roi.x1 < img.width)
                    || (c[1] > (roi.y1 - roi.y0) as f64 - 3.0 && roi.y1 < img.height)
            })
        };
        let near = quad.map(|c| [c[0] - ox, c[1] - oy]);
        self.detect_with(&sub, expect.map(|id| Expect { id, near: Some(near) }))
            .into_iter()
            .filter(|d| !cut(d))
            .map(|mut d| {
                for c in d.corners.iter_mut() {
                    c[0] += ox;
                    c[1] += oy;
                }
                let h = shift * d.homography;
                d.homography = h / h[(2, 2)];
                d
            })
            .collect()
    }

    fn run(&self, gray: &ImageView, parallel: bool, expect: Option<Expect>) -> Vec<Detection> {
        if gray.width < 8 || gray.height < 8 {
            return Vec::new();
        }
        let mut dets: Vec<Detection> = Vec::new();
        if self.course || !self.dark.is_empty() {
            let ((first, quads, cut, sigs), second) =
                self.first_search(gray, parallel, false, self.read_cut(), self.course);
            dets.extend(self.measure_all(gray, gray, &quads, false, false, parallel, expect));
            dets.extend(self.measure_all(gray, gray, &cut, false, true, parallel, expect));
            let mut last = first;
            if let Some(second) = second {
                // The second search, where the paper clips (see `ThresholdParams::level_clipped_256`): its
                // quads are measured only where the first found no tag. (Skipping those within 1.5
                // decimated pixels of a quad the first already tried saved little time and lost Tag0 frame
                // 338, whose second quad, 1-3 px larger, reads.)
                let (quads, second) = self.second_quads(second, parallel, &sigs, &dets);
                dets.extend(self.measure_all(gray, gray, &quads, false, false, parallel, expect));
                last = second;
            }
            // A track's tag not found by any component's quad: its predicted quad, found by the edges of
            // its sides in the last binary image (the second's holds more of a washed border).
            if let Some(Expect { id, near: Some(near) }) = expect {
                if !dets.iter().any(|d| d.id == id && inside(&near, quad::centre(&d.corners))) {
                    if let Some(q) = self.quad_near(&last, &near) {
                        dets.extend(self.measure_all(gray, gray, &[q], false, false, false, expect));
                    }
                }
            }
        }
        if !self.light.is_empty() {
            let inv = invert(gray);
            let (_, quads) = self.search(&inv.view(), parallel);
            dets.extend(self.measure_all(gray, &inv.view(), &quads, true, false, parallel, expect));
        }
        dedupe(&mut dets);
        dets.sort_by(|a, b| {
            a.family.cmp(&b.family).then(a.id.cmp(&b.id)).then(a.corners[0][0].partial_cmp(&b.corners[0][0]).unwrap())
        });
        dets
    }

    #[allow(clippy::too_many_arguments)]
    fn measure_all(
        &self,
        gray: &ImageView,
        search: &ImageView,
        quads: &[quad::Quad],
        light: bool,
        cut: bool,
        parallel: bool,
        expect: Option<Expect>,
    ) -> Vec<Detection> {
        if parallel {
            quads.par_iter().filter_map(|q| self.measure(gray, search, q, light, cut, expect).ok()).collect()
        } else {
            quads.iter().filter_map(|q| self.measure(gray, search, q, light, cut, expect).ok()).collect()
        }
    }

    /// Whether the search also fits the tags cut by the image's edge: for the dark families, with
    /// `family_read_cut`.
    fn read_cut(&self) -> bool {
        !self.dark.is_empty() && self.params.family.read_cut
    }

    /// Search stages on the decimated image: binary image and candidate quads (full-res coordinates).
    fn search(&self, gray: &ImageView, parallel: bool) -> (ImageBuf, Vec<quad::Quad>) {
        let (bin, quads, _) = self.search_with(gray, parallel, false, false);
        (bin, quads)
    }

    /// [`Self::search`]; with `at_border`, only the quads of the dark components that touch the image
    /// border (which the search itself drops), for [`Self::debug`]; with `cut`, also the quads of the
    /// tags cut by the image's edge ([`quad::fit_cut`], from the components touching it), returned apart.
    fn search_with(
        &self,
        gray: &ImageView,
        parallel: bool,
        at_border: bool,
        cut: bool,
    ) -> (ImageBuf, Vec<quad::Quad>, Vec<quad::Quad>) {
        let ((bin, quads, cut, _), _) = self.first_search(gray, parallel, at_border, cut, false);
        (bin, quads, cut)
    }

    /// The first search on `gray` (decimated, then its first binary; see [`Self::search_binary`] for
    /// `at_border` and `cut`), and with `second` the second search's binary ([`Self::binaries`]), which
    /// the caller searches once it knows what the first search found ([`Self::second_quads`]).
    fn first_search(
        &self,
        gray: &ImageView,
        parallel: bool,
        at_border: bool,
        cut: bool,
        second: bool,
    ) -> (Search, Option<ImageBuf>) {
        let f = self.params.decimate;
        let dec_buf = (f > 1).then(|| threshold::decimate(gray, f));
        let dec = dec_buf.as_ref().map_or(*gray, |b| b.view());
        let (first, second) = self.binaries(&dec, second);
        (self.search_binary(first, parallel, at_border, cut, None), second)
    }

    /// The binary images of the decimated image `dec`: the first, and with `second` the course tag's
    /// second ([`threshold::threshold_pair`]; `None` when no neighbourhood of the image is clipped).
    /// Without the course tag, the other families' threshold level (their one-cell borders fade into the
    /// paper at 44% when decimated; see `FamilyDecodeParams::threshold_level_256`).
    fn binaries(&self, dec: &ImageView, second: bool) -> (ImageBuf, Option<ImageBuf>) {
        let p = &self.params;
        if second {
            threshold::threshold_pair(dec, &p.threshold)
        } else if self.course {
            (threshold::threshold(dec, &p.threshold), None)
        } else {
            let tp = ThresholdParams { level_256: p.family.threshold_level_256, ..p.threshold.clone() };
            (threshold::threshold(dec, &tp), None)
        }
    }

    /// The second search's quads, on its binary `bin`: of its components not among `sigs` (the first
    /// search's), those whose centre lies inside none of `found` (the first search's detections).
    /// The binary image comes back with them.
    fn second_quads(
        &self,
        bin: ImageBuf,
        parallel: bool,
        sigs: &HashSet<Sig>,
        found: &[Detection],
    ) -> (Vec<quad::Quad>, ImageBuf) {
        let (bin, mut quads, _, _) = self.search_binary(bin, parallel, false, false, Some(sigs));
        quads.retain(|q| !found.iter().any(|d| inside(&d.corners, quad::centre(&q.corners))));
        (quads, bin)
    }

    /// The segment and quad stages on the binary image `bin` of the decimated image (see
    /// [`Self::search_with`]), also returning its components' signatures; with `skip` (the second
    /// search), fitting only the components whose signature is not among those.
    fn search_binary(
        &self,
        bin: ImageBuf,
        parallel: bool,
        at_border: bool,
        cut: bool,
        skip: Option<&HashSet<Sig>>,
    ) -> Search {
        let clipped = skip.is_some();
        let p = &self.params;
        let f = p.decimate;
        let (min_size_dec, min_side_dec) = self.min_quad_dec();
        let seg_params = SegmentParams {
            min_area: ((min_size_dec * min_size_dec) * 0.4).max(8.0) as usize,
            min_extent: min_side_dec as usize,
            drop_border: !at_border && !cut,
        };
        // The white components too when the quad stage searches from the insides of borders.
        // The white inside of a border as the seed of the outwards search (`QuadParams::occluded_hole`) is
        // the course tag's: 9 to 13 white cells of its 4x4 inside, three black orientation corners. The
        // other families' one-cell borders hold data, so without the course tag it is not tried (on the
        // tag36h11 sets it found nothing and cost 15% of the time; the inner-edge seed, which stops at
        // the first edge outwards, found one `overexposed` marker more and stays).
        let hole_seed = p.quad.occluded_hole && self.course;
        let hole_search = p.quad.occluded && hole_seed && !clipped;
        let (mut comps, holes) = if hole_search {
            let (c, h) = segment::segment_with_holes(&bin, &seg_params, quad::hole_max_extent(&bin));
            (c, Some(h))
        } else {
            (segment::segment(&bin, &seg_params), None)
        };
        let sig = |c: &segment::Component| (c.area, c.x0, c.y0, c.x1, c.y1);
        let sigs: HashSet<Sig> = if clipped { HashSet::new() } else { comps.iter().map(sig).collect() };
        if let Some(first) = skip {
            // A component of the second binary with no new black pixel is one of the first's, already fitted.
            comps.retain(|c| !first.contains(&sig(c)));
        }
        let (w, h) = (bin.width, bin.height);
        let touches = |c: &segment::Component| c.x0 == 0 || c.y0 == 0 || c.x1 == w || c.y1 == h;
        let mut at_edge = Vec::new();
        if at_border {
            comps.retain(touches);
        } else if cut {
            at_edge = comps.iter().filter(|c| touches(c)).cloned().collect();
            comps.retain(|c| !touches(c));
        }
        let qp = QuadParams { occluded_hole: hole_seed, ..self.quad_params() };
        let quads = quad::fit_quads_with(&bin, &comps, holes.as_ref(), &qp, parallel);
        let cut_quads: Vec<quad::Quad> = at_edge.iter().filter_map(|c| quad::fit_cut(&bin, c, &qp)).collect();
        let full = quads.iter().map(|q| to_full(q, f)).collect();
        let cut_full = cut_quads.iter().map(|q| to_full(q, f)).collect();
        (bin, full, cut_full, sigs)
    }

    /// The quad stage's bounds (decimated pixels) from `min_tag_size`: `(size, side)`. The quad's size
    /// (square root of its area, of the quad through the boundary pixels grown by half a pixel to the
    /// edges) at least `min_tag_size`, each side (through the boundary pixels) at least 0.6 of that (a
    /// slanted tag; the slanted tags of apriltag_test are 0.65 of their size and more).
    fn min_quad_dec(&self) -> (f64, f64) {
        let min_size_dec = (self.params.min_tag_size / self.params.decimate as f64).max(3.0);
        (min_size_dec, (0.6 * min_size_dec - 1.0).max(3.0))
    }

    /// The quad stage's parameters: its own bounds or the ones `min_tag_size` implies, whichever are larger.
    fn quad_params(&self) -> QuadParams {
        let (min_size_dec, min_side_dec) = self.min_quad_dec();
        let q = &self.params.quad;
        QuadParams { min_side: min_side_dec.max(q.min_side), min_size: min_size_dec.max(q.min_size), ..q.clone() }
    }

    /// The quad a track predicts (`near`, full-resolution corners), found in the binary image `bin` of the
    /// search by the edges of its sides ([`quad::fit_near`]): for a tag whose border a bright band cut
    /// into pieces that form no quad of their own. `None` when its sides are not seen.
    fn quad_near(&self, bin: &ImageBuf, near: &[[f64; 2]; 4]) -> Option<quad::Quad> {
        let f = self.params.decimate;
        let (fs, off) = (f as f64, (f as f64 - 1.0) / 2.0);
        let pred = near.map(|[x, y]| [(x - off) / fs, (y - off) / fs]);
        quad::fit_near(bin, &pred, &self.quad_params()).map(|q| to_full(&q, f))
    }

    /// Full-resolution stages for one candidate: refine (on `search`, the image the quad was found in:
    /// `gray` or its inverse for the `light` families), decode (on `gray`). The error says which stage
    /// rejected it.
    /// `cut`: a quad of a tag cut by the image's edge ([`quad::fit_cut`]), read by the families only.
    fn measure(
        &self,
        gray: &ImageView,
        search: &ImageView,
        quad: &quad::Quad,
        light: bool,
        cut: bool,
        expect: Option<Expect>,
    ) -> std::result::Result<Detection, Reject> {
        let p = &self.params;
        let fs = p.decimate as f64;
        let c = quad.corners;
        let side = (0..4)
            .map(|i| ((c[i][0] - c[(i + 1) % 4][0]).powi(2) + (c[i][1] - c[(i + 1) % 4][1]).powi(2)).sqrt())
            .fold(f64::INFINITY, f64::min);
        if quad_size(&c) < p.min_tag_size * 0.8 || side < p.min_tag_size * 0.5 {
            return Err(Reject::TooSmall);
        }
        let fams = if light { &self.light } else { &self.dark };
        let course = self.course
            && !light
            && !cut
            && decode::quick_check(gray, &c, p.decode.min_contrast, p.decode.quick_min_ring, p.decode.quick_reach * fs);
        let candidates: Vec<&FamilyDecoder> =
            fams.iter().filter(|f| f.quick_check(gray, &c, p.family.min_contrast)).collect();
        if !course && candidates.is_empty() {
            return Err(Reject::NoContrastInside);
        }
        // Never search past about one and a half cells: the next edge of the same sign inwards is two
        // cells (one-cell borders) or three (the course tag's) from the outer edge.
        let cells = candidates.iter().map(|f| f.family.quad_cells).chain(course.then_some(crate::tag::GRID)).max();
        let cells = cells.unwrap_or(crate::tag::GRID) as f64;
        let reach = if course { 1.5 } else { 1.0 };
        let radius = p.refine.search_radius.max(fs + 1.0).min(reach * side / cells).max(1.0);
        let max_radius = p.refine.max_radius.min(reach * side / cells).max(radius);
        let rp = RefineParams { search_radius: radius, max_radius, ..p.refine.clone() };
        // The border as a ruler (clipping bias undone) only where its geometry is the course tag's.
        let ruler = (course && fams.is_empty()).then_some(&refine::BorderRuler::COURSE);
        // An occluded border is measured only where it was seen: the hidden stretches of its sides, grown
        // by half a cell each way, give no edge samples.
        let grow = 0.5 / cells;
        let hidden = quad.hidden;
        let visible = |i: usize, pt: [f64; 2]| -> bool {
            let Some(h) = hidden[i] else { return true };
            let (a, b) = (c[i], c[(i + 1) % 4]);
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let t = ((pt[0] - a[0]) * dx + (pt[1] - a[1]) * dy) / (dx * dx + dy * dy).max(1e-9);
            t < h[0] - grow || t > h[1] + grow
        };
        // The families' reading gates the refine stage after a scout pass (corners then within a
        // fraction of a pixel): a quad whose reading there is far from every code of every family
        // (`FamilyDecoder::could_read`) is not refined further — most quads are texture, and the
        // refinement proper was most of their time. (The course tag has no gate: its decoder wants the
        // refined corners.)
        let mut gated: Option<Reject> = None;
        let mut gate = |q: &[[f64; 2]; 4]| {
            let mut err = "no family reads it";
            for f in &candidates {
                match f.could_read(gray, q, &quad.hidden, &p.family) {
                    Ok(()) => return true,
                    Err(e) => err = e,
                }
            }
            gated = Some(Reject::Family(err));
            false
        };
        let refined = if p.refine_edges {
            let visible: Option<&dyn Fn(usize, [f64; 2]) -> bool> = quad.is_occluded().then_some(&visible);
            let gate: Option<refine::Gate> = (!course && !candidates.is_empty()).then_some(&mut gate);
            let r = refine::refine_gated(search, &c, &rp, ruler, visible, gate);
            r.ok_or_else(|| gated.take().unwrap_or(Reject::RefineFailed))?
        } else {
            // Corners of the decimated quad fit: about a decimated pixel's uncertainty.
            refine::Refined::unrefined(c, [0.5 * fs; 4])
        };
        let full = refined;
        let (refined, sigma) = (refined.corners, refined.sigma);
        let mut first_err = None;
        if course {
            let unknown = decode::Unknown::from_hidden(&quad.hidden, 0.5 / crate::tag::GRID as f64);
            match self.read_course(gray, &refined, expect, &unknown) {
                Ok((mut d, candidates, llr)) => {
                    // Blur as wide as the white ring: the border's forward model settles the corners of a tag
                    // that has read (upright corner j is image corner (j + rotation) % 4); the decoder's
                    // bloom stretch stands where the model finds no clipping.
                    if let (true, Some(b)) = (full.blur_wide && p.refine.ruler && p.refine.border_model, ruler) {
                        if let Some(m) = refine::model_corners(search, &full.centroid, &rp, b) {
                            d.corners = std::array::from_fn(|j| m[(j + d.rotation) % 4]);
                        }
                    }
                    // Upright corner j is image corner (j + k) % 4 (decode's rotation), and so is its sigma.
                    let mut corner_sigma = std::array::from_fn(|j| sigma[(j + d.rotation) % 4]);
                    if candidates == 1 << d.id {
                        if let Some(f) = self.pattern_fit(gray, None, d.id, &d.corners, &sigma, quad) {
                            (d.corners, corner_sigma) = (f.corners, f.sigma);
                        }
                    }
                    let homography = crate::homography::square_to_quad(&d.corners).ok_or(Reject::DegenerateQuad)?;
                    let occluded_corners = std::array::from_fn(|j| quad.occluded[(j + d.rotation) % 4]);
                    return Ok(Detection {
                        family: Arc::from(COURSE),
                        id: d.id,
                        corners: d.corners,
                        homography,
                        margin: d.margin,
                        id_from_track: d.id_from_prior,
                        hamming: 0,
                        decision_margin: d.margin * 255.0,
                        llr_margin: llr,
                        corner_sigma,
                        id_candidates: candidates,
                        occluded: quad.is_occluded(),
                        occluded_corners,
                    });
                }
                Err(e) => first_err = Some(e),
            }
        }
        let mut best: Option<(crate::decode_family::FamilyDecoded, &FamilyDecoder)> = None;
        for f in candidates {
            // The refined corners first; when they do not read (a tiny marker whose one-cell white ring
            // borders other dark surfaces can pull an edge a pixel off), the quad as found.
            let grids: &[[[f64; 2]; 4]] = if p.refine_edges { &[refined, c] } else { &[refined] };
            for q in grids {
                match f.decode_hidden(gray, q, &quad.hidden, &p.family) {
                    Ok(d) => {
                        if best.as_ref().is_none_or(|(b, _)| d.llr_margin > b.llr_margin) {
                            best = Some((d, f));
                        }
                        break;
                    }
                    Err(e) => {
                        first_err.get_or_insert(Reject::Family(e));
                    }
                }
            }
        }
        let (mut d, f) = best.ok_or(first_err.unwrap_or(Reject::Family("no family reads it")))?;
        if p.refine_edges && p.family.thick_border_refine {
            // The ID known, the edges again where the border is two cells thick (see `thick_border`).
            if let Some(keep) = f.thick_border(d.id, &d.corners) {
                if let Some(c2) = refine::refine_where(search, &d.corners, &rp, &keep) {
                    let moved = (0..4).map(|i| (c2[i][0] - d.corners[i][0]).hypot(c2[i][1] - d.corners[i][1]));
                    if moved.fold(0.0, f64::max) < 0.5 * side / cells {
                        d.corners = c2;
                    }
                }
            }
        }
        let fitted = self.pattern_fit(gray, Some(&f.family), d.id, &d.corners, &sigma, quad);
        if let Some(fit) = &fitted {
            d.corners = fit.corners;
        }
        let homography = crate::homography::square_to_quad(&d.corners).ok_or(Reject::DegenerateQuad)?;
        // The family decoder returns the corners upright; the refined sigmas follow them where they
        // moved to (nearest refined corner).
        let near = |j: usize| {
            (0..4)
                .min_by(|&a, &b| {
                    let da = (refined[a][0] - d.corners[j][0]).hypot(refined[a][1] - d.corners[j][1]);
                    let db = (refined[b][0] - d.corners[j][0]).hypot(refined[b][1] - d.corners[j][1]);
                    da.total_cmp(&db)
                })
                .unwrap_or(j)
        };
        let corner_sigma = fitted.map_or_else(|| std::array::from_fn(|j| sigma[near(j)]), |f| f.sigma);
        // The covered corners follow the same way (the family decoder's cells under the cover are still
        // read as evidence: see docs/detect.md).
        let occluded_corners = std::array::from_fn(|j| quad.occluded[near(j)]);
        Ok(Detection {
            family: Arc::from(f.family.name.as_str()),
            id: d.id,
            corners: d.corners,
            homography,
            margin: d.margin,
            id_from_track: false,
            hamming: d.hamming,
            decision_margin: d.decision_margin,
            llr_margin: d.llr_margin,
            corner_sigma,
            id_candidates: 0,
            occluded: quad.is_occluded(),
            occluded_corners,
        })
    }

    /// With `refine_pattern_fit` on and the corners refined, marker `id` of `fam`'s (`None`: the course
    /// tag's, looked up only past the gates) corners fitted under its whole pattern
    /// ([`refine::pattern_fit`]); `None` when off, when the tag is covered, when the edges' own `sigma` is
    /// already below `refine_pattern_min_sigma`, or when the fit declines (clipped paper, a misfit above
    /// `refine_pattern_max_misfit`, no convergence).
    fn pattern_fit(
        &self,
        gray: &ImageView,
        fam: Option<&crate::family::Family>,
        id: u32,
        corners: &[[f64; 2]; 4],
        sigma: &[f64; 4],
        quad: &quad::Quad,
    ) -> Option<refine::PatternFit> {
        let p = &self.params;
        // A covered tag's pixels under the cover are not its pattern; sharp edges need no help.
        let edges_sigma = sigma.iter().sum::<f64>() / 4.0;
        if !(p.refine_edges && p.refine.pattern_fit) || quad.is_occluded() || edges_sigma <= p.refine.pattern_min_sigma
        {
            return None;
        }
        let fam = match fam {
            Some(f) => f,
            None => crate::family::lookup(COURSE).ok()?,
        };
        let pattern = refine::Pattern::of(fam, id as usize).ok()?;
        let r = &p.refine;
        refine::pattern_fit(gray, corners, &pattern, r.pattern_max_pixels, r.pattern_max_clipped, r.pattern_max_misfit)
    }

    /// The course tag's reading of refined corners, with the IDs in use (`ids`) as the hypotheses: the
    /// decoded tag, its candidates mask (see [`Detection::id_candidates`]) and the log-likelihood ratio
    /// of its ID to the next ID in use (infinite for a reading the checks accept).
    fn read_course(
        &self,
        gray: &ImageView,
        refined: &[[f64; 2]; 4],
        expect: Option<Expect>,
        unknown: &decode::Unknown,
    ) -> std::result::Result<(decode::Decoded, u32, f64), Reject> {
        let p = &self.params;
        let in_use = |id: u32| p.ids >> id & 1 == 1;
        // Where a track predicts the tag's corners: the prior on its rotation (`detect_near`).
        let prior = expect.and_then(|e| e.near).and_then(|q| decode::rotation_prior(refined, &q));
        let expect = expect.map(|e| e.id).filter(|&e| e < 16 && in_use(e));
        let grids = decode::Grids::read(gray, refined, &p.decode, unknown)?;
        let e = match decode::decode_grids(&grids, &p.decode, expect, unknown) {
            Ok(d) if in_use(d.id) => return Ok(self.certify(gray, d, expect, unknown)),
            Ok(_) => return Err(Reject::IdNotInUse),
            Err(e) => e,
        };
        // Not read by the checks: reported, unsure, only when the likelihood says the orientation is
        // certain (see decode::soft_read).
        let soft = match p.decode.likelihood.then(|| decode::soft_read(&grids, &p.decode, unknown, prior.as_ref())) {
            Some(Some(s)) if s.llr_orientation >= p.decode.tau_orientation => Some(s),
            Some(_) => return Err(e),
            None => None, // the checks alone
        };
        // Too degraded to read alone (a black ID cell could be hidden): the IDs in use the reading is
        // compatible with are the candidates. One: that is the tag, certain. Several: the tag is
        // reported with the most likely (the reading as read: the most white bits), uncertain.
        if expect.is_none() && e.is_suspect() {
            let mut mask = 0u32;
            let mut best: Option<decode::Decoded> = None;
            for id in (0..16u32).filter(|&id| in_use(id)) {
                if let Ok(d) = decode::decode_grids(&grids, &p.decode, Some(id), unknown) {
                    if d.id == id && soft.as_ref().is_none_or(|s| d.rotation == s.rotation) {
                        mask |= 1 << id;
                        if best.as_ref().is_none_or(|b| id.count_ones() > b.id.count_ones()) {
                            best = Some(d);
                        }
                    }
                }
            }
            if let Some(d) = best {
                return Ok((decode::Decoded { id_from_prior: false, ..d }, mask, f64::INFINITY));
            }
        }
        // Otherwise by likelihood alone:
        let Some(s) = soft else { return Err(e) };
        let mut ids: Vec<u32> = (0..16u32).filter(|&id| in_use(id) && s.ll_id[id as usize].is_finite()).collect();
        ids.sort_by(|a, b| s.ll_id[*b as usize].total_cmp(&s.ll_id[*a as usize]));
        let Some(&top) = ids.first() else { return Err(e) };
        let ll_top = s.ll_id[top as usize];
        let llr = ids.get(1).map_or(f64::INFINITY, |&n| ll_top - s.ll_id[n as usize]);
        // The candidates: the IDs within tau_id of the best, and every ID the best could be with black
        // cells hidden (its white cells a superset's: what the checks could not rule out). A reading the
        // checks reject is never certain on its own likelihood (on the stress sets the best ID's
        // likelihood ratio reached 25+ nats for wrong IDs): with one candidate, the runner-up in use
        // joins (there is none when a single ID is in use).
        let mut mask = ids
            .iter()
            .filter(|&&id| s.ll_id[id as usize] >= ll_top - p.decode.tau_id || (id | top) == top)
            .fold(0u32, |m, &id| m | 1 << id);
        if mask.count_ones() < 2 {
            if let Some(&n) = ids.get(1) {
                mask |= 1 << n;
            }
        }
        let d = |id, id_from_prior| decode::Decoded {
            id,
            corners: s.corners,
            margin: 0.0,
            rotation: s.rotation,
            id_from_prior,
        };
        match expect {
            // A prior settles an unsure reading when it is among the candidates.
            Some(x) if mask >> x & 1 == 1 => Ok((d(x, true), 1 << x, llr)),
            // One candidate only when one ID is in use (`ids`): the reading is compatible with it, so
            // it is that tag, certain.
            _ => Ok((d(top, false), mask, llr)),
        }
    }

    /// A reading the checks accept, with its candidates mask and log-likelihood ratio: certain unless
    /// the tone-free test (`decode_tau_certain`, see `decode::tone_free_ll`; run where the corners show
    /// blur, `decode_min_corner_blur`) finds an ID in use it could be with black cells hidden that
    /// explains the image within `tau_certain` nats (a steep S-curve after blur hides them from the
    /// checks). Those IDs are then its candidates, the most likely its `id`, unless a prior among them
    /// settles it.
    fn certify(
        &self,
        gray: &ImageView,
        d: decode::Decoded,
        expect: Option<u32>,
        unknown: &decode::Unknown,
    ) -> (decode::Decoded, u32, f64) {
        let p = &self.params;
        let certain = (d.clone(), 1u32 << d.id, f64::INFINITY);
        let hidden = (0..16u32)
            .filter(|&x| x != d.id && p.ids >> x & 1 == 1 && (x | d.id) == d.id)
            .fold(0u32, |a, x| a | 1 << x);
        if p.decode.tau_certain <= 0.0 || hidden == 0 || d.id_from_prior {
            return certain;
        }
        // The reading's corners (those of its grid) back in the order the cells were read.
        let image_order: [[f64; 2]; 4] = std::array::from_fn(|i| d.corners[(i + 4 - d.rotation) % 4]);
        // Corners that show no blur a cell could hide in, whatever the tone curve: nothing to test.
        if decode::corner_blur(gray, &image_order, unknown).is_some_and(|b| b <= p.decode.min_corner_blur) {
            return certain;
        }
        let Some(ll) = decode::tone_free_ll(gray, &image_order, d.rotation, d.id, hidden, &p.decode, unknown) else {
            return certain;
        };
        // ll is 0 for the reading, −∞ for every ID not among `hidden`. The candidates: the IDs within
        // tau_certain of the reading or better (the reading among them: a model that overrides the checks
        // does not make a tag certain on its own, as in `read_course`; and on an S-curve render the
        // model's best, 14, was more than tau_certain ahead of the truth, 10, which was within it of the
        // reading, 15). The ratio reported is the reported ID's to the next most likely.
        let ids = |mask: u32| (0..16u32).filter(move |&x| mask >> x & 1 == 1);
        let mask = ids(u32::MAX).filter(|&x| ll[x as usize] > -p.decode.tau_certain).fold(0, |a, x| a | 1 << x);
        let top = ids(mask).max_by(|&a, &b| ll[a as usize].total_cmp(&ll[b as usize])).unwrap_or(d.id);
        let llr = |id: u32| {
            ll[id as usize]
                - ids(mask | hidden).filter(|&x| x != id).map(|x| ll[x as usize]).fold(f64::NEG_INFINITY, f64::max)
        };
        match expect {
            // A prior among the candidates settles it.
            Some(x) if mask >> x & 1 == 1 => (decode::Decoded { id: x, id_from_prior: x != d.id, ..d }, 1 << x, llr(x)),
            _ => (decode::Decoded { id: top, ..d }, mask, llr(top)),
        }
    }

    /// The pipeline's intermediate results, for debugging and visualisation: the binary image of the
    /// search stage, and each candidate quad (full-resolution coarse corners) with its outcome (the
    /// light-square families' candidates, from the inverted image, after the others).
    pub fn debug(&self, img: &ImageView) -> (ImageBuf, Vec<Candidate>) {
        img.with_gray(|gray| {
            if gray.width < 8 || gray.height < 8 {
                return (ImageBuf::new(0, 0, 1), Vec::new());
            }
            let mut bin = None;
            let mut out: Vec<Candidate> = Vec::new();
            if self.course || !self.dark.is_empty() {
                let ((b, quads, cut, sigs), second) =
                    self.first_search(gray, false, false, self.read_cut(), self.course);
                out.extend(quads.iter().map(|q| (q.corners, self.measure(gray, gray, q, false, false, None))));
                out.extend(cut.iter().map(|q| (q.corners, self.measure(gray, gray, q, false, true, None))));
                if let Some(second) = second {
                    // The second search's own quads (where the paper clips), those `run` measures.
                    let found: Vec<Detection> = out.iter().filter_map(|(_, r)| r.as_ref().ok().cloned()).collect();
                    let (quads, _) = self.second_quads(second, false, &sigs, &found);
                    out.extend(quads.iter().map(|q| (q.corners, self.measure(gray, gray, q, false, false, None))));
                }
                bin = Some(b);
            }
            if !self.light.is_empty() {
                // The light-square families: searched on the inverted image (its binary image is
                // returned when no dark family is read).
                let inv = invert(gray);
                let (b, quads) = self.search(&inv.view(), false);
                out.extend(quads.iter().map(|q| (q.corners, self.measure(gray, &inv.view(), q, true, false, None))));
                bin.get_or_insert(b);
            }
            // The quads the search skips because their blob touches the image border: said, so that a
            // user whose tag fills the picture (or is cut by its edge) learns why it is not found.
            if self.course || !self.dark.is_empty() {
                let (_, quads, _) = self.search_with(gray, false, true, false);
                out.extend(quads.iter().map(|q| (q.corners, Err(Reject::TouchesBorder))));
            }
            (bin.unwrap_or_else(|| ImageBuf::new(0, 0, 1)), out)
        })
    }
}

/// A candidate quad of [`Detector::debug`] (full-resolution coarse corners) and its outcome.
pub type Candidate = ([[f64; 2]; 4], std::result::Result<Detection, Reject>);

/// A region of interest: pixels `x0..x1`, `y0..y1` (exclusive ends).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct Roi {
    /// First column.
    pub x0: usize,
    /// First row.
    pub y0: usize,
    /// One past the last column.
    pub x1: usize,
    /// One past the last row.
    pub y1: usize,
}

/// The search window around a tag's predicted corners: their bounding box grown by `grow` times the
/// quad's size (the larger side of the box) plus 16 px on every side, clipped to the `width` x
/// `height` image. `None` when the window is smaller than 16 px either way or the corners are not
/// finite. The one home of the crop window (the video detector and the AR pipeline both use it).
pub fn crop_around(quad: &[[f64; 2]; 4], grow: f64, width: usize, height: usize) -> Option<Roi> {
    if quad.iter().any(|p| !p[0].is_finite() || !p[1].is_finite()) || !grow.is_finite() || grow < 0.0 {
        return None;
    }
    let (mut xmin, mut xmax, mut ymin, mut ymax) = (f64::INFINITY, f64::NEG_INFINITY, f64::INFINITY, f64::NEG_INFINITY);
    for p in quad {
        xmin = xmin.min(p[0]);
        xmax = xmax.max(p[0]);
        ymin = ymin.min(p[1]);
        ymax = ymax.max(p[1]);
    }
    let pad = grow * (xmax - xmin).max(ymax - ymin) + 16.0;
    let clip = |v: f64, hi: usize| v.clamp(0.0, hi as f64) as usize;
    let roi = Roi {
        x0: clip((xmin - pad).floor(), width),
        y0: clip((ymin - pad).floor(), height),
        x1: clip((xmax + pad).ceil() + 1.0, width),
        y1: clip((ymax + pad).ceil() + 1.0, height),
    };
    (roi.x1 >= roi.x0 + 16 && roi.y1 >= roi.y0 + 16).then_some(roi)
}

/// A quad's size: the square root of its area (its side when square).
fn quad_size(c: &[[f64; 2]; 4]) -> f64 {
    quad::polygon_area(c).abs().sqrt()
}

/// The photographic negative of a gray image.
fn invert(gray: &ImageView) -> ImageBuf {
    let mut out = ImageBuf::new(gray.width, gray.height, 1);
    for y in 0..gray.height {
        let src = &gray.row(y)[..gray.width];
        for (d, s) in out.data[y * gray.width..(y + 1) * gray.width].iter_mut().zip(src) {
            *d = 255 - s;
        }
    }
    out
}

/// Drops detections whose centre lies inside another, better-margin detection's quad: the same tag
/// read twice (two tags never overlap; a distance bound from the centre would drop the neighbour of a
/// slanted tag, whose diagonal is long and whose neighbours are close across it).
fn dedupe(dets: &mut Vec<Detection>) {
    dets.sort_by(|a, b| b.margin.partial_cmp(&a.margin).unwrap());
    let mut keep: Vec<Detection> = Vec::with_capacity(dets.len());
    for d in dets.drain(..) {
        let c = quad::centre(&d.corners);
        if !keep.iter().any(|k| inside(&k.corners, c)) {
            keep.push(d);
        }
    }
    *dets = keep;
}

/// Whether `p` lies inside the convex quad `q` (either orientation).
fn inside(q: &[[f64; 2]; 4], p: [f64; 2]) -> bool {
    let side = |i: usize| {
        let (a, b) = (q[i], q[(i + 1) % 4]);
        (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])
    };
    let s: [f64; 4] = std::array::from_fn(side);
    s.iter().all(|&v| v >= 0.0) || s.iter().all(|&v| v <= 0.0)
}

/// A component's signature (area and bounding box): equal in both binaries when it has no new pixel.
type Sig = (usize, usize, usize, usize, usize);

/// What a search returns: its binary image, the candidate quads, the quads of tags cut by the image's
/// edge, and its components' signatures.
type Search = (ImageBuf, Vec<quad::Quad>, Vec<quad::Quad>, HashSet<Sig>);

/// A quad of the binary image decimated by `f`, in full-resolution coordinates: decimated pixel centre i
/// is full-resolution coordinate f*i + (f-1)/2; boundary pixels lie half a decimated pixel inside the edge,
/// so the corners are pushed out from the centre.
fn to_full(q: &quad::Quad, f: usize) -> quad::Quad {
    let fs = f as f64;
    let off = (fs - 1.0) / 2.0;
    let mut c = q.corners.map(|[x, y]| [fs * x + off, fs * y + off]);
    let [cx, cy] = quad::centre(&c);
    for p in c.iter_mut() {
        let (dx, dy) = (p[0] - cx, p[1] - cy);
        let d = (dx * dx + dy * dy).sqrt().max(1e-9);
        let push = 0.5 * fs * std::f64::consts::SQRT_2;
        p[0] += dx / d * push;
        p[1] += dy / d * push;
    }
    quad::Quad { corners: c, ..q.clone() }
}

/// Detects with default parameters.
pub fn detect(img: &ImageView) -> Vec<Detection> {
    Detector::new(DetectorParams::default()).expect("default parameters are valid").detect(img)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::homography::square_to_quad;

    #[test]
    fn finds_rendered_tags_at_both_decimations() {
        let (w, h) = (200, 160);
        let quad = [[40.3, 30.6], [150.2, 42.1], [141.7, 131.4], [33.9, 120.2]];
        let hm = square_to_quad(&quad).unwrap();
        let img = crate::decode::tests_support::render_tag(w, h, 9, &hm);
        let view = ImageView::gray(&img, w, h).unwrap();
        for dec in [1, 2, 3] {
            let det = Detector::new(DetectorParams { decimate: dec, ..Default::default() }).unwrap();
            let d = det.detect(&view);
            assert_eq!(d.len(), 1, "decimate {dec}");
            assert_eq!(d[0].id, 9);
            for i in 0..4 {
                let e = ((d[0].corners[i][0] - quad[i][0]).powi(2) + (d[0].corners[i][1] - quad[i][1]).powi(2)).sqrt();
                assert!(e < 0.05, "decimate {dec} corner {i} off by {e}");
            }
        }
    }

    #[test]
    fn finds_family_markers_of_both_polarities() {
        use crate::decode_family::tests_support::render_marker;
        let (w, h) = (220, 200);
        let names = ["tag36h11", "aruco_5x5_100", "tagstandard41h12", "tagcircle21h7"];
        let fams: Vec<Arc<Family>> =
            names.iter().map(|n| Arc::new(crate::family::lookup(n).unwrap().clone())).collect();
        let det = Detector::with_families(DetectorParams::default(), &fams).unwrap();
        assert_eq!(det.family_names(), names);
        let quad = [[60.3, 50.6], [150.2, 62.1], [141.7, 141.4], [53.9, 130.2]];
        let hm = square_to_quad(&quad).unwrap();
        for fam in &fams {
            let s = 0.45 * fam.quad_cells as f64 / fam.size as f64;
            // The detected square shrunk about the centre so the whole layout stays in the image.
            let q = quad.map(|p| [100.0 + (p[0] - 100.0) * s * 2.0, 96.0 + (p[1] - 96.0) * s * 2.0]);
            let hq = square_to_quad(&q).unwrap();
            for rot in 0..4 {
                let img = render_marker(w, h, fam, 3, rot, &hq);
                let view = ImageView::gray(&img, w, h).unwrap();
                let d = det.detect(&view);
                assert_eq!(d.len(), 1, "{} rot {rot}", fam.name);
                assert_eq!((&*d[0].family, d[0].id, d[0].hamming), (fam.name.as_str(), 3, 0));
                let mut want = q;
                want.rotate_left(rot);
                for i in 0..4 {
                    let e =
                        ((d[0].corners[i][0] - want[i][0]).powi(2) + (d[0].corners[i][1] - want[i][1]).powi(2)).sqrt();
                    assert!(e < 0.05, "{} rot {rot} corner {i} off by {e}", fam.name);
                }
            }
        }
        // The course tag is not read unless selected.
        let img = crate::decode::tests_support::render_tag(w, h, 9, &hm);
        assert!(det.detect(&ImageView::gray(&img, w, h).unwrap()).is_empty());
        let both = [Arc::new(crate::family::lookup("course").unwrap().clone()), fams[0].clone()];
        let det = Detector::with_families(DetectorParams::default(), &both).unwrap();
        let d = det.detect(&ImageView::gray(&img, w, h).unwrap());
        assert_eq!((d.len(), &*d[0].family, d[0].id), (1, "course", 9));
        assert!(Detector::with_families(DetectorParams::default(), &[fams[0].clone(), fams[0].clone()]).is_err());
    }

    #[test]
    fn dedupe_keeps_close_slanted_neighbours_and_drops_a_second_reading() {
        // Two tags on neighbouring cube tops seen at a grazing angle: long diagonals (about 50 px),
        // centres 17 px apart across them (the old rule, a centre within half the diagonal, dropped one).
        let det = |corners: [[f64; 2]; 4], margin: f64| Detection {
            family: Arc::from("tag36h11"),
            id: 0,
            corners,
            homography: Matrix3::identity(),
            margin,
            id_from_track: false,
            hamming: 0,
            decision_margin: 0.0,
            llr_margin: 0.0,
            corner_sigma: [0.0; 4],
            id_candidates: 0,
            occluded: false,
            occluded_corners: [false; 4],
        };
        let a = [[280.0, 380.0], [318.0, 376.0], [325.0, 388.0], [284.0, 393.0]];
        let b = a.map(|p| [p[0] + 8.0, p[1] - 15.0]);
        let mut dets = vec![det(a, 0.3), det(b, 0.2)];
        dedupe(&mut dets);
        assert_eq!(dets.len(), 2);
        // The same tag read twice (corners a pixel apart): the better margin stands.
        let a2 = a.map(|p| [p[0] + 1.0, p[1] + 0.5]);
        let mut dets = vec![det(a2, 0.2), det(a, 0.3)];
        dedupe(&mut dets);
        assert_eq!((dets.len(), dets[0].margin), (1, 0.3));
    }

    #[test]
    fn tiny_and_empty_images_give_nothing() {
        for (w, h) in [(0, 0), (1, 1), (7, 100), (100, 3)] {
            let d = vec![0u8; w * h];
            assert!(detect(&ImageView::gray(&d, w, h).unwrap()).is_empty());
        }
        let d = vec![255u8; 64 * 64];
        assert!(detect(&ImageView::gray(&d, 64, 64).unwrap()).is_empty());
    }
}
