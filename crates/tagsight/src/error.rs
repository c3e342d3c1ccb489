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

/// Why a candidate quad was not reported: the outcome of the refine and decode stages, kept per
/// candidate ([`crate::detect::Detector::debug`], `tagsight detect --debug`); `Display` says it in words.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash)]
pub enum Reject {
    /// A cell of the 2-cell border does not read black.
    BorderCellNotBlack,
    /// A cell of the white ring inside the border does not read white.
    RingCellNotWhite,
    /// The quad's corners do not define a homography.
    DegenerateQuad,
    /// Two tags (ID and rotation) fit the cells about equally well.
    TwoTagsFit,
    /// A dark quad touching the image border: a tag there may be cut by it, and has no paper around it
    /// to measure its edges against ([`crate::detect::Detector::debug`] only; the search skips them).
    TouchesBorder,
    /// Too little contrast between the border and the ring.
    TooLittleContrast,
    /// The threshold reading and the model reading disagree.
    ReadingsDisagree,
    /// The expected ID is not a tag ID.
    BadExpectedId,
    /// A degraded reading that contradicts the expected tag.
    ContradictsExpected,
    /// Smaller than `min_tag_size`.
    TooSmall,
    /// No white orientation cell.
    NoWhiteOrientationCell,
    /// No tag-like contrast inside the quad (the quick pre-check).
    NoContrastInside,
    /// No tag hypothesis fits the cells.
    NoHypothesisFits,
    /// More than one white orientation cell.
    SeveralWhiteOrientationCells,
    /// The subpixel edge refinement failed (an edge too short, off the image or without contrast).
    RefineFailed,
    /// Some cells fall outside the image.
    CellsOutsideImage,
    /// The cells follow no tag pattern.
    NoTagPattern,
    /// An orientation cell reads neither black nor white.
    OrientationCellAmbiguous,
    /// A clean reading of an ID not in use (`ids`).
    IdNotInUse,
    /// An ID cell reads neither black nor white.
    IdCellAmbiguous,
    /// A cell contradicts the best-fitting tag.
    CellContradicts,
    /// No white reference to normalise the cells against.
    NoWhiteReference,
    /// White has bloomed too far into black to read the cells.
    Bloomed,
    /// Blur could hide a black ID cell (the black orientation corners read too light).
    CornersLifted,
    /// A marker family's decoder (see [`crate::decode_family`]) rejected it, for this reason.
    Family(&'static str),
    /// The blacks are clipped and the tag is blurred: an ID cell could be hidden.
    CrushedBlacks,
    /// A white ID cell's centre is darker than the points around it: a black cell lost to blur could be
    /// there.
    CellDip,
}

impl Reject {
    /// A reading rejected only because a black ID cell could be hidden (bloom, lifted corners, crushed
    /// blacks, two tags fitting under a toe): the kinds a prior or the IDs in use can settle. Every other
    /// reason rejects the quad whatever is expected.
    pub fn is_suspect(&self) -> bool {
        matches!(
            self,
            Reject::Bloomed | Reject::CornersLifted | Reject::CrushedBlacks | Reject::TwoTagsFit | Reject::CellDip
        )
    }
}

impl std::fmt::Display for Reject {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            Reject::BorderCellNotBlack => "a border cell is not black",
            Reject::RingCellNotWhite => "a ring cell is not white",
            Reject::DegenerateQuad => "degenerate quad",
            Reject::TwoTagsFit => "two tags fit the cells about equally well",
            Reject::CellDip => "a white ID cell has a dark centre: a black cell lost to blur could be there",
            Reject::TouchesBorder => "touches the image border (a tag needs light paper around it)",
            Reject::TooLittleContrast => "too little contrast",
            Reject::ReadingsDisagree => "threshold and model readings disagree",
            Reject::BadExpectedId => "the expected ID is not a tag ID (0..15)",
            Reject::ContradictsExpected => "the degraded reading contradicts the expected tag",
            Reject::TooSmall => "smaller than min_tag_size",
            Reject::NoWhiteOrientationCell => "no white orientation cell",
            Reject::NoContrastInside => "no tag-like contrast inside",
            Reject::NoHypothesisFits => "no hypothesis fits",
            Reject::SeveralWhiteOrientationCells => "more than one white orientation cell",
            Reject::RefineFailed => "edge refinement failed",
            Reject::CellsOutsideImage => "cells outside the image",
            Reject::NoTagPattern => "cells do not follow any tag pattern",
            Reject::OrientationCellAmbiguous => "an orientation cell is ambiguous",
            Reject::IdNotInUse => "an ID not in use",
            Reject::IdCellAmbiguous => "an ID cell is ambiguous",
            Reject::CellContradicts => "a cell contradicts the best-fitting tag",
            Reject::NoWhiteReference => "no white reference",
            Reject::Bloomed => "white has bloomed too far into black to read the cells",
            Reject::CornersLifted => "blur could hide a black ID cell (the black corners read too light)",
            Reject::Family(why) => why,
            Reject::CrushedBlacks => "the blacks are clipped and the tag is blurred: an ID cell could be hidden",
        })
    }
}
