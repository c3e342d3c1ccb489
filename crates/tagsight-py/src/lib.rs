//! Thin PyO3 bindings of the tagsight core: numpy arrays in and out, the GIL released in long calls,
//! and every call wrapped so that no Rust panic reaches Python (it becomes a RuntimeError).
//!
//! The Python package `tagsight` (python/tagsight) is the public API; this module is `tagsight._core`.

use pyo3::prelude::*;

mod convert;
mod detect;
mod family;
mod geometry;
mod render;
mod session;
mod track;
mod video;

#[pymodule]
fn _core(m: &Bound<'_, PyModule>) -> PyResult<()> {
    convert::register(m)?;
    geometry::register(m)?;
    detect::register(m)?;
    render::register(m)?;
    track::register(m)?;
    family::register(m)?;
    video::register(m)?;
    m.add("__version__", env!("CARGO_PKG_VERSION"))?;
    Ok(())
}
