//! Bindings of the geometry core (homography, camera, pose). The Python wrapper
//! (python/tagsight/geometry.py) is the public API; these functions take float64 numpy arrays (the
//! batch homography also float32) and check shapes themselves, raising `DegenerateError` for a wrong
//! shape so that no input reaches the core unchecked.

use crate::convert::{detached, guard, resize_guard, to_py, ResizeGuard};
use nalgebra::{Matrix3, Vector3};
use numpy::{PyArray1, PyArray2, PyArray3, PyArrayDyn, PyArrayMethods, PyReadonlyArrayDyn, PyUntypedArrayMethods};
use pyo3::prelude::*;
use tagsight::camera::{self as cm, Camera, Distortion};
use tagsight::homography::{self as hg, HomographyParams};
use tagsight::pose::{self as ps, PoseParams};
use tagsight::Error;

fn bad(msg: String) -> PyErr {
    to_py(Error::Degenerate(msg))
}

fn shape_str(s: &[usize]) -> String {
    let parts: Vec<String> = s.iter().map(|d| d.to_string()).collect();
    if parts.len() == 1 {
        format!("({},)", parts[0])
    } else {
        format!("({})", parts.join(", "))
    }
}

fn mat3(name: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Matrix3<f64>> {
    if a.shape() != [3, 3] {
        return Err(bad(format!("{name} must have shape (3, 3), got {}", shape_str(a.shape()))));
    }
    let v = a.as_array();
    Ok(Matrix3::from_fn(|r, c| v[[r, c]]))
}

fn vec3(name: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vector3<f64>> {
    if a.len() != 3 || !(a.ndim() == 1 || (a.ndim() == 2 && (a.shape()[0] == 1 || a.shape()[1] == 1))) {
        return Err(bad(format!("{name} must have 3 elements (shape (3,)), got shape {}", shape_str(a.shape()))));
    }
    let v: Vec<f64> = a.as_array().iter().copied().collect();
    Ok(Vector3::new(v[0], v[1], v[2]))
}

fn points2(name: &str, a: &PyReadonlyArrayDyn<'_, f64>) -> PyResult<Vec<[f64; 2]>> {
    if a.ndim() != 2 || a.shape()[1] != 2 {
        return Err(bad(format!("{name} must have shape (N, 2), got {}", shape_str(a.shape()))));
    }
    let v = a.as_array();
    Ok((0..a.shape()[0]).map(|i| [v[[i, 0]], v[[i, 1]]]).collect())
}

fn distortion(dist: Option<Vec<f64>>) -> PyResult<Option<Distortion>> {
    match dist {
        None => Ok(None),
        Some(d) => Distortion::from_slice(&d).map_err(to_py),
    }
}

pub(crate) fn camera_of(k: &PyReadonlyArrayDyn<'_, f64>, dist: Option<Vec<f64>>) -> PyResult<Camera> {
    Camera::new(mat3("K", k)?, distortion(dist)?).map_err(to_py)
}

pub(crate) fn out_mat3<'py>(py: Python<'py>, m: &Matrix3<f64>) -> Bound<'py, PyArray2<f64>> {
    let v: Vec<f64> = (0..3).flat_map(|r| (0..3).map(move |c| m[(r, c)])).collect();
    PyArray1::from_vec(py, v).reshape([3, 3]).expect("3x3")
}

fn out_vec3<'py>(py: Python<'py>, v: &Vector3<f64>) -> Bound<'py, PyArray1<f64>> {
    PyArray1::from_slice(py, &[v[0], v[1], v[2]])
}

fn out_points<'py>(py: Python<'py>, pts: Vec<[f64; 2]>) -> Bound<'py, PyArray2<f64>> {
    let n = pts.len();
    let flat: Vec<f64> = pts.into_iter().flatten().collect();
    PyArray1::from_vec(py, flat).reshape([n, 2]).expect("Nx2")
}

/// homography(src (N,2), dst (N,2), normalize, refine, max_iterations) -> (3,3)
#[pyfunction]
#[pyo3(signature = (src, dst, normalize=true, refine=true, max_iterations=None))]
fn homography<'py>(
    py: Python<'py>,
    src: PyReadonlyArrayDyn<'py, f64>,
    dst: PyReadonlyArrayDyn<'py, f64>,
    normalize: bool,
    refine: bool,
    max_iterations: Option<usize>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let s = points2("src", &src)?;
    let d = points2("dst", &dst)?;
    let max_iterations = max_iterations.unwrap_or(HomographyParams::default().max_iterations);
    let p = HomographyParams { normalize, refine, max_iterations };
    let h = detached(py, || hg::estimate_homography(&s, &d, &p))?;
    Ok(out_mat3(py, &h))
}

/// A (B, N, 2) point batch as flat row-major f64: borrowed from numpy when it is C-contiguous float64
/// (kept from being resized by its [`ResizeGuard`] while the GIL is released), copied otherwise
/// (float32, Fortran order, any strides — `as_slice` alone would also accept F-order, in the wrong order).
enum Points<'py> {
    Borrowed(PyReadonlyArrayDyn<'py, f64>, #[allow(dead_code)] ResizeGuard<'py>),
    Owned(Vec<f64>),
}

impl Points<'_> {
    fn flat(&self) -> &[f64] {
        match self {
            Points::Borrowed(ro, _) => ro.as_slice().unwrap_or(&[]),
            Points::Owned(v) => v,
        }
    }
}

fn batch_points<'py>(name: &str, a: &Bound<'py, PyAny>) -> PyResult<(Points<'py>, usize, usize)> {
    fn shape_of(name: &str, sh: &[usize]) -> PyResult<(usize, usize)> {
        if sh.len() != 3 || sh[2] != 2 {
            return Err(bad(format!("{name} must have shape (B, N, 2), got {}", shape_str(sh))));
        }
        Ok((sh[0], sh[1]))
    }
    fn copied<T: Copy + Into<f64> + numpy::Element>(ro: &PyReadonlyArrayDyn<'_, T>) -> Vec<f64> {
        ro.as_array().iter().map(|&v| v.into()).collect() // logical (C) order whatever the memory layout
    }
    if let Ok(x) = a.cast::<PyArrayDyn<f64>>() {
        let ro = x.readonly();
        let (b, n) = shape_of(name, ro.shape())?;
        if ro.is_c_contiguous() && ro.as_slice().is_ok() {
            let g = resize_guard(a)?;
            return Ok((Points::Borrowed(ro, g), b, n));
        }
        return Ok((Points::Owned(copied(&ro)), b, n));
    }
    if let Ok(x) = a.cast::<PyArrayDyn<f32>>() {
        let ro = x.readonly();
        let (b, n) = shape_of(name, ro.shape())?;
        return Ok((Points::Owned(copied(&ro)), b, n));
    }
    Err(pyo3::exceptions::PyTypeError::new_err(format!("{name} must be a float64 or float32 numpy array")))
}

/// homographies(src (B,N,2), dst (B,N,2), normalize, refine, max_iterations, nan_on_error, threads) -> (B,3,3);
/// `threads` 0 = rayon's global pool (all cores), otherwise a kept pool of that size.
#[pyfunction]
#[pyo3(signature = (src, dst, normalize=true, refine=true, max_iterations=None, nan_on_error=false, threads=0))]
#[allow(clippy::too_many_arguments)]
fn homographies<'py>(
    py: Python<'py>,
    src: &Bound<'py, PyAny>,
    dst: &Bound<'py, PyAny>,
    normalize: bool,
    refine: bool,
    max_iterations: Option<usize>,
    nan_on_error: bool,
    threads: usize,
) -> PyResult<Bound<'py, PyArray3<f64>>> {
    tagsight::parallel::check_threads(threads).map_err(to_py)?;
    let (s, bs, ns) = batch_points("src", src)?;
    let (d, bd, nd) = batch_points("dst", dst)?;
    if (bs, ns) != (bd, nd) {
        return Err(bad(format!("src and dst shapes differ: ({bs}, {ns}, 2) vs ({bd}, {nd}, 2)")));
    }
    if ns < 4 {
        return Err(bad(format!("a homography needs at least 4 point pairs, got {ns}")));
    }
    let max_iterations = max_iterations.unwrap_or(HomographyParams::default().max_iterations);
    let p = HomographyParams { normalize, refine, max_iterations };
    // The result is written in place into a fresh array that no Python code can see yet.
    let out = PyArray3::<f64>::zeros(py, [bs, 3, 3], false);
    {
        let mut rw = out.readwrite();
        let o = rw.as_slice_mut().map_err(|e| bad(format!("internal: output not contiguous ({e})")))?;
        let (sf, df) = (s.flat(), d.flat());
        let first = detached(py, move || {
            tagsight::parallel::run_on(threads, move || hg::estimate_homographies(sf, df, ns, &p, o))?
        })?;
        if let (Some((b, e)), false) = (first, nan_on_error) {
            return Err(to_py(Error::Degenerate(format!("homography {b} of the batch: {e}"))));
        }
    }
    Ok(out)
}

/// (R, t) as numpy arrays.
type RawRt<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray1<f64>>);

/// pose_from_homography(H, K, handout) -> (R, t)
#[pyfunction]
#[pyo3(signature = (h, k, handout=false))]
fn pose_from_homography<'py>(
    py: Python<'py>,
    h: PyReadonlyArrayDyn<'py, f64>,
    k: PyReadonlyArrayDyn<'py, f64>,
    handout: bool,
) -> PyResult<RawRt<'py>> {
    let hm = mat3("H", &h)?;
    let km = mat3("K", &k)?;
    let p = guard(|| {
        if handout { ps::pose_from_homography_handout(&hm, &km) } else { ps::pose_from_homography(&hm, &km) }
            .map_err(to_py)
    })?;
    Ok((out_mat3(py, &p.r), out_vec3(py, &p.t)))
}

/// (R, t, reprojection error, rvec, P = K[R|t])
pub(crate) type RawPose<'py> = (
    Bound<'py, PyArray2<f64>>,
    Bound<'py, PyArray1<f64>>,
    Option<f64>,
    Bound<'py, PyArray1<f64>>,
    Bound<'py, PyArray2<f64>>,
);

fn out_mat34<'py>(py: Python<'py>, p: &nalgebra::Matrix3x4<f64>) -> Bound<'py, PyArray2<f64>> {
    let v: Vec<f64> = (0..3).flat_map(|r| (0..4).map(move |c| p[(r, c)])).collect();
    PyArray1::from_vec(py, v).reshape([3, 4]).expect("3x4")
}

/// estimate_pose(image_points (N,2), object_points (N,2), K, dist, refine, max_iterations)
///   -> ((R, t, err, rvec, P), (R, t, err, rvec, P) | None, llr | None); llr with `sigma` (per point, px):
///   the log-likelihood ratio of the best solution over the alternative.
#[pyfunction]
#[pyo3(signature = (image_points, object_points, k, dist=None, refine=true, max_iterations=None, sigma=None))]
#[allow(clippy::too_many_arguments)]
fn estimate_pose<'py>(
    py: Python<'py>,
    image_points: PyReadonlyArrayDyn<'py, f64>,
    object_points: PyReadonlyArrayDyn<'py, f64>,
    k: PyReadonlyArrayDyn<'py, f64>,
    dist: Option<Vec<f64>>,
    refine: bool,
    max_iterations: Option<usize>,
    sigma: Option<Vec<f64>>,
) -> PyResult<(RawPose<'py>, Option<RawPose<'py>>, Option<f64>)> {
    let img = points2("image_points", &image_points)?;
    let obj = points2("object_points", &object_points)?;
    let cam = camera_of(&k, dist)?;
    let params = PoseParams { refine, max_iterations: max_iterations.unwrap_or(PoseParams::default().max_iterations) };
    let est = guard(|| ps::estimate_pose(&img, &obj, &cam, &params).map_err(to_py))?;
    let llr = match (&sigma, &est.alternative) {
        (Some(s), Some(alt)) => Some(guard(|| ps::ambiguity_llr(&img, &obj, &cam, &est.best, alt, s).map_err(to_py))?),
        _ => None,
    };
    let conv = |p: &ps::Pose| pose_tuple(py, p, &cam.k);
    Ok((conv(&est.best), est.alternative.as_ref().map(conv), llr))
}

/// A pose as Python's `Pose._from_core` takes it: (R, t, reprojection error, rvec, P = K[R|t]).
pub(crate) fn pose_tuple<'py>(py: Python<'py>, p: &ps::Pose, k: &Matrix3<f64>) -> RawPose<'py> {
    (
        out_mat3(py, &p.r),
        out_vec3(py, &p.t),
        p.reprojection_error,
        out_vec3(py, &cm::rvec_from_matrix(&p.r)),
        out_mat34(py, &cm::projection_matrix(k, &p.r, &p.t)),
    )
}

/// refine_pose_from(image_points (N,2), object_points (N,2), K, R0, t0, dist=None, max_iterations=None)
///   -> (R, t, err, rvec, P): Levenberg–Marquardt from a given start (the one pose refinement).
#[pyfunction]
#[pyo3(signature = (image_points, object_points, k, r0, t0, dist=None, max_iterations=None))]
#[allow(clippy::too_many_arguments)]
fn refine_pose_from<'py>(
    py: Python<'py>,
    image_points: PyReadonlyArrayDyn<'py, f64>,
    object_points: PyReadonlyArrayDyn<'py, f64>,
    k: PyReadonlyArrayDyn<'py, f64>,
    r0: PyReadonlyArrayDyn<'py, f64>,
    t0: PyReadonlyArrayDyn<'py, f64>,
    dist: Option<Vec<f64>>,
    max_iterations: Option<usize>,
) -> PyResult<RawPose<'py>> {
    let img = points2("image_points", &image_points)?;
    let obj = points2("object_points", &object_points)?;
    let cam = camera_of(&k, dist)?;
    let start = ps::Pose { r: mat3("R0", &r0)?, t: vec3("t0", &t0)?, reprojection_error: None };
    let iters = max_iterations.unwrap_or(PoseParams::default().max_iterations);
    let p = guard(|| ps::refine_pose_from(&img, &obj, &cam, &start, iters).map_err(to_py))?;
    Ok(pose_tuple(py, &p, &cam.k))
}

/// rotation_angle(A, B) -> the geodesic angle between two rotations, radians.
#[pyfunction]
fn rotation_angle(a: PyReadonlyArrayDyn<'_, f64>, b: PyReadonlyArrayDyn<'_, f64>) -> PyResult<f64> {
    Ok(ps::rotation_angle(&mat3("A", &a)?, &mat3("B", &b)?))
}

/// square_to_quad(corners (4,2)) -> H (3,3) mapping the unit square (TL, TR, BR, BL) onto the corners.
#[pyfunction]
fn square_to_quad<'py>(py: Python<'py>, corners: PyReadonlyArrayDyn<'py, f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let q = points2("corners", &corners)?;
    if q.len() != 4 {
        return Err(bad(format!("corners must have shape (4, 2), got {}", shape_str(corners.shape()))));
    }
    let h = hg::square_to_quad(&[q[0], q[1], q[2], q[3]]).ok_or_else(|| {
        crate::convert::DegenerateError::new_err("the corners do not form a quadrilateral (three are collinear)")
    })?;
    Ok(out_mat3(py, &h))
}

/// dlt_matrix(src (N,2), dst (N,2)) -> A (2N,9): the handout's DLT matrix (eq. 7).
#[pyfunction]
fn dlt_matrix<'py>(
    py: Python<'py>,
    src: PyReadonlyArrayDyn<'py, f64>,
    dst: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let (s, d) = (points2("src", &src)?, points2("dst", &dst)?);
    let a = hg::dlt_matrix(&s, &d).map_err(to_py)?;
    let flat: Vec<f64> = (0..a.nrows()).flat_map(|r| (0..9).map(move |c| (r, c))).map(|(r, c)| a[(r, c)]).collect();
    PyArray1::from_vec(py, flat).reshape([a.nrows(), 9])
}

/// (points (N,2), matrix (3,3)) as numpy arrays.
type PointsAndMatrix<'py> = (Bound<'py, PyArray2<f64>>, Bound<'py, PyArray2<f64>>);

/// hartley_normalize(points (N,2)) -> (normalised (N,2), T (3,3)): Hartley's isotropic normalisation.
#[pyfunction]
fn hartley_normalize<'py>(py: Python<'py>, points: PyReadonlyArrayDyn<'py, f64>) -> PyResult<PointsAndMatrix<'py>> {
    let p = points2("points", &points)?;
    let (n, t) = hg::hartley_normalize(&p).map_err(to_py)?;
    let flat: Vec<f64> = n.iter().flat_map(|q| [q[0], q[1]]).collect();
    Ok((PyArray1::from_vec(py, flat).reshape([n.len(), 2])?, out_mat3(py, &t)))
}

/// apply_homography(H (3,3), points (N,2)) -> (N,2); NaN rows for points mapped to infinity.
#[pyfunction]
fn apply_homography<'py>(
    py: Python<'py>,
    h: PyReadonlyArrayDyn<'py, f64>,
    points: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let h = mat3("H", &h)?;
    let pts = points2("points", &points)?;
    let out: Vec<[f64; 2]> = pts.iter().map(|&p| hg::apply(&h, p).unwrap_or([f64::NAN, f64::NAN])).collect();
    Ok(out_points(py, out))
}

/// default_camera(width, height) -> K (3,3): the guess for an unknown camera (see `Camera::guess`).
#[pyfunction]
fn default_camera(py: Python<'_>, width: usize, height: usize) -> PyResult<Bound<'_, PyArray2<f64>>> {
    let c = Camera::guess(width, height).map_err(to_py)?;
    Ok(out_mat3(py, &c.k))
}

/// parse_camera_spec(text) -> K (3,3) from "fx,fy,cx,cy", "fx,fy,cx,cy,skew" or 9 numbers.
#[pyfunction]
fn parse_camera_spec<'py>(py: Python<'py>, spec: &str) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let c = Camera::from_spec(spec).map_err(to_py)?;
    Ok(out_mat3(py, &c.k))
}

/// check_distortion(coeffs) -> [k1, k2, p1, p2, k3] or None (all zero).
#[pyfunction]
fn check_distortion(coeffs: Vec<f64>) -> PyResult<Option<[f64; 5]>> {
    Ok(Distortion::from_slice(&coeffs).map_err(to_py)?.map(|d| d.coeffs()))
}

/// project(points (N,3), K, R, t, dist) -> (N,2); NaN for points at or behind the camera plane.
#[pyfunction]
#[pyo3(signature = (points, k, r, t, dist=None))]
fn project<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f64>,
    k: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    t: PyReadonlyArrayDyn<'py, f64>,
    dist: Option<Vec<f64>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    if points.ndim() != 2 || points.shape()[1] != 3 {
        return Err(bad(format!("points3d must have shape (N, 3), got {}", shape_str(points.shape()))));
    }
    let cam = camera_of(&k, dist)?;
    let rm = mat3("R", &r)?;
    let tv = vec3("t", &t)?;
    if rm.iter().chain(tv.iter()).any(|v| !v.is_finite()) {
        return Err(bad("R and t must be finite".into()));
    }
    let v = points.as_array();
    let pts: Vec<[f64; 3]> = (0..points.shape()[0]).map(|i| [v[[i, 0]], v[[i, 1]], v[[i, 2]]]).collect();
    let out = detached(py, move || Ok(pts.iter().map(|p| cam.project(&rm, &tv, p)).collect::<Vec<_>>()))?;
    Ok(out_points(py, out))
}

/// undistort_points(points (N,2), K, dist) -> (N,2): observed pixels → ideal (undistorted) pixels.
#[pyfunction]
#[pyo3(signature = (points, k, dist=None))]
fn undistort_points<'py>(
    py: Python<'py>,
    points: PyReadonlyArrayDyn<'py, f64>,
    k: PyReadonlyArrayDyn<'py, f64>,
    dist: Option<Vec<f64>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let pts = points2("points", &points)?;
    let cam = camera_of(&k, dist)?;
    let out = detached(py, move || Ok(pts.iter().map(|&p| cam.undistort_point(p)).collect::<Vec<_>>()))?;
    Ok(out_points(py, out))
}

/// rodrigues(rvec (3,)) -> R (3,3)
#[pyfunction]
fn rodrigues<'py>(py: Python<'py>, rvec: PyReadonlyArrayDyn<'py, f64>) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let v = vec3("rvec", &rvec)?;
    if v.iter().any(|x| !x.is_finite()) {
        return Err(bad("rvec must be finite".into()));
    }
    Ok(out_mat3(py, &cm::rodrigues(&v)))
}

/// rvec_from_matrix(R (3,3)) -> rvec (3,)
#[pyfunction]
fn rvec_from_matrix<'py>(py: Python<'py>, r: PyReadonlyArrayDyn<'py, f64>) -> PyResult<Bound<'py, PyArray1<f64>>> {
    let m = mat3("R", &r)?;
    if m.iter().any(|x| !x.is_finite()) {
        return Err(bad("R must be finite".into()));
    }
    Ok(out_vec3(py, &cm::rvec_from_matrix(&m)))
}

/// projection_matrix(K, R, t) -> (3,4)
#[pyfunction]
fn projection_matrix<'py>(
    py: Python<'py>,
    k: PyReadonlyArrayDyn<'py, f64>,
    r: PyReadonlyArrayDyn<'py, f64>,
    t: PyReadonlyArrayDyn<'py, f64>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let km = cm::validate_k(&mat3("K", &k)?).map_err(to_py)?;
    let rm = mat3("R", &r)?;
    let tv = vec3("t", &t)?;
    let p = cm::projection_matrix(&km, &rm, &tv);
    Ok(out_mat34(py, &p))
}

/// check_camera(K, dist) -> K with K[2,2] = 1; raises DegenerateError for an unusable camera.
#[pyfunction]
#[pyo3(signature = (k, dist=None))]
fn check_camera<'py>(
    py: Python<'py>,
    k: PyReadonlyArrayDyn<'py, f64>,
    dist: Option<Vec<f64>>,
) -> PyResult<Bound<'py, PyArray2<f64>>> {
    let cam = camera_of(&k, dist)?;
    Ok(out_mat3(py, &cam.k))
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    for f in [
        wrap_pyfunction!(refine_pose_from, m)?,
        wrap_pyfunction!(rotation_angle, m)?,
        wrap_pyfunction!(square_to_quad, m)?,
        wrap_pyfunction!(apply_homography, m)?,
        wrap_pyfunction!(dlt_matrix, m)?,
        wrap_pyfunction!(hartley_normalize, m)?,
        wrap_pyfunction!(default_camera, m)?,
        wrap_pyfunction!(parse_camera_spec, m)?,
        wrap_pyfunction!(check_distortion, m)?,
    ] {
        m.add_function(f)?;
    }
    m.add("AMBIGUITY_LLR", ps::AMBIGUITY_LLR)?;
    m.add_function(wrap_pyfunction!(homography, m)?)?;
    m.add_function(wrap_pyfunction!(homographies, m)?)?;
    m.add_function(wrap_pyfunction!(pose_from_homography, m)?)?;
    m.add_function(wrap_pyfunction!(estimate_pose, m)?)?;
    m.add_function(wrap_pyfunction!(project, m)?)?;
    m.add_function(wrap_pyfunction!(undistort_points, m)?)?;
    m.add_function(wrap_pyfunction!(rodrigues, m)?)?;
    m.add_function(wrap_pyfunction!(rvec_from_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(projection_matrix, m)?)?;
    m.add_function(wrap_pyfunction!(check_camera, m)?)?;
    Ok(())
}
