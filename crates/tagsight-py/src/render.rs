//! Bindings of the render core: drawing in place on numpy uint8 images (H, W) or (H, W, C), C in
//! {1, 3, 4}, with pixel-contiguous rows (any row stride). The Python wrapper (python/tagsight/render.py)
//! validates and converts arguments, copies the frame unless asked to draw in place, and documents them.

use crate::convert::{detached, image_arg};
use nalgebra::{Matrix3, Matrix3x4};
use numpy::{PyArrayDyn, PyArrayMethods, PyReadonlyArray2, PyReadwriteArrayDyn, PyUntypedArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use tagsight::render::{self, AxesStyle, Canvas, CubeStyle, PatternStyle};

/// A BGR colour as Python passes it.
type Bgr = (u8, u8, u8);

/// A writable image borrowed from numpy for the duration of one call.
struct MutImage<'py> {
    _arr: PyReadwriteArrayDyn<'py, u8>,
    _guard: crate::convert::ResizeGuard<'py>,
    ptr: usize,
    len: usize,
    width: usize,
    height: usize,
    stride: usize,
    channels: usize,
}

impl MutImage<'_> {
    /// The canvas over the borrowed buffer. Safe while `self` (holding the numpy write borrow) lives.
    fn canvas(&self) -> tagsight::Result<Canvas<'static>> {
        // SAFETY: `ptr..ptr+len` lies inside the array's buffer (checked in `mut_image`); the exclusive
        // numpy borrow in `_arr` outlives every use of the canvas (it is dropped after the call), and the
        // `_guard` keeps other Python threads from resizing the buffer away while the GIL is released.
        let data = unsafe { std::slice::from_raw_parts_mut(self.ptr as *mut u8, self.len) };
        Canvas::new(data, self.width, self.height, self.stride, self.channels)
    }
}

fn mut_image<'py>(obj: &Bound<'py, PyAny>) -> PyResult<MutImage<'py>> {
    let a: &Bound<'py, PyArrayDyn<u8>> = obj
        .cast()
        .map_err(|_| PyTypeError::new_err("image must be a numpy uint8 array of shape (H, W) or (H, W, C)"))?;
    let mut rw = a.try_readwrite().map_err(|e| {
        PyValueError::new_err(format!("image must be a writable array not shared with another argument ({e})"))
    })?;
    let shape = rw.shape().to_vec();
    let strides = rw.strides().to_vec();
    let (h, w, c, pix_ok) = crate::convert::layout(&shape, &strides)?;
    if !matches!(c, 1 | 3 | 4) {
        return Err(PyValueError::new_err(format!("can draw on images with 1, 3 or 4 channels, got {c}")));
    }
    if h == 0 || w == 0 {
        // Nothing to draw on (numpy gives empty arrays arbitrary strides).
        return Ok(MutImage {
            _arr: rw,
            _guard: crate::convert::resize_guard(obj)?,
            ptr: std::ptr::NonNull::<u8>::dangling().as_ptr() as usize,
            len: 0,
            width: w,
            height: h,
            stride: w * c,
            channels: c,
        });
    }
    let stride = if h <= 1 { w * c } else { strides[0].max(0) as usize };
    if !pix_ok || (h > 1 && strides[0] < (w * c) as isize) {
        return Err(PyValueError::new_err("image rows must be contiguous (use numpy.ascontiguousarray)"));
    }
    let len = if h == 0 || w == 0 { 0 } else { (h - 1) * stride + w * c };
    let ptr = rw.as_array_mut().as_mut_ptr() as usize;
    Ok(MutImage {
        _arr: rw,
        _guard: crate::convert::resize_guard(obj)?,
        ptr,
        len,
        width: w,
        height: h,
        stride,
        channels: c,
    })
}

fn mat3(a: &PyReadonlyArray2<'_, f64>, what: &str) -> PyResult<Matrix3<f64>> {
    let v = a.as_array();
    if v.shape() != [3, 3] {
        return Err(PyValueError::new_err(format!("{what} must be 3x3, got {:?}", v.shape())));
    }
    Ok(Matrix3::from_fn(|r, c| v[[r, c]]))
}

fn mat34(a: &PyReadonlyArray2<'_, f64>) -> PyResult<Matrix3x4<f64>> {
    let v = a.as_array();
    if v.shape() != [3, 4] {
        return Err(PyValueError::new_err(format!("projection matrix must be 3x4, got {:?}", v.shape())));
    }
    Ok(Matrix3x4::from_fn(|r, c| v[[r, c]]))
}

fn points(a: &PyReadonlyArray2<'_, f64>) -> PyResult<Vec<[f64; 2]>> {
    let v = a.as_array();
    if v.ncols() != 2 {
        return Err(PyValueError::new_err(format!("points must have shape (N, 2), got {:?}", v.shape())));
    }
    Ok(v.rows().into_iter().map(|r| [r[0], r[1]]).collect())
}

/// Renders a cell pattern (2-D uint8, 0 = ink, 255 = white) through H on white paper, supersampled.
#[pyfunction]
#[pyo3(signature = (image, h, cells, margin, supersample, black, white, gain))]
#[allow(clippy::too_many_arguments)]
fn render_pattern(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    h: PyReadonlyArray2<'_, f64>,
    cells: PyReadonlyArray2<'_, u8>,
    margin: f64,
    supersample: usize,
    black: f64,
    white: f64,
    gain: (f64, f64, f64),
) -> PyResult<()> {
    let hm = mat3(&h, "homography")?;
    let cv = cells.as_array();
    let (rows, cols) = (cv.nrows(), cv.ncols());
    let flat: Vec<u8> = cv.iter().copied().collect();
    let img = mut_image(image)?;
    let style = PatternStyle { black, white, margin, supersample, gain: [gain.0, gain.1, gain.2] };
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::render_pattern(&mut cv, &hm, &flat, cols, rows, &style))
}

/// Warps a template (uint8 (h, w) or (h, w, 1|3|4)) onto the tag square's image under H.
#[pyfunction]
#[pyo3(signature = (image, h, template, alpha))]
fn overlay(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    h: PyReadonlyArray2<'_, f64>,
    template: &Bound<'_, PyAny>,
    alpha: f64,
) -> PyResult<()> {
    let hm = mat3(&h, "homography")?;
    let tpl = image_arg(template)?;
    let tv = tpl.view();
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::overlay(&mut cv, &hm, &tv, alpha))
}

/// Draws the cube standing on the tag from P = K[R|t].
#[pyfunction]
#[pyo3(signature = (image, p, side, face_color, edge_color, edge_width, faces, edges, face_alpha, ambient))]
#[allow(clippy::too_many_arguments)]
fn draw_cube(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    p: PyReadonlyArray2<'_, f64>,
    side: f64,
    face_color: (u8, u8, u8),
    edge_color: (u8, u8, u8),
    edge_width: f64,
    faces: bool,
    edges: bool,
    face_alpha: f64,
    ambient: f64,
) -> PyResult<()> {
    let pm = mat34(&p)?;
    let img = mut_image(image)?;
    let style = CubeStyle {
        face_color: [face_color.0, face_color.1, face_color.2],
        edge_color: [edge_color.0, edge_color.1, edge_color.2],
        edge_width,
        faces,
        edges,
        face_alpha,
        ambient,
    };
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::draw_cube(&mut cv, &pm, side, &style))
}

/// Draws the tag's x (red), y (green), z (blue) axes from P.
#[pyfunction]
#[pyo3(signature = (image, p, length, width, colors))]
fn draw_axes(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    p: PyReadonlyArray2<'_, f64>,
    length: f64,
    width: f64,
    colors: [Bgr; 3],
) -> PyResult<()> {
    let pm = mat34(&p)?;
    let img = mut_image(image)?;
    let c = |t: Bgr| [t.0, t.1, t.2];
    let style = AxesStyle { length, width, colors: [c(colors[0]), c(colors[1]), c(colors[2])] };
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::draw_axes(&mut cv, &pm, &style))
}

/// Draws an antialiased polyline through points (N, 2).
#[pyfunction]
#[pyo3(signature = (image, points, closed, color, width, alpha))]
fn draw_polyline(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    points: PyReadonlyArray2<'_, f64>,
    closed: bool,
    color: (u8, u8, u8),
    width: f64,
    alpha: f64,
) -> PyResult<()> {
    let pts = self::points(&points)?;
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::draw_polyline(&mut cv, &pts, closed, [color.0, color.1, color.2], width, alpha))
}

/// Fills a convex polygon (N, 2), antialiased.
#[pyfunction]
#[pyo3(signature = (image, points, color, alpha))]
fn fill_convex_polygon(
    py: Python<'_>,
    image: &Bound<'_, PyAny>,
    points: PyReadonlyArray2<'_, f64>,
    color: (u8, u8, u8),
    alpha: f64,
) -> PyResult<()> {
    let pts = self::points(&points)?;
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::fill_convex_polygon(&mut cv, &pts, [color.0, color.1, color.2], alpha))
}

/// Gaussian blur in place.
#[pyfunction]
fn gaussian_blur(py: Python<'_>, image: &Bound<'_, PyAny>, sigma: f64) -> PyResult<()> {
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::gaussian_blur(&mut cv, sigma))
}

/// Linear motion blur in place (length px, angle in degrees from +x toward +y).
#[pyfunction]
fn motion_blur(py: Python<'_>, image: &Bound<'_, PyAny>, length: f64, angle_deg: f64) -> PyResult<()> {
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::motion_blur(&mut cv, length, angle_deg))
}

/// Adds zero-mean noise of standard deviation sigma in place, reproducibly from seed.
#[pyfunction]
fn add_noise(py: Python<'_>, image: &Bound<'_, PyAny>, sigma: f64, seed: u64) -> PyResult<()> {
    let img = mut_image(image)?;
    let mut cv = img.canvas().map_err(crate::convert::to_py)?;
    detached(py, move || render::add_noise(&mut cv, sigma, seed))
}

/// Area-average resize (shrinking without aliasing) to (out_h, out_w); returns a new array.
#[pyfunction]
fn resize_area<'py>(
    py: Python<'py>,
    image: &Bound<'py, PyAny>,
    out_w: usize,
    out_h: usize,
) -> PyResult<Bound<'py, PyArrayDyn<u8>>> {
    let arg = image_arg(image)?;
    let view = arg.view();
    let nd = image.cast::<PyArrayDyn<u8>>().map(|a| a.ndim()).unwrap_or(2);
    let out = detached(py, || render::resize_area(&view, out_w, out_h))?;
    let c = out.channels;
    let flat = numpy::PyArray1::from_vec(py, out.data);
    if nd == 2 {
        Ok(flat.reshape(vec![out_h, out_w])?)
    } else {
        Ok(flat.reshape(vec![out_h, out_w, c])?)
    }
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_function(wrap_pyfunction!(render_pattern, m)?)?;
    m.add_function(wrap_pyfunction!(overlay, m)?)?;
    m.add_function(wrap_pyfunction!(draw_cube, m)?)?;
    m.add_function(wrap_pyfunction!(draw_axes, m)?)?;
    m.add_function(wrap_pyfunction!(draw_polyline, m)?)?;
    m.add_function(wrap_pyfunction!(fill_convex_polygon, m)?)?;
    m.add_function(wrap_pyfunction!(gaussian_blur, m)?)?;
    m.add_function(wrap_pyfunction!(motion_blur, m)?)?;
    m.add_function(wrap_pyfunction!(add_noise, m)?)?;
    m.add_function(wrap_pyfunction!(resize_area, m)?)?;
    Ok(())
}
