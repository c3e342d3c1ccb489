//! Shared glue: error mapping, the panic guard, numpy <-> core conversions.

use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyRuntimeError, PyValueError};
use pyo3::prelude::*;
use std::panic::{catch_unwind, AssertUnwindSafe};
use tagsight::{Error, ImageBuf, ImageView};

pyo3::create_exception!(
    tagsight,
    DegenerateError,
    PyValueError,
    "Geometrically degenerate input: too few points, collinear or coincident points, non-finite values."
);

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add("DegenerateError", m.py().get_type::<DegenerateError>())?;
    Ok(())
}

/// Maps a core error to the Python exception the API documents.
pub fn to_py(e: Error) -> PyErr {
    match e {
        Error::Degenerate(m) => DegenerateError::new_err(m),
        Error::Invalid(m) => PyValueError::new_err(m),
    }
}

/// Runs `f`, turning a panic into a RuntimeError instead of letting it unwind into Python.
pub fn guard<T>(f: impl FnOnce() -> PyResult<T>) -> PyResult<T> {
    match catch_unwind(AssertUnwindSafe(f)) {
        Ok(r) => r,
        Err(p) => {
            let msg = p
                .downcast_ref::<&str>()
                .map(|s| s.to_string())
                .or_else(|| p.downcast_ref::<String>().cloned())
                .unwrap_or_else(|| "unknown panic".into());
            Err(PyRuntimeError::new_err(format!("tagsight internal error (please report): {msg}")))
        }
    }
}

/// Runs `f` with the GIL released and panics caught.
pub fn detached<T: Send>(py: Python<'_>, f: impl FnOnce() -> Result<T, Error> + Send) -> PyResult<T> {
    guard(|| {
        py.detach(|| catch_unwind(AssertUnwindSafe(f)))
            .map_err(|_| PyRuntimeError::new_err("tagsight internal error (please report): panic in native code"))?
            .map_err(to_py)
    })
}

/// An 8-bit image borrowed from numpy when its pixels are contiguous within rows (any row stride,
/// e.g. a crop), copied otherwise.
pub enum ImageArg<'py> {
    Borrowed(PyReadonlyArrayDyn<'py, u8>, usize, usize, usize, usize),
    Owned(ImageBuf),
}

impl<'py> ImageArg<'py> {
    pub fn view(&self) -> ImageView<'_> {
        match self {
            ImageArg::Borrowed(a, w, h, stride, c) => {
                let need = if *h == 0 { 0 } else { (h - 1) * stride + w * c };
                // SAFETY: the array is kept alive and read-only-borrowed by `a`; `need` bytes from its
                // data pointer are inside its buffer (checked in `image_arg`).
                let data = unsafe { std::slice::from_raw_parts(a.as_array().as_ptr(), need) };
                ImageView { data, width: *w, height: *h, stride: *stride, channels: *c }
            }
            ImageArg::Owned(b) => b.view(),
        }
    }
}

/// (height, width, channels, pixels contiguous within rows) of a 2-D (H, W) or 3-D (H, W, C) array.
pub fn layout(shape: &[usize], strides: &[isize]) -> PyResult<(usize, usize, usize, bool)> {
    let (h, w, c) = match shape.len() {
        2 => (shape[0], shape[1], 1),
        3 => (shape[0], shape[1], shape[2]),
        n => return Err(PyValueError::new_err(format!("image must have 2 or 3 dimensions, got {n}"))),
    };
    let pix_ok = if shape.len() == 2 {
        strides[1] == 1 || w <= 1
    } else {
        (strides[2] == 1 || c == 1) && (strides[1] == c as isize || w <= 1)
    };
    Ok((h, w, c, pix_ok))
}

/// Accepts a 2-D (H, W) or 3-D (H, W, C) uint8 array, C in 1..=4.
pub fn image_arg<'py>(arr: &Bound<'py, PyAny>) -> PyResult<ImageArg<'py>> {
    let a: &Bound<'py, PyArrayDyn<u8>> = arr.cast().map_err(|_| {
        pyo3::exceptions::PyTypeError::new_err("image must be a numpy uint8 array of shape (H, W) or (H, W, C)")
    })?;
    let ro = a.readonly();
    let shape = ro.shape().to_vec();
    let strides = ro.strides().to_vec();
    let (h, w, c, pix_ok) = layout(&shape, &strides)?;
    if !(1..=4).contains(&c) {
        return Err(PyValueError::new_err(format!("image must have 1 to 4 channels, got {c}")));
    }
    if pix_ok && strides[0] >= (w * c) as isize && h > 0 && w > 0 {
        let stride = strides[0] as usize;
        return Ok(ImageArg::Borrowed(ro, w, h, stride, c));
    }
    // General strides (negative, transposed, ...): copy into a contiguous buffer.
    let view = ro.as_array();
    let mut buf = ImageBuf::new(w, h, c);
    for (i, v) in view.iter().enumerate() {
        buf.data[i] = *v;
    }
    Ok(ImageArg::Owned(buf))
}
