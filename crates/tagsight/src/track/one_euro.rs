//! The One-Euro filter (see the module doc of [`crate::track`]).

use super::*;

// ------------------------------------------------------------------------------------------------
// One-Euro filter
// ------------------------------------------------------------------------------------------------

crate::params! {
    /// Parameters of the One-Euro filter. Units: the signal's (pixels for corners) and seconds.
    /// Defaults tuned on synthetic hand-held clips with exact truth and on Tag0.mp4: the detector is
    /// accurate to a few hundredths of a pixel, so a slow filter only adds lag (1.5 Hz / 0.5 gave 0.31 px
    /// median corner error on a moving camera against 0.008 px raw); 3 Hz / 2 gives 0.08 px and still
    /// cuts jitter.
    #[derive(Copy)]
    pub struct OneEuroParams {
        /// Cutoff frequency (Hz) at zero speed: lower = less jitter, more lag when slow.
        min_cutoff: f64 = 3.0,
        /// Speed coefficient (Hz per unit/s): higher = less lag when fast.
        beta: f64 = 2.0,
        /// Cutoff (Hz) of the low-pass on the derivative.
        d_cutoff: f64 = 2.0,
    }
}

impl OneEuroParams {
    /// Checks every parameter (positive cutoffs, beta >= 0).
    pub fn validate(&self) -> Result<()> {
        if !(self.min_cutoff > 0.0 && self.min_cutoff.is_finite()) {
            return invalid(format!("min_cutoff must be a positive number of Hz, got {}", self.min_cutoff));
        }
        if !(self.beta >= 0.0 && self.beta.is_finite()) {
            return invalid(format!("beta must be >= 0, got {}", self.beta));
        }
        if !(self.d_cutoff > 0.0 && self.d_cutoff.is_finite()) {
            return invalid(format!("d_cutoff must be a positive number of Hz, got {}", self.d_cutoff));
        }
        Ok(())
    }
}

#[inline]
fn smoothing_alpha(cutoff: f64, dt: f64) -> f64 {
    let tau = 1.0 / (2.0 * std::f64::consts::PI * cutoff);
    1.0 / (1.0 + tau / dt)
}

/// A One-Euro filter over a vector of `dim` coordinates, grouped into points of `group` coordinates.
#[derive(Clone, Debug)]
pub struct OneEuro {
    /// The filter's parameters.
    pub params: OneEuroParams,
    dim: usize,
    group: usize,
    link: bool,
    x: Vec<f64>,
    dx: Vec<f64>,
    t: Option<f64>,
    /// Samples taken since the last reset.
    n: usize,
}

impl OneEuro {
    /// `group` coordinates form a point whose speed (2-norm of its derivative) sets its cutoff;
    /// `link` = all points share one cutoff from their mean speed. `group` = 1, `link` = false is the
    /// classic per-coordinate filter.
    pub fn new(params: OneEuroParams, dim: usize, group: usize, link: bool) -> Result<Self> {
        params.validate()?;
        if dim == 0 || group == 0 || !dim.is_multiple_of(group) {
            return invalid(format!("filter dimension {dim} must be a positive multiple of the group size {group}"));
        }
        Ok(Self { params, dim, group, link, x: vec![0.0; dim], dx: vec![0.0; dim], t: None, n: 0 })
    }

    /// Number of filtered values.
    pub fn dim(&self) -> usize {
        self.dim
    }

    /// Forgets the past: the next sample passes through unchanged.
    pub fn reset(&mut self) {
        self.t = None;
        self.n = 0;
        self.dx.iter_mut().for_each(|v| *v = 0.0);
    }

    /// Time of the last sample, if any.
    pub fn last_time(&self) -> Option<f64> {
        self.t
    }

    /// The current filtered value (zeros before the first sample).
    pub fn value(&self) -> &[f64] {
        &self.x
    }

    /// Filters sample `x` taken at time `t` (seconds, non-decreasing). A sample at the same time as the
    /// previous one returns the previous output.
    pub fn filter(&mut self, t: f64, x: &[f64]) -> Result<Vec<f64>> {
        if x.len() != self.dim {
            return invalid(format!("filter expects {} values, got {}", self.dim, x.len()));
        }
        if !t.is_finite() || x.iter().any(|v| !v.is_finite()) {
            return invalid("filter input and time must be finite");
        }
        let Some(t0) = self.t else {
            self.x.copy_from_slice(x);
            self.dx.iter_mut().for_each(|v| *v = 0.0);
            self.t = Some(t);
            self.n = 1;
            return Ok(self.x.clone());
        };
        let dt = t - t0;
        if dt < 0.0 {
            return invalid(format!("filter time went backwards: {t} after {t0}"));
        }
        if dt == 0.0 {
            return Ok(self.x.clone());
        }
        // The second sample seeds the derivative with its raw value (from zero it would ramp up over
        // ~1/d_cutoff seconds, and a track that starts on a moving tag would lag meanwhile).
        let ad = if self.n == 1 { 1.0 } else { smoothing_alpha(self.params.d_cutoff, dt) };
        for i in 0..self.dim {
            let raw = (x[i] - self.x[i]) / dt;
            self.dx[i] += ad * (raw - self.dx[i]);
        }
        self.n += 1;
        let ng = self.dim / self.group;
        let speeds: Vec<f64> = (0..ng)
            .map(|g| self.dx[g * self.group..(g + 1) * self.group].iter().map(|v| v * v).sum::<f64>().sqrt())
            .collect();
        let mean_speed = speeds.iter().sum::<f64>() / ng as f64;
        for g in 0..ng {
            let speed = if self.link { mean_speed } else { speeds[g] };
            let a = smoothing_alpha(self.params.min_cutoff + self.params.beta * speed, dt);
            for i in g * self.group..(g + 1) * self.group {
                self.x[i] += a * (x[i] - self.x[i]);
            }
        }
        self.t = Some(t);
        Ok(self.x.clone())
    }
}
