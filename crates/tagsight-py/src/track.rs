//! Bindings of the tracking core (`tagsight::track`): the One-Euro filter, the bridging aligner and the
//! per-tag tracker. The Python wrappers with the documented API are in python/tagsight/track.py.

use crate::convert::{detached, guard, image_arg, params_docs, params_from_dict, params_to_dict, to_py};
use nalgebra::Matrix3;
use numpy::PyReadonlyArrayDyn;
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use pyo3::types::PyDict;
use tagsight::track::{self as core, AlignParams, OneEuroParams, Quad, TrackParams};

type QuadV = [[f64; 2]; 4];

fn quad_arg(v: Vec<Vec<f64>>, what: &str) -> PyResult<Quad> {
    if v.len() != 4 || v.iter().any(|p| p.len() != 2) {
        return Err(PyValueError::new_err(format!("{what} must be 4 points (x, y), shape (4, 2)")));
    }
    let q = [[v[0][0], v[0][1]], [v[1][0], v[1][1]], [v[2][0], v[2][1]], [v[3][0], v[3][1]]];
    if q.iter().flatten().any(|x| !x.is_finite()) {
        return Err(PyValueError::new_err(format!("{what} must be finite")));
    }
    Ok(q)
}

fn mat3_arg(v: &[Vec<f64>]) -> PyResult<Matrix3<f64>> {
    if v.len() != 3 || v.iter().any(|r| r.len() != 3) {
        return Err(PyValueError::new_err("a rotation must be a 3x3 matrix"));
    }
    Ok(Matrix3::new(v[0][0], v[0][1], v[0][2], v[1][0], v[1][1], v[1][2], v[2][0], v[2][1], v[2][2]))
}

fn mat3_out(m: &Matrix3<f64>) -> [[f64; 3]; 3] {
    [[m[(0, 0)], m[(0, 1)], m[(0, 2)]], [m[(1, 0)], m[(1, 1)], m[(1, 2)]], [m[(2, 0)], m[(2, 1)], m[(2, 2)]]]
}

/// One-Euro filter over `dim` values grouped in points of `group` (low-level; see tagsight.OneEuroFilter).
#[pyclass(module = "tagsight._core", name = "OneEuro")]
pub struct PyOneEuro {
    inner: core::OneEuro,
}

#[pymethods]
impl PyOneEuro {
    /// `OneEuro(params, dim, group=1, link=False)`: `params` a dict of named parameters (None: the defaults).
    #[new]
    #[pyo3(signature = (params, dim, group=1, link=false))]
    fn new(params: Option<&Bound<'_, PyDict>>, dim: usize, group: usize, link: bool) -> PyResult<Self> {
        guard(|| {
            let p: OneEuroParams = params_from_dict(params)?;
            let inner = core::OneEuro::new(p, dim, group, link).map_err(to_py)?;
            Ok(Self { inner })
        })
    }

    /// [(name, default, doc)] of every parameter, from the Rust definitions.
    #[staticmethod]
    fn param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
        params_docs::<OneEuroParams>(py)
    }

    /// Every parameter's value, as a dict {name: value}.
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        params_to_dict(py, &self.inner.params)
    }

    fn filter(&mut self, t: f64, x: Vec<f64>) -> PyResult<Vec<f64>> {
        guard(|| self.inner.filter(t, &x).map_err(to_py))
    }

    fn reset(&mut self) {
        self.inner.reset()
    }

    #[getter]
    fn dim(&self) -> usize {
        self.inner.dim()
    }

    #[getter]
    fn last_time(&self) -> Option<f64> {
        self.inner.last_time()
    }
}

/// align(prev, prev_corners, next, init_corners, params=None)
/// -> (corners, homography, score, coverage, iterations, converged). Images: uint8 gray or BGR.
/// An alignment as Python gets it: (corners, H, score, coverage, iterations, converged).
type RawAlignment = (QuadV, [[f64; 3]; 3], f64, f64, usize, bool);

#[pyfunction]
#[pyo3(signature = (prev, prev_corners, next, init_corners, params=None))]
fn align(
    py: Python<'_>,
    prev: &Bound<'_, PyAny>,
    prev_corners: Vec<Vec<f64>>,
    next: &Bound<'_, PyAny>,
    init_corners: Vec<Vec<f64>>,
    params: Option<&Bound<'_, PyDict>>,
) -> PyResult<RawAlignment> {
    let params: AlignParams = params_from_dict(params)?;
    let pc = quad_arg(prev_corners, "prev_corners")?;
    let ic = quad_arg(init_corners, "init_corners")?;
    let a = image_arg(prev)?;
    let b = image_arg(next)?;
    let (va, vb) = (a.view(), b.view());
    let r = detached(py, move || core::align(&va, &pc, &vb, &ic, &params))?;
    Ok((r.corners, mat3_out(&r.homography), r.score, r.coverage, r.iterations, r.converged))
}

/// [(name, default, doc)] of the aligner's parameters.
#[pyfunction]
fn align_param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
    params_docs::<AlignParams>(py)
}

/// choose_pose(previous, rotations, errors, params=None) -> index; `params`: the tracker's (only
/// `ambiguity_ratio` and `ambiguity_px` matter here).
#[pyfunction]
#[pyo3(signature = (previous, rotations, errors, params=None))]
fn choose_pose(
    previous: Option<Vec<Vec<f64>>>,
    rotations: Vec<Vec<Vec<f64>>>,
    errors: Vec<f64>,
    params: Option<&Bound<'_, PyDict>>,
) -> PyResult<usize> {
    guard(|| {
        if rotations.len() != errors.len() {
            return Err(PyValueError::new_err("rotations and errors differ in length"));
        }
        let prev = previous.as_deref().map(mat3_arg).transpose()?;
        let cands = rotations.iter().zip(&errors).map(|(r, e)| Ok((mat3_arg(r)?, *e))).collect::<PyResult<Vec<_>>>()?;
        let params: TrackParams = params_from_dict(params)?;
        params.validate().map_err(to_py)?;
        core::choose_pose(prev.as_ref(), &cands, &params).map_err(to_py)
    })
}

/// Per-tag-ID tracks (low-level; see tagsight.Tracker).
#[pyclass(module = "tagsight._core", name = "Tracker")]
pub struct PyTracker {
    inner: core::Tracker,
}

impl PyTracker {
    fn get(&self, id: u32) -> PyResult<&core::TagTrack> {
        self.inner.track(id).ok_or_else(|| PyValueError::new_err(format!("no track for tag {id}")))
    }
}

#[pymethods]
impl PyTracker {
    /// `Tracker(params=None)`: a dict of named parameters (see `param_docs()`); the others keep the
    /// Rust defaults.
    #[new]
    #[pyo3(signature = (params=None))]
    fn new(params: Option<&Bound<'_, PyDict>>) -> PyResult<Self> {
        let p: TrackParams = params_from_dict(params)?;
        Ok(Self { inner: core::Tracker::new(p).map_err(to_py)? })
    }

    /// [(name, default, doc)] of every parameter, from the Rust definitions.
    #[staticmethod]
    fn param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
        params_docs::<TrackParams>(py)
    }

    /// Every parameter's value, as a dict {name: value}.
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyDict>> {
        params_to_dict(py, &self.inner.params)
    }

    fn detected(&mut self, id: u32, t: f64, corners: Vec<Vec<f64>>) -> PyResult<QuadV> {
        let q = quad_arg(corners, "corners")?;
        guard(|| self.inner.detected(id, t, &q).map_err(to_py))
    }

    fn bridged(&mut self, id: u32, t: f64, corners: Vec<Vec<f64>>) -> PyResult<Option<QuadV>> {
        let q = quad_arg(corners, "corners")?;
        guard(|| self.inner.bridged(id, t, &q).map_err(to_py))
    }

    fn missed(&mut self, id: u32) {
        self.inner.missed(id)
    }

    fn prune(&mut self) {
        self.inner.prune()
    }

    fn reset(&mut self) {
        self.inner.reset()
    }

    /// IDs of the live tracks.
    fn ids(&self) -> Vec<u32> {
        self.inner.ids()
    }

    fn has(&self, id: u32) -> bool {
        self.inner.track(id).is_some()
    }

    fn state(&self, id: u32) -> PyResult<&'static str> {
        Ok(self.get(id)?.state.as_str())
    }

    fn predict(&self, id: u32, t: f64) -> PyResult<QuadV> {
        Ok(self.get(id)?.predict(t))
    }

    fn raw(&self, id: u32) -> PyResult<QuadV> {
        Ok(self.get(id)?.raw)
    }

    fn corners(&self, id: u32) -> PyResult<QuadV> {
        Ok(self.get(id)?.corners)
    }

    fn time(&self, id: u32) -> PyResult<f64> {
        Ok(self.get(id)?.time)
    }

    fn bridged_count(&self, id: u32) -> PyResult<usize> {
        Ok(self.get(id)?.bridged)
    }

    fn rotation(&self, id: u32) -> PyResult<Option<[[f64; 3]; 3]>> {
        Ok(self.get(id)?.rotation.as_ref().map(mat3_out))
    }

    /// choose_pose(id, rotations, errors) -> index; remembers the chosen rotation.
    fn choose_pose(&mut self, id: u32, rotations: Vec<Vec<Vec<f64>>>, errors: Vec<f64>) -> PyResult<usize> {
        guard(|| {
            if rotations.len() != errors.len() {
                return Err(PyValueError::new_err("rotations and errors differ in length"));
            }
            let cands =
                rotations.iter().zip(&errors).map(|(r, e)| Ok((mat3_arg(r)?, *e))).collect::<PyResult<Vec<_>>>()?;
            let params = self.inner.params;
            let tr = self.inner.track_mut(id).ok_or_else(|| PyValueError::new_err(format!("no track for tag {id}")))?;
            tr.choose_pose(&cands, &params).map_err(to_py)
        })
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyOneEuro>()?;
    m.add_class::<PyTracker>()?;
    m.add_function(wrap_pyfunction!(align, m)?)?;
    m.add_function(wrap_pyfunction!(align_param_docs, m)?)?;
    m.add_function(wrap_pyfunction!(smooth_track, m)?)?;
    m.add_function(wrap_pyfunction!(smoother_param_docs, m)?)?;
    m.add_class::<crate::session::PySession>()?;
    m.add_function(wrap_pyfunction!(choose_pose, m)?)?;
    Ok(())
}

/// smooth_track(times, candidates, corner_sigma, K, dist, side, params=None) -> [(R, t)]: the offline
/// smoother (`tagsight::track::smooth_track`). `candidates[i]`: [(R (3x3 list), t (3 list),
/// log-likelihood)]; K, dist: the camera; side: the tag's side (the pose's units).
#[pyfunction]
#[pyo3(signature = (times, candidates, corner_sigma, k, dist, side, params=None))]
#[allow(clippy::type_complexity, clippy::too_many_arguments)]
fn smooth_track(
    py: Python<'_>,
    times: Vec<f64>,
    candidates: Vec<Vec<(Vec<Vec<f64>>, Vec<f64>, f64)>>,
    corner_sigma: Vec<Option<f64>>,
    k: PyReadonlyArrayDyn<'_, f64>,
    dist: Option<Vec<f64>>,
    side: f64,
    params: Option<&Bound<'_, PyDict>>,
) -> PyResult<Vec<([[f64; 3]; 3], [f64; 3])>> {
    let p: core::SmootherParams = params_from_dict(params)?;
    let cam = crate::geometry::camera_of(&k, dist)?;
    if !(side.is_finite() && side > 0.0) {
        return Err(PyValueError::new_err(format!("side must be a positive number, got {side}")));
    }
    if candidates.len() != times.len() || corner_sigma.len() != times.len() {
        return Err(PyValueError::new_err("times, candidates and corner_sigma must have one entry per frame"));
    }
    let mut samples = Vec::with_capacity(times.len());
    for (i, t) in times.iter().enumerate() {
        let mut c = Vec::new();
        for (r, tv, ll) in &candidates[i] {
            if tv.len() != 3 || !ll.is_finite() {
                return Err(PyValueError::new_err("a candidate is (R 3x3, t (3,), finite log-likelihood)"));
            }
            let pose = tagsight::pose::Pose {
                r: mat3_arg(r)?,
                t: nalgebra::Vector3::new(tv[0], tv[1], tv[2]),
                reprojection_error: None,
            };
            c.push((pose, *ll));
        }
        samples.push(core::TrackSample { t: *t, candidates: c, corner_sigma: corner_sigma[i] });
    }
    let out = detached(py, move || core::smooth_track(&samples, &cam, side, &p))?;
    Ok(out.iter().map(|p| (mat3_out(&p.r), [p.t[0], p.t[1], p.t[2]])).collect())
}

/// [(name, default, doc)] of the smoother's parameters.
#[pyfunction]
fn smoother_param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
    params_docs::<core::SmootherParams>(py)
}
