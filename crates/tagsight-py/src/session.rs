//! Bindings of the video session (`tagsight::track::Session`): `Session(detector, params, K, dist,
//! tag_size)`, `step(image, t) -> [record tuples]`. The Python wrappers (python/tagsight/ar.py's
//! `ARPipeline`, python/tagsight/detect.py's `VideoDetector`) turn the tuples into their records.

use crate::convert::{detached, guard, image_arg, params_docs, params_from_dict, params_to_dict, to_py};
use crate::detect::{raw, PyDetector, RawDetection};
use crate::geometry::{camera_of, out_mat3, pose_tuple, RawPose};
use numpy::{PyArray2, PyReadonlyArrayDyn};
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tagsight::track::{Record, Session, SessionParams};

/// The track part of a record: (family, id, corners (4,2), raw corners (4,2), H (3,3), state, tracked,
/// on_track, alignment score | None).
type RawTrackPart<'py> = (
    String,
    u32,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    &'static str,
    bool,
    bool,
    Option<f64>,
);
/// (track part, detection | None, (pose, alternative | None, llr | None) | None)
type RawRecord<'py> =
    (RawTrackPart<'py>, Option<RawDetection<'py>>, Option<(RawPose<'py>, Option<RawPose<'py>>, Option<f64>)>);

fn quad_out<'py>(py: Python<'py>, q: &[[f64; 2]; 4]) -> Bound<'py, PyArray2<f64>> {
    PyArray2::from_vec2(py, &q.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("4x2")
}

/// One video's per-frame state (low-level; see tagsight.ARPipeline and tagsight.VideoDetector).
#[pyclass(module = "tagsight._core", name = "Session")]
pub struct PySession {
    inner: Session,
}

#[pymethods]
impl PySession {
    /// `Session(detector, params=None, K=None, dist=None, tag_size=1.0)`: `params` a dict of named
    /// parameters (see `param_docs()`); without K no poses are computed until `set_camera`.
    #[new]
    #[pyo3(signature = (detector, params=None, k=None, dist=None, tag_size=1.0))]
    fn new(
        detector: &Bound<'_, PyDetector>,
        params: Option<&Bound<'_, PyDict>>,
        k: Option<PyReadonlyArrayDyn<'_, f64>>,
        dist: Option<Vec<f64>>,
        tag_size: f64,
    ) -> PyResult<Self> {
        let p: SessionParams = params_from_dict(params)?;
        let cam = k.as_ref().map(|k| camera_of(k, dist)).transpose()?;
        let det = detector.get().inner.clone();
        guard(|| Session::new(det, cam, tag_size, p).map(|inner| Self { inner }).map_err(to_py))
    }

    /// [(name, default, doc)] of every parameter, from the Rust definitions.
    #[staticmethod]
    fn param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
        params_docs::<SessionParams>(py)
    }

    /// Every parameter's value, as a dict {name: value}.
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        params_to_dict(py, self.inner.params())
    }

    /// Sets the camera (K (3,3) or None, dist) and the tag size of the poses; tracks are kept.
    #[pyo3(signature = (k, dist=None, tag_size=1.0))]
    fn set_camera(
        &mut self,
        k: Option<PyReadonlyArrayDyn<'_, f64>>,
        dist: Option<Vec<f64>>,
        tag_size: f64,
    ) -> PyResult<()> {
        let cam = k.as_ref().map(|k| camera_of(k, dist)).transpose()?;
        guard(|| self.inner.set_camera(cam, tag_size).map_err(to_py))
    }

    /// K of the poses, or None.
    fn camera<'py>(&self, py: Python<'py>) -> Option<Bound<'py, PyArray2<f64>>> {
        self.inner.camera().map(|c| out_mat3(py, &c.k))
    }

    /// Forgets every track.
    fn reset(&mut self) {
        self.inner.reset()
    }

    /// Processes the frame taken at time `t` (seconds), with the GIL released; returns the records.
    fn step<'py>(&mut self, py: Python<'py>, image: &Bound<'py, PyAny>, t: f64) -> PyResult<Vec<RawRecord<'py>>> {
        let arg = image_arg(image)?;
        let view = arg.view();
        let inner = &mut self.inner;
        let recs: Vec<Record> = detached(py, move || inner.step(&view, t))?;
        let k = self.inner.camera().map(|c| c.k);
        Ok(recs
            .into_iter()
            .map(|r| {
                let pose = match (r.pose.as_ref(), k.as_ref()) {
                    (Some(cp), Some(k)) => Some((
                        pose_tuple(py, &cp.pose, k),
                        cp.alternative.as_ref().map(|a| pose_tuple(py, a, k)),
                        cp.llr,
                    )),
                    _ => None,
                };
                let track = (
                    r.family.to_string(),
                    r.id,
                    quad_out(py, &r.corners),
                    quad_out(py, &r.raw),
                    out_mat3(py, &(r.homography / r.homography[(2, 2)])),
                    r.state.as_str(),
                    r.tracked,
                    r.on_track,
                    r.score,
                );
                (track, r.detection.map(|d| raw(py, d)), pose)
            })
            .collect())
    }

    /// Predicted corners of the live tracks at time `t`: [(family, id, corners (4,2))].
    fn predictions<'py>(&self, py: Python<'py>, t: f64) -> Vec<(String, u32, Bound<'py, PyArray2<f64>>)> {
        self.inner.predictions(t).into_iter().map(|(f, i, q)| (f.to_string(), i, quad_out(py, &q))).collect()
    }

    /// The session's counters (times in seconds), as a dict.
    fn stats<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        let s = &self.inner.stats;
        let d = PyDict::new(py);
        for (name, v) in [
            ("frames", s.frames),
            ("detected", s.detected),
            ("bridged", s.bridged),
            ("crop_hits", s.crop_hits),
            ("full_searches", s.full_searches),
            ("recovered", s.recovered),
            ("id_from_track", s.id_from_track),
            ("pose_from_previous", s.pose_from_previous),
            ("no_pose", s.no_pose),
        ] {
            d.set_item(name, v)?;
        }
        for (name, v) in [("t_detect", s.t_detect), ("t_align", s.t_align), ("t_pose", s.t_pose)] {
            d.set_item(name, v)?;
        }
        Ok(d)
    }
}
