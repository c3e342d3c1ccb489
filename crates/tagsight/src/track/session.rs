//! The video session: one object that owns everything done per frame of a video — detection (the full
//! frame at a cadence, windows around the tracks' predictions in between), tracking, bridging unread
//! frames by alignment, the pose and the choice between its two solutions over the track, and corner
//! smoothing. `ARPipeline`, `VideoDetector` and the CLI on video are thin Python over
//! [`Session::step`]; Python keeps I/O, drawing and the command line.
//!
//! A frame's step:
//! 1. **Search.** Between full-frame searches (at least every `full_every` frames) only windows around
//!    the live tracks' predictions are searched ([`crop_around`] grown by `crop_grow`, the tag's ID as the
//!    decoder's prior); a track not found there makes this a full-frame frame. After a full-frame search,
//!    tracks still not found — live ones and those lost within the last `memory` frames — are searched
//!    for near their predictions with their ID as the prior (readings too degraded to rule out other IDs
//!    on their own are read as the track's ID when compatible: `id_from_track`).
//! 2. **Unsure IDs.** A full-frame detection whose ID is not certain takes the ID of the track it sits
//!    on when that ID is among its candidates; otherwise it is reported as it is (`id_certain` false) and
//!    starts no track.
//! 3. **Tracks.** Each found tag updates its track (corners smoothed by the One-Euro filter; a detection
//!    whose labels turned by 90° where the track is sure is re-labelled); a live track not found is
//!    bridged by aligning its last detected appearance (with a margin of the paper around it) to the
//!    frame, for at most `track_max_bridge` frames and only while the alignment correlates; then it is
//!    lost, and searched for during `memory` frames more before it is forgotten.
//! 4. **Pose.** Both solutions of the planar ambiguity are computed; the track keeps to its branch (the
//!    solution nearest its last rotation among those with a plausible error, switching only on evidence
//!    averaged over frames, see [`TagTrack::choose_pose`]); when both are far from it the pose is also
//!    refined from the track's last pose, so its branch stays available.

use super::*;
use crate::camera::Camera;
use crate::detect::{crop_around, Detection, Detector};
use crate::image::ImageBuf;
use crate::pose::{ambiguity_llr, estimate_pose, refine_pose_from, tag_object_points, Pose, PoseParams};
use std::collections::BTreeMap;
use std::sync::Arc;
use std::time::Instant;

crate::params! {
    /// Parameters of a [`Session`] (its own, the tracker's and the aligner's; flattened for Python as
    /// `full_every`, `track_max_bridge`, `track_filter_min_cutoff`, `align_margin`, ...).
    pub struct SessionParams {
        /// The full frame is searched at least every this many frames (1 = every frame); in between only
        /// windows around the tracks' predictions are searched, unless a track is not found there.
        full_every: usize = 15,
        /// The search window around a track's prediction, and the aligner's template crop: the
        /// prediction's bounding box grown by this many tag sizes each way (plus 16 px).
        crop_grow: f64 = 0.4,
        /// The least normalised cross-correlation of an alignment that bridges a frame.
        min_score: f64 = 0.75,
        /// The least share of the aligner's template that must land inside the frame.
        min_coverage: f64 = 0.6,
        /// Frames a lost track is still searched for near its prediction, with its ID as the decoder's
        /// prior, before it is forgotten; found again, it continues (its pose branch too). 0: forget at once.
        memory: usize = 10,
        /// When both pose solutions are farther than this (degrees) from the track's last rotation, the
        /// pose is also refined from the track's last pose (small blurred tags: the solver's refinement can
        /// collapse both solutions onto one minimum).
        refine_from_previous_deg: f64 = 25.0,
        /// Poses at all (false: corners and homographies only; no camera needed).
        poses: bool = true,
        ;
        /// The tracker: smoothing, bridging length, pose choice.
        nested track: TrackParams,
        /// The bridging aligner.
        nested align: AlignParams,
    }
}

impl SessionParams {
    /// Checks every parameter.
    pub fn validate(&self) -> Result<()> {
        if self.full_every == 0 {
            return invalid("full_every must be at least 1");
        }
        if !(self.crop_grow >= 0.0 && self.crop_grow <= 10.0) {
            return invalid(format!("crop_grow must be in [0, 10], got {}", self.crop_grow));
        }
        if !(self.min_score > 0.0 && self.min_score <= 1.0) {
            return invalid(format!("min_score must be in (0, 1], got {}", self.min_score));
        }
        if !(self.min_coverage > 0.0 && self.min_coverage <= 1.0) {
            return invalid(format!("min_coverage must be in (0, 1], got {}", self.min_coverage));
        }
        if !(self.refine_from_previous_deg >= 0.0 && self.refine_from_previous_deg <= 180.0) {
            return invalid("refine_from_previous_deg must be in [0, 180]");
        }
        self.track.validate()
    }
}

/// A pose chosen by the session: `pose` is the solution the track keeps to, `alternative` the other one
/// (the other branch of the planar ambiguity), `llr` how much better `pose` explains the corners than
/// `alternative` at the corners' measured noise ([`ambiguity_llr`]; None without a noise estimate, e.g.
/// bridged corners). A negative `llr` means the track holds to its branch although this frame alone
/// prefers the other.
#[derive(Clone, Debug, PartialEq)]
pub struct ChosenPose {
    /// The chosen solution.
    pub pose: Pose,
    /// The other solution, if any.
    pub alternative: Option<Pose>,
    /// Log-likelihood ratio of `pose` over `alternative`.
    pub llr: Option<f64>,
}

/// One tag in one frame, as the session reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct Record {
    /// The marker family's canonical name.
    pub family: Arc<str>,
    /// The tag's ID.
    pub id: u32,
    /// The corners reported (smoothed when the track smooths), TL, TR, BR, BL.
    pub corners: Quad,
    /// The corners measured in this frame (detected or aligned), in the track's corner order.
    pub raw: Quad,
    /// Unit tag square → image, from `corners`.
    pub homography: Matrix3<f64>,
    /// Detected in this frame, or bridged by alignment.
    pub state: TrackState,
    /// `corners` are the track's (smoothed, re-labelled or bridged) rather than the detection's own.
    pub tracked: bool,
    /// The detection of this frame (None when bridged).
    pub detection: Option<Detection>,
    /// The pose (None without a camera, with `poses` off, or when the corners give none).
    pub pose: Option<ChosenPose>,
    /// Bridged: the alignment's normalised cross-correlation.
    pub score: Option<f64>,
    /// Whether the record belongs to a track (false: a tag whose ID is unsure and that sits on no track
    /// with one of its candidate IDs, reported as detected).
    pub on_track: bool,
}

/// Counters of a session, for reports and benchmarks (times in seconds).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct SessionStats {
    /// Frames stepped.
    pub frames: usize,
    /// Records of detected tags.
    pub detected: usize,
    /// Records of bridged tags.
    pub bridged: usize,
    /// Tracks found in their prediction's window (without a full-frame search).
    pub crop_hits: usize,
    /// Full-frame searches.
    pub full_searches: usize,
    /// Tracks found again near their prediction after the full search missed them.
    pub recovered: usize,
    /// Unsure IDs settled by the track they sit on.
    pub id_from_track: usize,
    /// Poses also refined from the track's last pose.
    pub pose_from_previous: usize,
    /// Corners that gave no pose.
    pub no_pose: usize,
    /// Time spent detecting.
    pub t_detect: f64,
    /// Time spent aligning.
    pub t_align: f64,
    /// Time spent on poses.
    pub t_pose: f64,
}

/// What a track remembers of its last detection: the frame around it (the aligner's template source)
/// and the corners in that crop.
struct Key {
    crop: ImageBuf,
    corners: Quad,
}

/// The per-frame state of a video (see the module documentation).
pub struct Session {
    params: SessionParams,
    detector: Arc<Detector>,
    camera: Option<Camera>,
    tag_size: f64,
    tracker: Tracker,
    /// Track key → (family, id); a key is the index.
    names: Vec<(Arc<str>, u32)>,
    keys: BTreeMap<u32, Key>,
    last_pose: BTreeMap<u32, Pose>,
    /// Lost tracks kept in memory: frames since lost.
    lost_for: BTreeMap<u32, usize>,
    since_full: usize,
    last_time: Option<f64>,
    /// Counters since the session began (not reset by [`Session::reset`]).
    pub stats: SessionStats,
}

/// A copy of the pixels of `img` inside `roi`.
fn copy_roi(img: &ImageView, x0: usize, y0: usize, x1: usize, y1: usize) -> ImageBuf {
    let (w, h, ch) = (x1 - x0, y1 - y0, img.channels);
    let mut out = ImageBuf::new(w, h, ch);
    for y in 0..h {
        let row = img.row(y0 + y);
        out.data[y * w * ch..(y + 1) * w * ch].copy_from_slice(&row[x0 * ch..x1 * ch]);
    }
    out
}

impl Session {
    /// A session reading tags with `detector`; poses with `camera` (None: no poses until
    /// [`set_camera`](Self::set_camera)) for tags of side `tag_size`.
    pub fn new(detector: Arc<Detector>, camera: Option<Camera>, tag_size: f64, params: SessionParams) -> Result<Self> {
        params.validate()?;
        if !(tag_size > 0.0 && tag_size.is_finite()) {
            return invalid(format!("tag_size must be a positive number, got {tag_size}"));
        }
        let camera = match camera {
            Some(c) => Some(Camera::new(c.k, c.dist)?),
            None => None,
        };
        Ok(Self {
            tracker: Tracker::new(params.track)?,
            params,
            detector,
            camera,
            tag_size,
            names: Vec::new(),
            keys: BTreeMap::new(),
            last_pose: BTreeMap::new(),
            lost_for: BTreeMap::new(),
            since_full: 0,
            last_time: None,
            stats: SessionStats::default(),
        })
    }

    /// The parameters.
    pub fn params(&self) -> &SessionParams {
        &self.params
    }

    /// The camera poses are computed with, if any.
    pub fn camera(&self) -> Option<&Camera> {
        self.camera.as_ref()
    }

    /// Sets the camera and tag size of the poses (tracks are kept).
    pub fn set_camera(&mut self, camera: Option<Camera>, tag_size: f64) -> Result<()> {
        if !(tag_size > 0.0 && tag_size.is_finite()) {
            return invalid(format!("tag_size must be a positive number, got {tag_size}"));
        }
        self.camera = match camera {
            Some(c) => Some(Camera::new(c.k, c.dist)?),
            None => None,
        };
        if (tag_size - self.tag_size).abs() > 0.0 {
            self.last_pose.clear(); // translations are in tag units: the old ones no longer compare
        }
        self.tag_size = tag_size;
        Ok(())
    }

    /// Forgets every track (after a cut in the video, or a new clip).
    pub fn reset(&mut self) {
        self.tracker.reset();
        self.names.clear();
        self.keys.clear();
        self.last_pose.clear();
        self.lost_for.clear();
        self.since_full = 0;
        self.last_time = None;
    }

    /// The IDs (family, id) of the live tracks and their predicted corners at time `t`.
    pub fn predictions(&self, t: f64) -> Vec<(Arc<str>, u32, Quad)> {
        self.tracker
            .ids()
            .into_iter()
            .filter_map(|k| {
                self.tracker
                    .track(k)
                    .map(|tr| (self.names[k as usize].0.clone(), self.names[k as usize].1, tr.predict(t)))
            })
            .collect()
    }

    fn detect_near(&mut self, img: &ImageView, pred: &Quad, family: &str, id: u32) -> Vec<Detection> {
        let t0 = Instant::now();
        let expect = (family == "course").then_some(id);
        let out = self.detector.detect_near(img, pred, self.params.crop_grow, expect);
        self.stats.t_detect += t0.elapsed().as_secs_f64();
        out
    }

    /// Processes the frame taken at time `t` (seconds; a time before the last one starts afresh, as a
    /// new clip). Returns one record per tag: tracked ones by (family, id), then untracked ones.
    pub fn step(&mut self, img: &ImageView, t: f64) -> Result<Vec<Record>> {
        if !t.is_finite() {
            return invalid(format!("frame time must be finite, got {t}"));
        }
        if self.last_time.is_some_and(|lt| t < lt) {
            self.reset();
        }
        self.last_time = Some(t);
        self.stats.frames += 1;

        // Tracks to look for: live ones (key, family, id, prediction, size).
        let live: Vec<u32> = self.tracker.ids();
        let pred_of = |s: &Self, k: u32| s.tracker.track(k).map(|tr| tr.predict(t));
        let mut found: BTreeMap<u32, Detection> = BTreeMap::new();
        let mut extra: Vec<Detection> = Vec::new();

        // 1. Windows around the predictions, between full-frame searches.
        let mut full = live.is_empty() || self.since_full + 1 >= self.params.full_every;
        if !full {
            for &k in &live {
                let Some(pred) = pred_of(self, k) else { continue };
                let (fam, id) = self.names[k as usize].clone();
                let size = quad_size(&pred).max(1.0);
                let best = self
                    .detect_near(img, &pred, &fam, id)
                    .into_iter()
                    .filter(|d| d.family == fam && d.id == id && d.id_certain())
                    .filter(|d| dist(centre(&d.corners), centre(&pred)) < size)
                    .min_by(|a, b| max_corner_dist(&a.corners, &pred).total_cmp(&max_corner_dist(&b.corners, &pred)));
                if let Some(d) = best {
                    self.stats.crop_hits += 1;
                    found.insert(k, d);
                }
            }
            if live.iter().any(|k| !found.contains_key(k)) {
                full = true;
            }
        }
        if full {
            self.since_full = 0;
            self.stats.full_searches += 1;
            let t0 = Instant::now();
            let dets = self.detector.detect(img);
            self.stats.t_detect += t0.elapsed().as_secs_f64();
            // Full-frame results replace the windows' (they saw those tags too).
            found.clear();
            self.associate(dets, t, &mut found, &mut extra);
            // Tracks still not found, live or remembered: near their predictions, with the ID as the prior.
            for k in self.tracker_keys() {
                if found.contains_key(&k) {
                    continue;
                }
                let Some(pred) = pred_of(self, k) else { continue };
                let size = quad_size(&pred).max(1.0);
                let (fam, id) = self.names[k as usize].clone();
                let taken: Vec<[f64; 2]> = found.values().chain(extra.iter()).map(|d| centre(&d.corners)).collect();
                let best = self
                    .detect_near(img, &pred, &fam, id)
                    .into_iter()
                    .filter(|d| d.family == fam && d.id == id && d.id_certain())
                    .filter(|d| dist(centre(&d.corners), centre(&pred)) < size)
                    .filter(|d| taken.iter().all(|&c| dist(c, centre(&d.corners)) >= 0.5 * size))
                    .min_by(|a, b| {
                        dist(centre(&a.corners), centre(&pred)).total_cmp(&dist(centre(&b.corners), centre(&pred)))
                    });
                if let Some(d) = best {
                    self.stats.recovered += 1;
                    found.insert(k, d);
                }
            }
        } else {
            self.since_full += 1;
        }

        // 2. Tracks updated by their detections.
        let mut records = Vec::new();
        let found_keys: Vec<u32> = found.keys().copied().collect();
        for (k, d) in found {
            let c = self.tracker.detected(k, t, &d.corners)?;
            let raw = self.tracker.track(k).map_or(d.corners, |tr| tr.raw);
            self.lost_for.remove(&k);
            // The aligner's template reaches `align.margin` tag sides around the tag: the key crop holds it.
            let key_grow = self.params.crop_grow.max(self.params.align.margin + 0.1);
            if let Some(roi) = crop_around(&raw, key_grow, img.width, img.height) {
                let crop = copy_roi(img, roi.x0, roi.y0, roi.x1, roi.y1);
                let (ox, oy) = (roi.x0 as f64, roi.y0 as f64);
                self.keys.insert(k, Key { crop, corners: raw.map(|p| [p[0] - ox, p[1] - oy]) });
            }
            let sigma = d.corner_sigma;
            let pose = self.pose(Some(k), &c, Some(&sigma));
            let tracked = max_corner_dist(&c, &d.corners) > 1e-9;
            let (family, id) = (d.family.clone(), d.id);
            records.push(Record {
                family,
                id,
                corners: c,
                raw,
                homography: square_to_quad(&c).unwrap_or(d.homography),
                state: TrackState::Detected,
                tracked,
                detection: Some(d),
                pose,
                score: None,
                on_track: true,
            });
            self.stats.detected += 1;
        }

        // 3. Live tracks not found: bridged by alignment, or lost.
        for &k in &live {
            if found_keys.contains(&k) {
                continue;
            }
            let mut bridged = None;
            if self.params.track.max_bridge > 0 {
                if let (Some(key), Some(pred)) = (self.keys.get(&k), pred_of(self, k)) {
                    let t0 = Instant::now();
                    let a = align(&key.crop.view(), &key.corners, img, &pred, &self.params.align);
                    self.stats.t_align += t0.elapsed().as_secs_f64();
                    if let Ok(a) = a {
                        if a.score >= self.params.min_score && a.coverage >= self.params.min_coverage {
                            if let Some(c) = self.tracker.bridged(k, t, &a.corners)? {
                                bridged = Some((c, a.corners, a.score));
                            }
                        }
                    }
                }
            }
            match bridged {
                Some((c, raw, score)) => {
                    let pose = self.pose(Some(k), &c, None);
                    let (family, id) = self.names[k as usize].clone();
                    records.push(Record {
                        family,
                        id,
                        corners: c,
                        raw,
                        homography: square_to_quad(&c).unwrap_or_else(Matrix3::identity),
                        state: TrackState::Bridged,
                        tracked: true,
                        detection: None,
                        pose,
                        score: Some(score),
                        on_track: true,
                    });
                    self.stats.bridged += 1;
                }
                None => {
                    self.tracker.missed(k);
                    self.lost_for.insert(k, 0);
                }
            }
        }
        // Remembered lost tracks age; past `memory` frames they are forgotten.
        let mut forget = Vec::new();
        for (k, n) in self.lost_for.iter_mut() {
            if !live.contains(k) {
                *n += 1;
            }
            if *n >= self.params.memory {
                forget.push(*k);
            }
        }
        for k in forget {
            self.lost_for.remove(&k);
            self.tracker.forget(k);
            self.keys.remove(&k);
            self.last_pose.remove(&k);
        }

        // 4. Untracked tags: unsure IDs on no track of theirs.
        records.sort_by(|a, b| (&*a.family, a.id).cmp(&(&*b.family, b.id)));
        for d in extra {
            let sigma = d.corner_sigma;
            let pose = self.pose(None, &d.corners, Some(&sigma));
            records.push(Record {
                family: d.family.clone(),
                id: d.id,
                corners: d.corners,
                raw: d.corners,
                homography: d.homography,
                state: TrackState::Detected,
                tracked: false,
                detection: Some(d),
                pose,
                score: None,
                on_track: false,
            });
            self.stats.detected += 1;
        }
        Ok(records)
    }

    /// Assigns the detections of a full-frame search to tracks: each track takes the nearest detection
    /// (by centre, within one tag size of its prediction) that could be its tag — its ID, or an unsure
    /// reading with its ID among the candidates (the track then settles the ID) — nearest pairs first, so
    /// two tags with one ID stay apart. A certain detection left over takes the one track of its ID left
    /// over (a tag that moved more than its size), or starts a track; an unsure one is reported untracked.
    fn associate(
        &mut self,
        dets: Vec<Detection>,
        t: f64,
        found: &mut BTreeMap<u32, Detection>,
        extra: &mut Vec<Detection>,
    ) {
        let keys = self.tracker_keys();
        let preds: Vec<(u32, Quad)> =
            keys.iter().filter_map(|&k| self.tracker.track(k).map(|tr| (k, tr.predict(t)))).collect();
        let could_be = |d: &Detection, k: u32| {
            let (fam, id) = &self.names[k as usize];
            *fam == d.family
                && (d.id == *id && d.id_certain() || !d.id_certain() && *id < 32 && d.id_candidates & (1 << *id) != 0)
        };
        let mut pairs: Vec<(f64, usize, u32)> = Vec::new();
        for (i, d) in dets.iter().enumerate() {
            for (k, p) in &preds {
                let dd = dist(centre(&d.corners), centre(p));
                if could_be(d, *k) && dd < quad_size(p).max(1.0) {
                    pairs.push((dd, i, *k));
                }
            }
        }
        pairs.sort_by(|a, b| a.0.total_cmp(&b.0));
        let mut det_of: Vec<Option<u32>> = vec![None; dets.len()];
        let mut taken: Vec<u32> = Vec::new();
        for (_, i, k) in pairs {
            if det_of[i].is_none() && !taken.contains(&k) {
                det_of[i] = Some(k);
                taken.push(k);
            }
        }
        let mut spare: Vec<u32> = keys.iter().copied().filter(|k| !taken.contains(k)).collect();
        for (mut d, k) in dets.into_iter().zip(det_of) {
            let k = match k {
                Some(k) => {
                    if !d.id_certain() {
                        d.id = self.names[k as usize].1;
                        d.id_candidates = 1 << d.id;
                        d.id_from_track = true;
                        self.stats.id_from_track += 1;
                    }
                    k
                }
                None if !d.id_certain() => {
                    extra.push(d);
                    continue;
                }
                None => {
                    let same: Vec<u32> =
                        spare.iter().copied().filter(|&k| self.names[k as usize] == (d.family.clone(), d.id)).collect();
                    if same.len() == 1 {
                        spare.retain(|&k| k != same[0]);
                        same[0]
                    } else {
                        self.names.push((d.family.clone(), d.id));
                        (self.names.len() - 1) as u32
                    }
                }
            };
            found.insert(k, d);
        }
    }

    /// Keys of every track the tracker holds (live and remembered).
    fn tracker_keys(&self) -> Vec<u32> {
        (0..self.names.len() as u32).filter(|&k| self.tracker.track(k).is_some()).collect()
    }

    /// The pose of `corners`, chosen over track `key` when given.
    fn pose(&mut self, key: Option<u32>, corners: &Quad, sigma: Option<&[f64; 4]>) -> Option<ChosenPose> {
        if !self.params.poses {
            return None;
        }
        let cam = self.camera?;
        let t0 = Instant::now();
        let out = self.pose_inner(key, corners, sigma, &cam);
        self.stats.t_pose += t0.elapsed().as_secs_f64();
        if out.is_none() {
            self.stats.no_pose += 1;
        }
        out
    }

    fn pose_inner(
        &mut self,
        key: Option<u32>,
        corners: &Quad,
        sigma: Option<&[f64; 4]>,
        cam: &Camera,
    ) -> Option<ChosenPose> {
        let obj = tag_object_points(self.tag_size);
        let est = estimate_pose(corners, &obj, cam, &PoseParams::default()).ok()?;
        let llr_of = |a: &Pose, b: &Pose| sigma.and_then(|s| ambiguity_llr(corners, &obj, cam, a, b, s).ok());
        let Some(k) = key else {
            let llr = est.alternative.as_ref().and_then(|alt| llr_of(&est.best, alt));
            return Some(ChosenPose { pose: est.best, alternative: est.alternative, llr });
        };
        let mut cands = vec![est.best];
        cands.extend(est.alternative);
        let has_rotation = self.tracker.track(k).is_some_and(|tr| tr.rotation.is_some());
        if has_rotation {
            if let Some(prev) = self.last_pose.get(&k) {
                let far = cands.iter().map(|p| rotation_angle(&prev.r, &p.r)).fold(f64::INFINITY, f64::min);
                if far > self.params.refine_from_previous_deg.to_radians() {
                    if let Ok(p) = refine_pose_from(corners, &obj, cam, prev, 50) {
                        cands.push(p);
                        self.stats.pose_from_previous += 1;
                    }
                }
            }
        }
        let scored: Vec<(Matrix3<f64>, f64)> =
            cands.iter().map(|p| (p.r, p.reprojection_error.unwrap_or(f64::INFINITY))).collect();
        let params = self.params.track;
        let i = self.tracker.track_mut(k)?.choose_pose(&scored, &params).ok()?;
        let chosen = cands[i];
        // The other solution: the IPPE pair's other member, or the best solution when the chosen one came
        // from the previous pose.
        let other = if i == 0 { est.alternative } else { Some(est.best) };
        let llr = other.as_ref().and_then(|o| llr_of(&chosen, o));
        self.last_pose.insert(k, chosen);
        Some(ChosenPose { pose: chosen, alternative: other, llr })
    }
}
