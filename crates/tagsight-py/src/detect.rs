//! Bindings of the detector: `Detector(params, families)` with
//! `detect(image) -> list[(id, corners, H, margin, id_from_track, family, hamming, decision_margin, llr_margin)]`.
//! The Python wrapper (python/tagsight/detect.py) turns the tuples into `Detection` objects.

use crate::convert::{detached, image_arg, ImageArg};
use crate::family::FamilyRef;
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;
use std::sync::Arc;
use tagsight::detect::{Detector, DetectorParams};
use tagsight::family::Family;

type DebugOut<'py> = (Bound<'py, PyArray2<u8>>, Vec<(Bound<'py, PyArray2<f64>>, Py<PyAny>)>);
/// (id, corners, homography, margin, id_from_track, family, hamming, decision_margin, llr_margin,
/// corner_sigma, id_candidates mask, (occluded, occluded_corners))
pub(crate) type RawDetection<'py> = (
    u32,
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray2<f64>>,
    f64,
    bool,
    String,
    u32,
    f64,
    f64,
    Vec<f64>,
    u32,
    (bool, [bool; 4]),
);

#[pyclass(name = "Detector", module = "tagsight._core", frozen)]
pub struct PyDetector {
    pub(crate) inner: Arc<Detector>,
}

#[pymethods]
impl PyDetector {
    /// `Detector(params=None, families=None)`: `params` a dict of named parameters (see
    /// `Detector.param_docs()`); the others keep the Rust defaults. `families`: the marker families to
    /// read, names or `Family` objects (None or empty: the course tag).
    #[new]
    #[pyo3(signature = (params=None, families=None, ids=None))]
    fn new(
        params: Option<&Bound<'_, pyo3::types::PyDict>>,
        families: Option<Vec<Bound<'_, PyAny>>>,
        ids: Option<Vec<u32>>,
    ) -> PyResult<Self> {
        crate::convert::guard(|| {
            let p: DetectorParams = crate::convert::params_from_dict(params)?;
            let mut fams: Vec<Arc<Family>> = Vec::new();
            for f in families.unwrap_or_default() {
                fams.push(match crate::family::family_arg(&f)? {
                    FamilyRef::Builtin(b) => Arc::new(b.clone()),
                    FamilyRef::Custom(c) => c,
                });
            }
            Detector::with_families_and_ids(p, &fams, ids.as_deref())
                .map(|d| Self { inner: Arc::new(d) })
                .map_err(crate::convert::to_py)
        })
    }

    /// The canonical names of the families it reads.
    fn families(&self) -> Vec<String> {
        self.inner.family_names()
    }

    /// [(name, default, doc)] of every parameter, from the Rust definitions.
    #[staticmethod]
    fn param_docs(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
        crate::convert::params_docs::<DetectorParams>(py)
    }

    /// Detects tags; returns a list of (id, corners (4,2), homography (3,3), margin, id_from_prior). `expect`: an ID
    /// known to be in the image (see the Rust `Detector::detect_expecting`).
    #[pyo3(signature = (image, expect=None))]
    fn detect<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        expect: Option<u32>,
    ) -> PyResult<Vec<RawDetection<'py>>> {
        let arg = image_arg(image)?;
        let view = arg.view();
        let dets = detached(py, || Ok(self.inner.detect_expecting(&view, expect)))?;
        Ok(dets.into_iter().map(|d| raw(py, d)).collect())
    }

    /// Intermediate results: (binary image of the search stage, [(coarse corners (4,2), outcome)]) where
    /// outcome is the detected id or the reason the candidate was rejected.
    fn debug<'py>(&self, py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<DebugOut<'py>> {
        let arg = image_arg(image)?;
        let view = arg.view();
        let (bin, cands) = detached(py, || Ok(self.inner.debug(&view)))?;
        let bin_arr = PyArray1::from_vec(py, bin.data).reshape([bin.height, bin.width])?;
        let mut out = Vec::new();
        for (c, r) in cands {
            let corners = PyArray2::from_vec2(py, &c.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("4x2");
            let outcome = match r {
                Ok(d) => d.id.into_pyobject(py)?.into_any().unbind(),
                Err(why) => why.to_string().into_pyobject(py)?.into_any().unbind(),
            };
            out.push((corners, outcome));
        }
        Ok((bin_arr, out))
    }

    /// Every parameter's value, as a dict {name: value}.
    fn params<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
        crate::convert::params_to_dict(py, &self.inner.params)
    }

    /// Detects in the window around `quad` (the tag's predicted corners) grown by `grow` times its
    /// size; same tuples as `detect`, in the image's coordinates.
    #[pyo3(signature = (image, quad, grow, expect=None))]
    fn detect_near<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
        quad: &Bound<'py, PyAny>,
        grow: f64,
        expect: Option<u32>,
    ) -> PyResult<Vec<RawDetection<'py>>> {
        let q = quad_arg(quad)?;
        let arg = image_arg(image)?;
        let view = arg.view();
        let dets = detached(py, || Ok(self.inner.detect_near(&view, &q, grow, expect)))?;
        Ok(dets.into_iter().map(|d| raw(py, d)).collect())
    }
}

pub(crate) fn raw(py: Python<'_>, d: tagsight::detect::Detection) -> RawDetection<'_> {
    let corners = PyArray2::from_vec2(py, &d.corners.iter().map(|c| c.to_vec()).collect::<Vec<_>>()).expect("4x2");
    let h: Vec<Vec<f64>> =
        (0..3).map(|r| (0..3).map(|c| d.homography[(r, c)] / d.homography[(2, 2)]).collect()).collect();
    let h = PyArray2::from_vec2(py, &h).expect("3x3");
    (
        d.id,
        corners,
        h,
        d.margin,
        d.id_from_track,
        d.family.to_string(),
        d.hamming,
        d.decision_margin,
        d.llr_margin,
        d.corner_sigma.to_vec(),
        d.id_candidates,
        (d.occluded, d.occluded_corners),
    )
}

/// The upright 8x8 cell pattern of tag `id` (1 = white), for renderers and tests.
#[pyfunction]
fn tag_pattern<'py>(py: Python<'py>, id: u32) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let p = tagsight::tag::pattern(id)
        .ok_or_else(|| pyo3::exceptions::PyValueError::new_err(format!("tag id must be 0..15, not {id}")))?;
    let rows: Vec<Vec<u8>> = p.iter().map(|r| r.iter().map(|&b| b as u8).collect()).collect();
    Ok(PyArray2::from_vec2(py, &rows).expect("8x8"))
}

/// Gray conversion the detector uses (BT.601 weights on BGR), exposed for consistency checks.
#[pyfunction]
fn to_gray<'py>(py: Python<'py>, image: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArray2<u8>>> {
    let arg = image_arg(image)?;
    let view = arg.view();
    let g = detached(py, || Ok(view.to_gray()))?;
    let flat = PyArray1::from_vec(py, g.data);
    flat.reshape([g.height, g.width])
}

fn quad_arg(corners: &Bound<'_, PyAny>) -> PyResult<[[f64; 2]; 4]> {
    let v: Vec<Vec<f64>> = corners.extract()?;
    if v.len() != 4 || v.iter().any(|r| r.len() != 2 || r.iter().any(|x| !x.is_finite())) {
        return Err(pyo3::exceptions::PyValueError::new_err("corners must be 4x2 finite numbers"));
    }
    Ok([[v[0][0], v[0][1]], [v[1][0], v[1][1]], [v[2][0], v[2][1]], [v[3][0], v[3][1]]])
}

/// The (gray image, 4 corners) arguments of the introspection functions below; `what` names the
/// function in the error for a colour image.
fn gray_and_quad<'py>(
    image: &Bound<'py, PyAny>,
    corners: &Bound<'py, PyAny>,
    what: &str,
) -> PyResult<([[f64; 2]; 4], ImageArg<'py>)> {
    let q = quad_arg(corners)?;
    let arg = image_arg(image)?;
    if arg.view().channels != 1 {
        return Err(pyo3::exceptions::PyValueError::new_err(format!("{what} takes a gray image")));
    }
    Ok((q, arg))
}

/// Debug/introspection: the stage-5 refinement of 4 corners (clockwise on screen) on a gray image.
#[pyfunction]
#[pyo3(signature = (image, corners, radius=None))]
fn refine_corners<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    corners: &Bound<'py, PyAny>,
    radius: Option<f64>,
) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
    let radius = radius.unwrap_or(tagsight::refine::RefineParams::default().search_radius);
    let (q, arg) = gray_and_quad(image, corners, "refine_corners")?;
    let view = arg.view();
    let params = tagsight::refine::RefineParams { search_radius: radius, ..Default::default() };
    let r = detached(py, || Ok(tagsight::refine::refine(&view, &q, &params)))?;
    Ok(r.map(|c| PyArray2::from_vec2(py, &c.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("4x2")))
}

/// Debug/introspection: the mean value of each of the 8x8 cells of the quad (gray image), on the grid
/// stretched by `bloom` ([du, dv] tag units; estimated from the image when not given).
#[pyfunction]
#[pyo3(signature = (image, corners, bloom=None))]
fn read_cells<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    corners: &Bound<'py, PyAny>,
    bloom: Option<[f64; 2]>,
) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
    let (q, arg) = gray_and_quad(image, corners, "read_cells")?;
    let view = arg.view();
    let r = detached(py, || Ok(tagsight::debug::read_cells(&view, &q, bloom)))?;
    Ok(r.map(|c| PyArray2::from_vec2(py, &c.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("8x8")))
}

/// Debug/introspection: the decoder's bloom estimate [du, dv] for the quad (gray image).
#[pyfunction]
fn estimate_bloom(py: Python<'_>, image: &Bound<'_, PyAny>, corners: &Bound<'_, PyAny>) -> PyResult<Option<[f64; 2]>> {
    let (q, arg) = gray_and_quad(image, corners, "estimate_bloom")?;
    let view = arg.view();
    detached(py, || Ok(tagsight::debug::estimate_bloom(&view, &q)))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(estimate_bloom, m)?)?;
    m.add_function(wrap_pyfunction!(refine_corners, m)?)?;
    m.add_function(wrap_pyfunction!(read_cells, m)?)?;
    m.add_class::<PyDetector>()?;
    m.add_function(wrap_pyfunction!(tag_pattern, m)?)?;
    m.add_function(wrap_pyfunction!(to_gray, m)?)?;
    Ok(())
}
