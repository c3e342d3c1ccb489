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
        Error::Memory(m) => pyo3::exceptions::PyMemoryError::new_err(m),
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
    /// The numpy array's own pixels (width, height, row stride, channels), kept from being resized or
    /// freed while borrowed by the [`ResizeGuard`].
    Borrowed(PyReadonlyArrayDyn<'py, u8>, usize, usize, usize, usize, #[allow(dead_code)] ResizeGuard<'py>),
    /// A contiguous copy.
    Owned(ImageBuf),
}

/// Keeps the buffers of a borrowed numpy array from being resized (and so freed) by another Python
/// thread while the GIL is released: numpy refuses `ndarray.resize` — even with `refcheck=False` — on
/// an array that has weak references, so the guard holds one on the array and on every array up its
/// `base` chain (a view's memory belongs to its base). A buffer owned by another object (bytes, a
/// bytearray, an mmap) is protected by the buffer export numpy holds on it.
pub struct ResizeGuard<'py>(#[allow(dead_code)] Vec<Bound<'py, pyo3::types::PyWeakrefReference>>);

/// The [`ResizeGuard`] of `arr`.
pub fn resize_guard<'py>(arr: &Bound<'py, PyAny>) -> PyResult<ResizeGuard<'py>> {
    let mut refs = Vec::new();
    let mut cur = arr.clone();
    for _ in 0..64 {
        if cur.cast::<numpy::PyUntypedArray>().is_err() {
            break;
        }
        refs.push(pyo3::types::PyWeakrefReference::new(&cur)?);
        let base = cur.getattr("base")?;
        if base.is_none() {
            break;
        }
        cur = base;
    }
    Ok(ResizeGuard(refs))
}

impl<'py> ImageArg<'py> {
    pub fn view(&self) -> ImageView<'_> {
        match self {
            ImageArg::Borrowed(a, w, h, stride, c, _) => {
                let need = if *h == 0 { 0 } else { (h - 1) * stride + w * c };
                // SAFETY: the array is kept alive and read-only-borrowed by `a`, and its buffer cannot be
                // resized away by another thread while the GIL is released (the `ResizeGuard`); `need`
                // bytes from its data pointer are inside its buffer (checked in `image_arg`).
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
        let guard = resize_guard(arr)?;
        return Ok(ImageArg::Borrowed(ro, w, h, stride, c, guard));
    }
    // General strides (negative, transposed, ...): copy into a contiguous buffer.
    let view = ro.as_array();
    let mut buf = ImageBuf::new(w, h, c);
    for (i, v) in view.iter().enumerate() {
        buf.data[i] = *v;
    }
    Ok(ImageArg::Owned(buf))
}

/// A named parameter's value from Python: bool, int (any size: out of range is the parameter's own
/// error, not an OverflowError) or float, numpy scalars included.
pub fn param_value(name: &str, obj: &Bound<'_, PyAny>) -> PyResult<tagsight::params::Value> {
    use pyo3::types::{PyBool, PyFloat, PyInt};
    use tagsight::params::Value;
    // numpy's bool is not a Python bool (nor an int).
    if obj.is_instance_of::<PyBool>() || obj.get_type().name()?.to_cow()? == "bool" {
        return Ok(Value::Bool(obj.is_truthy()?));
    }
    if obj.is_instance_of::<PyInt>() || obj.hasattr("__index__")? && !obj.is_instance_of::<PyFloat>() {
        if let Ok(i) = obj.call_method0("__index__").and_then(|i| i.extract::<i64>()) {
            return Ok(Value::Int(i));
        }
        let text = obj.str().map(|s| s.to_string()).unwrap_or_default();
        return Err(PyValueError::new_err(format!("{name} = {text} is out of range")));
    }
    if let Ok(x) = obj.extract::<f64>() {
        return Ok(Value::Float(x));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(format!(
        "{name} must be a number or a bool, not {}",
        obj.get_type().name()?
    )))
}

/// A named parameter's value as a Python object.
pub fn param_object(py: Python<'_>, v: tagsight::params::Value) -> PyResult<Py<PyAny>> {
    use tagsight::params::Value;
    Ok(match v {
        Value::Bool(b) => pyo3::types::PyBool::new(py, b).to_owned().into_any().unbind(),
        Value::Int(i) => i.into_pyobject(py)?.into_any().unbind(),
        Value::Float(x) => x.into_pyobject(py)?.into_any().unbind(),
    })
}

/// A parameter struct from a Python dict of named parameters over the Rust defaults.
pub fn params_from_dict<T: tagsight::params::Named>(d: Option<&Bound<'_, pyo3::types::PyDict>>) -> PyResult<T> {
    let mut p = T::default();
    if let Some(d) = d {
        for (k, v) in d.iter() {
            let name: String = k.extract()?;
            let value = param_value(&name, &v)?;
            p.set(&name, value).map_err(to_py)?;
        }
    }
    Ok(p)
}

/// A parameter struct as a Python dict {name: value}, in declaration order.
pub fn params_to_dict<'py, T: tagsight::params::Named>(
    py: Python<'py>,
    p: &T,
) -> PyResult<Bound<'py, pyo3::types::PyDict>> {
    let d = pyo3::types::PyDict::new(py);
    for (name, v) in p.values() {
        d.set_item(name, param_object(py, v)?)?;
    }
    Ok(d)
}

/// The parameters of `T` with their documentation: [(name, default, doc)].
pub fn params_docs<T: tagsight::params::Named>(py: Python<'_>) -> PyResult<Vec<(String, Py<PyAny>, String)>> {
    let d = T::default();
    T::fields()
        .into_iter()
        .map(|f| {
            let v = d.get(&f.name).expect("listed field");
            Ok((f.name, param_object(py, v)?, f.doc.to_string()))
        })
        .collect()
}
