//! Error type of the core. Every public function that can fail on its input returns [`Result`];
//! nothing in the core panics on bad input.

use std::fmt;

#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// Geometrically degenerate input: too few points, collinear or coincident points, non-finite
    /// values, a singular matrix. The bindings raise `tagsight.DegenerateError` (a `ValueError`).
    Degenerate(String),
    /// Input of the wrong form: shapes, sizes, parameter values. The bindings raise `ValueError`.
    Invalid(String),
}

pub type Result<T> = std::result::Result<T, Error>;

impl fmt::Display for Error {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Error::Degenerate(m) | Error::Invalid(m) => f.write_str(m),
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
