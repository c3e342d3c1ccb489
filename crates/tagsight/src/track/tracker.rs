//! The tracker: per-tag state, prediction, smoothing, the pose choice (see [`crate::track`]).

use super::*;
use std::collections::BTreeMap;

// ------------------------------------------------------------------------------------------------
// Tracker
// ------------------------------------------------------------------------------------------------

/// Where a track's current corners come from.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum TrackState {
    /// Detected in the last frame.
    Detected,
    /// Not detected, carried over by the aligner (at most `max_bridge` frames in a row).
    Bridged,
    /// Neither: the track is dropped at the next [`Tracker::prune`].
    Lost,
}

impl TrackState {
    /// The state's name in records ("detected", "bridged", "lost").
    pub fn as_str(&self) -> &'static str {
        match self {
            TrackState::Detected => "detected",
            TrackState::Bridged => "bridged",
            TrackState::Lost => "lost",
        }
    }
}

crate::params! {
    /// Parameters of the [`Tracker`].
    #[derive(Copy)]
    pub struct TrackParams {
        /// Smooth corners at all (false: the raw corners are passed through).
        smooth: bool = true,
        /// Consecutive frames a tag may be bridged by the aligner before it is lost (each bridged frame is
        /// verified by the alignment's correlation; 30 = one second at 30 fps).
        max_bridge: usize = 30,
        /// Pose choice: a solution is plausible when its reprojection error is at most
        /// `max(ambiguity_ratio * best, best + ambiguity_px)`.
        ambiguity_ratio: f64 = 3.0,
        /// See `ambiguity_ratio`.
        ambiguity_px: f64 = 1.0,
        /// A detection farther than this many tag sides from the prediction restarts the track (the
        /// filter would otherwise drag the corners across the image).
        jump: f64 = 0.5,
        ;
        /// Corner smoothing (pixels, seconds). Applied to detected and bridged corners alike.
        nested filter: OneEuroParams,
    }
}

impl TrackParams {
    /// Checks every parameter.
    pub fn validate(&self) -> Result<()> {
        self.filter.validate()?;
        if !(self.ambiguity_ratio >= 1.0) || !(self.ambiguity_px >= 0.0) {
            return invalid("ambiguity_ratio must be >= 1 and ambiguity_px >= 0");
        }
        if !(self.jump > 0.0) {
            return invalid("jump must be > 0");
        }
        Ok(())
    }
}

/// The track of one tag ID.
#[derive(Clone, Debug)]
pub struct TagTrack {
    /// The tag's ID.
    pub id: u32,
    /// Where its current corners come from.
    pub state: TrackState,
    /// Last measured corners (detected or aligned), unsmoothed: the aligner's template comes from here.
    pub raw: Quad,
    /// Last output corners (smoothed).
    pub corners: Quad,
    /// Corner velocity (pixels per second), smoothed, for prediction.
    pub velocity: Quad,
    /// Time of the last measurement.
    pub time: f64,
    /// Consecutive bridged frames.
    pub bridged: usize,
    /// Rotation of the last chosen pose, if any.
    pub rotation: Option<Matrix3<f64>>,
    /// Frames since the track started (measurements).
    pub age: usize,
    /// Running evidence (EMA of log error ratios) that the unchosen pose branch is the right one.
    pub evidence: f64,
    /// Detections whose corner labels were turned back to the track's orientation.
    pub reoriented: usize,
    filter: OneEuro,
}

fn flat(q: &Quad) -> [f64; 8] {
    [q[0][0], q[0][1], q[1][0], q[1][1], q[2][0], q[2][1], q[3][0], q[3][1]]
}

fn unflat(v: &[f64]) -> Quad {
    [[v[0], v[1]], [v[2], v[3]], [v[4], v[5]], [v[6], v[7]]]
}

impl TagTrack {
    fn new(id: u32, t: f64, corners: &Quad, params: &TrackParams) -> Result<Self> {
        let mut filter = OneEuro::new(params.filter, 8, 2, true)?;
        filter.filter(t, &flat(corners))?;
        Ok(Self {
            id,
            state: TrackState::Detected,
            raw: *corners,
            corners: *corners,
            velocity: [[0.0; 2]; 4],
            time: t,
            bridged: 0,
            rotation: None,
            age: 1,
            evidence: 0.0,
            reoriented: 0,
            filter,
        })
    }

    /// Constant-velocity prediction of the raw corners at time `t`.
    pub fn predict(&self, t: f64) -> Quad {
        let dt = (t - self.time).clamp(0.0, 0.5);
        let mut q = self.raw;
        for (p, v) in q.iter_mut().zip(&self.velocity) {
            p[0] += v[0] * dt;
            p[1] += v[1] * dt;
        }
        q
    }

    fn measure(&mut self, t: f64, corners: &Quad, params: &TrackParams) -> Result<Quad> {
        if !quad_ok(corners) || !t.is_finite() {
            return invalid("track update: corners and time must be finite");
        }
        let dt = t - self.time;
        if dt < 0.0 {
            return invalid(format!("track update: time went backwards ({t} after {})", self.time));
        }
        if dt > 0.0 {
            // Velocity from consecutive measurements, lightly smoothed (half weight to the newest).
            for i in 0..4 {
                for k in 0..2 {
                    let v = (corners[i][k] - self.raw[i][k]) / dt;
                    self.velocity[i][k] = if self.age > 1 { 0.5 * self.velocity[i][k] + 0.5 * v } else { v };
                }
            }
        }
        self.raw = *corners;
        self.time = t;
        self.age += 1;
        self.corners = if params.smooth { unflat(&self.filter.filter(t, &flat(corners))?) } else { *corners };
        Ok(self.corners)
    }

    /// Restarts the track at a new position (after a jump or a loss). The smoothing restarts; the
    /// velocity is the jump's over its time when that is short (a fast tag keeps its speed; after a real
    /// teleport the next frame's measurement brings it back), zero otherwise.
    fn restart(&mut self, t: f64, corners: &Quad) -> Result<()> {
        self.filter.reset();
        self.filter.filter(t, &flat(corners))?;
        let dt = t - self.time;
        self.velocity = [[0.0; 2]; 4];
        if dt > 0.0 && dt <= 0.5 {
            for i in 0..4 {
                for k in 0..2 {
                    self.velocity[i][k] = (corners[i][k] - self.raw[i][k]) / dt;
                }
            }
        }
        self.raw = *corners;
        self.corners = *corners;
        self.time = t;
        self.age = 1;
        self.rotation = None;
        self.evidence = 0.0;
        Ok(())
    }

    /// Chooses among pose solutions `(R, reprojection error)`: of those with a plausible error, the one
    /// whose rotation is closest to the previous choice; the lowest error when there is no previous
    /// choice. Remembers the choice. Returns its index.
    ///
    /// Hysteresis against locking onto the wrong branch (when the first frames picked it by noise): the
    /// log ratio of the chosen branch's error to the other's is averaged over recent frames (EMA, about
    /// 10 frames); when the other branch has been clearly better (mean ratio > 1.6) the track switches
    /// to it once and the average restarts.
    pub fn choose_pose(&mut self, candidates: &[(Matrix3<f64>, f64)], params: &TrackParams) -> Result<usize> {
        let mut i = choose_pose(self.rotation.as_ref(), candidates, params)?;
        if candidates.len() == 2 && self.rotation.is_some() {
            let (ec, eo) = (candidates[i].1, candidates[1 - i].1);
            if ec.is_finite() && eo.is_finite() {
                let r = ((ec + 0.05) / (eo + 0.05)).ln();
                self.evidence = 0.9 * self.evidence + 0.1 * r;
                if self.evidence > 1.6f64.ln() {
                    i = 1 - i;
                    self.evidence = 0.0;
                }
            }
        } else {
            self.evidence = 0.0;
        }
        self.rotation = Some(candidates[i].0);
        Ok(i)
    }
}

/// The pose choice of [`TagTrack::choose_pose`] without a track: `previous` = the last rotation.
pub fn choose_pose(
    previous: Option<&Matrix3<f64>>,
    candidates: &[(Matrix3<f64>, f64)],
    params: &TrackParams,
) -> Result<usize> {
    if candidates.is_empty() {
        return invalid("no pose candidates to choose from");
    }
    let errs: Vec<f64> = candidates.iter().map(|c| if c.1.is_finite() { c.1 } else { f64::INFINITY }).collect();
    let (best_i, best) =
        errs.iter().copied().enumerate().fold((0, f64::INFINITY), |a, (i, e)| if e < a.1 { (i, e) } else { a });
    let Some(prev) = previous else { return Ok(best_i) };
    if !best.is_finite() {
        return Ok(best_i);
    }
    let limit = (params.ambiguity_ratio * best).max(best + params.ambiguity_px);
    let mut pick = best_i;
    let mut pick_angle = rotation_angle(prev, &candidates[best_i].0);
    for (i, c) in candidates.iter().enumerate() {
        if errs[i] <= limit {
            let a = rotation_angle(prev, &c.0);
            if a < pick_angle {
                pick = i;
                pick_angle = a;
            }
        }
    }
    Ok(pick)
}

/// All tracks of a video: one per tag ID.
#[derive(Clone, Debug)]
pub struct Tracker {
    /// The tracking parameters.
    pub params: TrackParams,
    tracks: BTreeMap<u32, TagTrack>,
}

impl Tracker {
    /// A tracker with no tracks; validates the parameters.
    pub fn new(params: TrackParams) -> Result<Self> {
        params.validate()?;
        Ok(Self { params, tracks: BTreeMap::new() })
    }

    /// The track of tag `id`.
    pub fn track(&self, id: u32) -> Option<&TagTrack> {
        self.tracks.get(&id)
    }

    /// The track of tag `id`, mutable.
    pub fn track_mut(&mut self, id: u32) -> Option<&mut TagTrack> {
        self.tracks.get_mut(&id)
    }

    /// IDs of the live (not lost) tracks.
    pub fn ids(&self) -> Vec<u32> {
        self.tracks.values().filter(|t| t.state != TrackState::Lost).map(|t| t.id).collect()
    }

    /// A detection of tag `id` at time `t`: returns the smoothed corners. A detection of a live track
    /// whose corners sit where predicted but labelled turned by 90°/180° (an orientation misread) is
    /// re-labelled in the track's order; [`TagTrack::raw`] then holds the re-labelled corners.
    pub fn detected(&mut self, id: u32, t: f64, corners: &Quad) -> Result<Quad> {
        let params = self.params;
        if !quad_ok(corners) {
            return invalid("detected corners must be finite");
        }
        match self.tracks.get_mut(&id) {
            // A lost track not yet pruned (a session remembers lost tracks for a while) continues where
            // it is found near its prediction, its pose branch kept; elsewhere it restarts.
            Some(tr) => {
                let pred = tr.predict(t);
                let size = quad_size(&tr.raw).max(1.0);
                let off_by = |q: &Quad| max_corner_dist(&pred, q);
                // The same quad with its corners in the track's order: a blurred orientation cell can make
                // the decoder read the tag turned by 90°; where the track is sure (the quad sits where it
                // is predicted, only its labels turned), the track's orientation wins.
                let mut c = *corners;
                let mut off = off_by(&c);
                if off > params.jump * size {
                    for k in 1..4 {
                        let q: Quad = std::array::from_fn(|i| corners[(i + k) % 4]);
                        let o = off_by(&q);
                        if o < off && o < 0.5 * params.jump * size {
                            c = q;
                            off = o;
                        }
                    }
                    if c != *corners {
                        tr.reoriented += 1;
                    }
                }
                if off > params.jump * size || t < tr.time {
                    tr.restart(t, &c)?;
                } else {
                    tr.measure(t, &c, &params)?;
                }
                tr.state = TrackState::Detected;
                tr.bridged = 0;
                Ok(tr.corners)
            }
            None => {
                let tr = TagTrack::new(id, t, corners, &params)?;
                let c = tr.corners;
                self.tracks.insert(id, tr);
                Ok(c)
            }
        }
    }

    /// Tag `id` was not detected but the aligner found it at `corners`. Returns the smoothed corners, or
    /// `None` (and the track is lost) when it has been bridged `max_bridge` frames already.
    pub fn bridged(&mut self, id: u32, t: f64, corners: &Quad) -> Result<Option<Quad>> {
        let params = self.params;
        let Some(tr) = self.tracks.get_mut(&id) else {
            return invalid(format!("no track for tag {id}"));
        };
        if tr.state == TrackState::Lost || tr.bridged >= params.max_bridge {
            tr.state = TrackState::Lost;
            return Ok(None);
        }
        tr.measure(t, corners, &params)?;
        tr.state = TrackState::Bridged;
        tr.bridged += 1;
        Ok(Some(tr.corners))
    }

    /// Tag `id` was neither detected nor bridged: the track is lost.
    pub fn missed(&mut self, id: u32) {
        if let Some(tr) = self.tracks.get_mut(&id) {
            tr.state = TrackState::Lost;
        }
    }

    /// Drops the track of tag `id`.
    pub fn forget(&mut self, id: u32) {
        self.tracks.remove(&id);
    }

    /// Drops lost tracks.
    pub fn prune(&mut self) {
        self.tracks.retain(|_, t| t.state != TrackState::Lost);
    }

    /// Drops every track.
    pub fn reset(&mut self) {
        self.tracks.clear();
    }
}
