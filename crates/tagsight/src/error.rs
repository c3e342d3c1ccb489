//! Error type of the core. Every public function that can fail on its input returns [`Result`];
//! nothing in the core panics on bad input.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
/// What went wrong, by kind (each maps to one Python exception).
pub enum Error {
    /// Geometrically degenerate input: too few points, collinear or coincident points, non-finite
    /// values, a singular matrix. The bindings raise `tagsight.DegenerateError` (a `ValueError`).
    Degenerate(String),
    /// Input of the wrong form: shapes, sizes, parameter values. The bindings raise `ValueError`.
    Invalid(String),
    /// A buffer the input asks for cannot be allocated. The bindings raise `MemoryError`.
    Memory(String),
}

/// The core's result type.
pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Degenerate(m) | Error::Invalid(m) | Error::Memory(m) => f.write_str(m),
        }
    }
}

impl std::error::Error for Error {}

/// Shorthand for `Err(Error::Degenerate(..))`.
pub fn degenerate<T>(msg: impl Into<String>) -> Result<T> {
    Err(Error::Degenerate(msg.into()))
}

/// Shorthand for `Err(Error::Invalid(..))`.
pub fn invalid<T>(msg: impl Into<String>) -> Result<T> {
    Err(Error::Invalid(msg.into()))
}

/// A vector of `dims` (multiplied) copies of `value`, or [`Error::Memory`] when the size overflows or the
/// allocation fails, instead of aborting the process. For buffers whose size comes from the caller.
pub fn try_vec<T: Clone>(dims: &[usize], value: T, what: &str) -> Result<Vec<T>> {
    let n = dims.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
    let bytes = n.and_then(|n| n.checked_mul(std::mem::size_of::<T>().max(1)));
    let (Some(n), Some(bytes)) = (n, bytes) else {
        return Err(Error::Memory(format!("{what}: {dims:?} elements do not fit in memory")));
    };
    let mut v = Vec::new();
    v.try_reserve_exact(n)
        .map_err(|_| Error::Memory(format!("{what}: cannot allocate {:.1} GB", bytes as f64 / 1e9)))?;
    v.resize(n, value);
    Ok(v)
}
