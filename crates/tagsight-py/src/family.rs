//! Bindings of the marker families (`tagsight::family`): the built-in families by name, a family's
//! layout and the pattern of an ID as numpy arrays (for rendering and tests), and user dictionaries.
//! The Python API is python/tagsight/family.py.

use crate::convert::{guard, to_py};
use numpy::{PyArray1, PyArray2, PyArrayMethods};
use pyo3::exceptions::{PyTypeError, PyValueError};
use pyo3::prelude::*;
use std::ops::Deref;
use std::sync::Arc;
use tagsight::family::{self as core, Cell, Family};

/// A built-in family (parsed once, shared) or a user's dictionary.
#[derive(Clone)]
pub enum FamilyRef {
    /// One of `tagsight::family::names()`.
    Builtin(&'static Family),
    /// Built by `family_custom`.
    Custom(Arc<Family>),
}

impl Deref for FamilyRef {
    type Target = Family;
    fn deref(&self) -> &Family {
        match self {
            FamilyRef::Builtin(f) => f,
            FamilyRef::Custom(f) => f,
        }
    }
}

/// A marker family (see tagsight.family): layout, detected square and codebook.
#[pyclass(name = "Family", module = "tagsight._core", frozen)]
pub struct PyFamily {
    /// The family, for the other bindings (the detector takes `family_arg`).
    pub inner: FamilyRef,
}

/// A family argument: a name (case-insensitive, OpenCV aliases accepted) or a `Family` object.
pub fn family_arg(obj: &Bound<'_, PyAny>) -> PyResult<FamilyRef> {
    if let Ok(f) = obj.cast::<PyFamily>() {
        return Ok(f.get().inner.clone());
    }
    match obj.extract::<String>() {
        Ok(name) => Ok(FamilyRef::Builtin(core::lookup(&name).map_err(to_py)?)),
        Err(_) => Err(PyTypeError::new_err(format!(
            "family must be a name (str) or a tagsight Family, not {}",
            obj.get_type().name().map(|n| n.to_string()).unwrap_or_else(|_| "?".into())
        ))),
    }
}

fn check_id(f: &Family, id: i64, rotation: i64) -> PyResult<(usize, usize)> {
    if id < 0 || id as usize >= f.ncodes() {
        return Err(PyValueError::new_err(format!("{}: no ID {id} (IDs 0..={})", f.name, f.ncodes() - 1)));
    }
    if !(0..4).contains(&rotation) {
        return Err(PyValueError::new_err(format!("rotation must be 0..3 quarter turns clockwise, not {rotation}")));
    }
    Ok((id as usize, rotation as usize))
}

#[pymethods]
impl PyFamily {
    /// Canonical lower-case name.
    #[getter]
    fn name(&self) -> String {
        self.inner.name.clone()
    }
    /// Other names accepted for it.
    #[getter]
    fn aliases(&self) -> Vec<String> {
        self.inner.aliases.clone()
    }
    /// Cells per side of the layout.
    #[getter]
    fn size(&self) -> usize {
        self.inner.size
    }
    /// Cells from the layout's top-left to the detected square's outer edge.
    #[getter]
    fn quad_offset(&self) -> usize {
        self.inner.quad_offset
    }
    /// Side of the detected square in cells (its side is the tag_size of a pose).
    #[getter]
    fn quad_cells(&self) -> usize {
        self.inner.quad_cells
    }
    /// True when the detected square is light on a dark surround.
    #[getter]
    fn reversed(&self) -> bool {
        self.inner.reversed
    }
    /// Number of data bits.
    #[getter]
    fn nbits(&self) -> usize {
        self.inner.nbits
    }
    /// Number of IDs.
    #[getter]
    fn ncodes(&self) -> usize {
        self.inner.ncodes()
    }
    /// Minimum Hamming distance over codes and rotations.
    #[getter]
    fn min_hamming(&self) -> u32 {
        self.inner.min_hamming
    }
    /// IDs equal to one of their own rotations (orientation unreadable).
    #[getter]
    fn symmetric(&self) -> Vec<u32> {
        self.inner.symmetric.clone()
    }
    /// Default maximum number of corrected bits.
    #[getter]
    fn max_correction(&self) -> u32 {
        self.inner.max_correction
    }
    /// Where the data come from.
    #[getter]
    fn source(&self) -> String {
        self.inner.source.clone()
    }
    /// The data's licence.
    #[getter]
    fn licence(&self) -> String {
        self.inner.licence.clone()
    }
    /// White cells a printed marker needs around the layout.
    #[getter]
    fn quiet_zone(&self) -> usize {
        self.inner.quiet_zone()
    }
    /// The codes, uint64 (ncodes,), bit 0 of the layout the most significant of nbits.
    #[getter]
    fn codes<'py>(&self, py: Python<'py>) -> Bound<'py, PyArray1<u64>> {
        PyArray1::from_slice(py, &self.inner.codes)
    }
    /// The layout, int8 (size, size): 0 black, 1 white, 2 data bit, -1 outside the shape.
    #[getter]
    fn layout<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i8>>> {
        let f = &self.inner;
        let v: Vec<i8> = f
            .cells
            .iter()
            .map(|c| match c {
                Cell::Black => 0,
                Cell::White => 1,
                Cell::Bit(_) => 2,
                Cell::Ignore => -1,
            })
            .collect();
        PyArray1::from_vec(py, v).reshape([f.size, f.size])
    }
    /// (row, col) of every data bit, bit 0 first: int64 (nbits, 2).
    #[getter]
    fn bit_cells<'py>(&self, py: Python<'py>) -> PyResult<Bound<'py, PyArray2<i64>>> {
        let v: Vec<i64> = self.inner.bit_cells().iter().flat_map(|&(r, c)| [r as i64, c as i64]).collect();
        PyArray1::from_vec(py, v).reshape([self.inner.nbits, 2])
    }

    /// cells(id, rotation=0) -> int8 (size, size): 1 white, 0 black, -1 outside the shape; the marker
    /// turned `rotation` quarter turns clockwise.
    #[pyo3(signature = (id, rotation=0))]
    fn cells<'py>(&self, py: Python<'py>, id: i64, rotation: i64) -> PyResult<Bound<'py, PyArray2<i8>>> {
        guard(|| {
            let f = &self.inner;
            let (id, rot) = check_id(f, id, rotation)?;
            let v: Vec<i8> = f.cells_of(id, rot).map_err(to_py)?.iter().map(|c| c.map_or(-1, |w| w as i8)).collect();
            PyArray1::from_vec(py, v).reshape([f.size, f.size])
        })
    }

    /// pattern(id, rotation=0) -> uint8 (n, n) cells, 0 black / 255 white, with the white quiet zone a
    /// printed marker needs (cells outside the shape white).
    #[pyo3(signature = (id, rotation=0))]
    fn pattern<'py>(&self, py: Python<'py>, id: i64, rotation: i64) -> PyResult<Bound<'py, PyArray2<u8>>> {
        guard(|| {
            let f = &self.inner;
            let (id, rot) = check_id(f, id, rotation)?;
            let (side, p) = f.printable(id, rot).map_err(to_py)?;
            let v: Vec<u8> = p.iter().map(|&w| if w { 255 } else { 0 }).collect();
            PyArray1::from_vec(py, v).reshape([side, side])
        })
    }

    /// rotated_code(code, rotation) -> the code read in upright bit order off the marker turned
    /// `rotation` quarter turns clockwise.
    fn rotated_code(&self, code: u64, rotation: i64) -> PyResult<u64> {
        if !(0..4).contains(&rotation) {
            return Err(PyValueError::new_err(format!("rotation must be 0..3, not {rotation}")));
        }
        Ok(self.inner.rotated_code(code, rotation as usize))
    }

    fn __repr__(&self) -> String {
        let f = &self.inner;
        format!(
            "Family({:?}: {} IDs, {}x{} cells, detected square {} cells{}, {} bits, min Hamming {})",
            f.name,
            f.ncodes(),
            f.size,
            f.size,
            f.quad_cells,
            if f.reversed { " (light on dark)" } else { "" },
            f.nbits,
            f.min_hamming
        )
    }

    fn __eq__(&self, other: &Bound<'_, PyAny>) -> bool {
        match other.cast::<PyFamily>() {
            Ok(o) => {
                let (a, b) = (&*self.inner, &*o.get().inner);
                a.name == b.name && a.cells == b.cells && a.codes == b.codes && a.quad_offset == b.quad_offset
            }
            Err(_) => false,
        }
    }
}

/// The canonical names of the built-in families.
#[pyfunction]
fn family_names() -> Vec<&'static str> {
    core::names()
}

/// family(name) -> Family: a built-in family by name (case-insensitive, OpenCV aliases accepted), or the
/// Family given.
#[pyfunction]
fn family(obj: &Bound<'_, PyAny>) -> PyResult<PyFamily> {
    guard(|| Ok(PyFamily { inner: family_arg(obj)? }))
}

/// family_custom(name, marker_size, border_bits, codes, max_correction=None) -> Family: an ArUco-style
/// dictionary (codes row-major, top-left bit most significant, white = 1).
#[pyfunction]
#[pyo3(signature = (name, marker_size, border_bits, codes, max_correction=None))]
fn family_custom(
    name: &str,
    marker_size: usize,
    border_bits: usize,
    codes: Vec<u64>,
    max_correction: Option<u32>,
) -> PyResult<PyFamily> {
    guard(|| {
        let mut f = Family::custom(name, marker_size, border_bits, codes).map_err(to_py)?;
        if let Some(m) = max_correction {
            if m as usize > f.nbits {
                return Err(PyValueError::new_err(format!(
                    "{name}: max_correction {m} is more than the {} bits",
                    f.nbits
                )));
            }
            f.max_correction = m;
        }
        Ok(PyFamily { inner: FamilyRef::Custom(Arc::new(f)) })
    })
}

pub fn register(m: &Bound<'_, PyModule>) -> PyResult<()> {
    m.add_class::<PyFamily>()?;
    m.add_function(wrap_pyfunction!(family_names, m)?)?;
    m.add_function(wrap_pyfunction!(family, m)?)?;
    m.add_function(wrap_pyfunction!(family_custom, m)?)?;
    Ok(())
}
