//! Bindings of the detector: `Detector(...)` with `detect(image) -> list[(id, corners, H, margin)]`.
//! The Python wrapper (python/tagsight/detect.py) turns the tuples into `Detection` objects.

use crate::convert::{detached, image_arg, ImageArg};
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::prelude::*;
use tagsight::detect::{Detector, DetectorParams};

type RawDetection<'py> = (u32, Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>, f64, bool);

#[pyclass(name = "Detector", module = "tagsight._core", frozen)]
pub struct PyDetector {
    inner: Detector,
}

#[pymethods]
impl PyDetector {
    #[new]
    #[pyo3(signature = (decimate=2, min_tag_size=12.0, refine_edges=true, threads=0, tile_size=3, min_contrast=24, refine_radius=2.5, decode_min_margin=0.12, decode_min_contrast=20.0))]
    #[allow(clippy::too_many_arguments)]
    fn new(
        decimate: usize,
        min_tag_size: f64,
        refine_edges: bool,
        threads: usize,
        tile_size: usize,
        min_contrast: u8,
        refine_radius: f64,
        decode_min_margin: f64,
        decode_min_contrast: f64,
    ) -> PyResult<Self> {
        crate::convert::guard(|| {
            let mut p = DetectorParams { decimate, min_tag_size, refine_edges, threads, ..Default::default() };
            p.threshold.tile_size = tile_size;
            p.threshold.min_contrast = min_contrast;
            p.refine.search_radius = refine_radius;
            p.decode.min_margin = decode_min_margin;
            p.decode.min_contrast = decode_min_contrast;
            Detector::new(p).map(|inner| Self { inner }).map_err(crate::convert::to_py)
        })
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
        Ok(dets
            .into_iter()
            .map(|d| {
                let corners =
                    PyArray2::from_vec2(py, &d.corners.iter().map(|c| c.to_vec()).collect::<Vec<_>>()).expect("4x2");
                let h: Vec<Vec<f64>> =
                    (0..3).map(|r| (0..3).map(|c| d.homography[(r, c)] / d.homography[(2, 2)]).collect()).collect();
                let h = PyArray2::from_vec2(py, &h).expect("3x3");
                (d.id, corners, h, d.margin, d.id_from_prior)
            })
            .collect())
    }

    /// Intermediate results: (binary image of the search stage, [(coarse corners (4,2), outcome)]) where
    /// outcome is the detected id or the reason the candidate was rejected.
    fn debug<'py>(
        &self,
        py: Python<'py>,
        image: &Bound<'py, PyAny>,
    ) -> PyResult<(Bound<'py, PyArray2<u8>>, Vec<(Bound<'py, PyArray2<f64>>, Py<PyAny>)>)> {
        let arg = image_arg(image)?;
        let view = arg.view();
        let (bin, cands) = detached(py, || Ok(self.inner.debug(&view)))?;
        let bin_arr = PyArray1::from_vec(py, bin.data).reshape([bin.height, bin.width])?;
        let mut out = Vec::new();
        for (c, r) in cands {
            let corners = PyArray2::from_vec2(py, &c.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("4x2");
            let outcome = match r {
                Ok(d) => d.id.into_pyobject(py)?.into_any().unbind(),
                Err(why) => why.into_pyobject(py)?.into_any().unbind(),
            };
            out.push((corners, outcome));
        }
        Ok((bin_arr, out))
    }

    /// The effective parameters, as a dict-friendly list of (name, value).
    fn params(&self, py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>)>> {
        let p = &self.inner.params;
        Ok(vec![
            ("decimate".into(), p.decimate.into_pyobject(py)?.into_any().unbind()),
            ("min_tag_size".into(), p.min_tag_size.into_pyobject(py)?.into_any().unbind()),
            ("refine_edges".into(), pyo3::types::PyBool::new(py, p.refine_edges).to_owned().into_any().unbind()),
            ("threads".into(), p.threads.into_pyobject(py)?.into_any().unbind()),
            ("tile_size".into(), p.threshold.tile_size.into_pyobject(py)?.into_any().unbind()),
            ("min_contrast".into(), p.threshold.min_contrast.into_pyobject(py)?.into_any().unbind()),
            ("refine_radius".into(), p.refine.search_radius.into_pyobject(py)?.into_any().unbind()),
            ("decode_min_margin".into(), p.decode.min_margin.into_pyobject(py)?.into_any().unbind()),
            ("decode_min_contrast".into(), p.decode.min_contrast.into_pyobject(py)?.into_any().unbind()),
        ])
    }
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
    Ok(flat.reshape([g.height, g.width])?)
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
#[pyo3(signature = (image, corners, radius=2.5))]
fn refine_corners<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    corners: &Bound<'py, PyAny>,
    radius: f64,
) -> PyResult<Option<Bound<'py, PyArray2<f64>>>> {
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
    let r = detached(py, || {
        Ok(tagsight::decode::square_to_quad(&q).and_then(|h| {
            tagsight::decode::read_cells(
                &view,
                &h,
                bloom.unwrap_or_else(|| tagsight::decode::estimate_bloom(&view, &h)),
            )
        }))
    })?;
    Ok(r.map(|c| PyArray2::from_vec2(py, &c.iter().map(|p| p.to_vec()).collect::<Vec<_>>()).expect("8x8")))
}

/// Debug/introspection: the decoder's bloom estimate [du, dv] for the quad (gray image).
#[pyfunction]
fn estimate_bloom(py: Python<'_>, image: &Bound<'_, PyAny>, corners: &Bound<'_, PyAny>) -> PyResult<Option<[f64; 2]>> {
    let (q, arg) = gray_and_quad(image, corners, "estimate_bloom")?;
    let view = arg.view();
    detached(py, || Ok(tagsight::decode::square_to_quad(&q).map(|h| tagsight::decode::estimate_bloom(&view, &h))))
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
