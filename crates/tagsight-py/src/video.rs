//! Colour conversion for video I/O (`tagsight::color`): YUV 4:2:0 planes from the decoder to BGR, and
//! BGR to contiguous I420 for the encoder.

use numpy::{PyArray1, PyArrayDyn, PyArrayMethods};
use pyo3::exceptions::PyValueError;
use pyo3::prelude::*;
use tagsight::color::{self, YuvFormat, YuvMatrix};

use crate::convert::{detached, image_arg};

fn format(matrix: &str, full_range: bool) -> PyResult<YuvFormat> {
    let matrix = match matrix {
        "bt601" => YuvMatrix::Bt601,
        "bt709" => YuvMatrix::Bt709,
        m => return Err(PyValueError::new_err(format!("matrix must be 'bt601' or 'bt709', got {m:?}"))),
    };
    Ok(YuvFormat { matrix, full_range })
}

/// The three planes of a YUV 4:2:0 frame (2-D uint8 arrays, any row stride; U and V of
/// ceil(w/2) x ceil(h/2)) to a new (h, w, 3) BGR array.
#[pyfunction]
#[pyo3(signature = (y, u, v, matrix, full_range))]
fn yuv420_to_bgr<'py>(
    py: Python<'py>,
    y: &Bound<'py, PyAny>,
    u: &Bound<'py, PyAny>,
    v: &Bound<'py, PyAny>,
    matrix: &str,
    full_range: bool,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let f = format(matrix, full_range)?;
    let (ya, ua, va) = (image_arg(y)?, image_arg(u)?, image_arg(v)?);
    let (yv, uv, vv) = (ya.view(), ua.view(), va.view());
    let (w, h) = (yv.width, yv.height);
    let out = detached(py, move || {
        let mut out = vec![0u8; w * h * 3];
        color::yuv420_to_bgr(&yv, &uv, &vv, f, &mut out).map(|_| out)
    })?;
    PyArray1::from_vec(py, out).reshape(vec![h, w, 3])
}

/// A BGR(A) image (h, w, 3 or 4) to a new 1-D array holding contiguous I420 (Y, then U, then V; chroma
/// planes ceil(w/2) x ceil(h/2)).
#[pyfunction]
#[pyo3(signature = (bgr, matrix, full_range))]
fn bgr_to_yuv420<'py>(
    py: Python<'py>,
    bgr: &Bound<'py, PyAny>,
    matrix: &str,
    full_range: bool,
) -> PyResult<Bound<'py, PyArray1<u8>>> {
    let f = format(matrix, full_range)?;
    let arg = image_arg(bgr)?;
    let view = arg.view();
    let out = detached(py, move || {
        let mut out = vec![0u8; color::i420_len(view.width, view.height)];
        color::bgr_to_yuv420(&view, f, &mut out).map(|_| out)
    })?;
    Ok(PyArray1::from_vec(py, out))
}

/// Limited-range luma (a 2-D uint8 array, any row stride) to a new full-range gray array.
#[pyfunction]
fn luma_to_gray<'py>(py: Python<'py>, y: &Bound<'py, PyAny>) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let arg = image_arg(y)?;
    let view = arg.view();
    let (w, h) = (view.width, view.height);
    let out = detached(py, move || {
        let mut out = vec![0u8; w * h];
        color::luma_to_gray(&view, &mut out).map(|_| out)
    })?;
    PyArray1::from_vec(py, out).reshape(vec![h, w])
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(yuv420_to_bgr, m)?)?;
    m.add_function(wrap_pyfunction!(bgr_to_yuv420, m)?)?;
    m.add_function(wrap_pyfunction!(luma_to_gray, m)?)?;
    Ok(())
}
