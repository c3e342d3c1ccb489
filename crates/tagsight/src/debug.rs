//! Introspection for debugging and visualisation, not needed to detect tags: what the decoder reads
//! in a quad. The bindings expose these to Python (`tagsight._core.read_cells`, ...) for tests and for
//! looking at a missed tag.

use crate::homography::square_to_quad;
use crate::image::ImageView;
use crate::tag::GRID;

/// The mean value of each of the 8x8 cells of the quad `corners` (TL, TR, BR, BL; gray image), on the
/// grid stretched by `bloom` ([du, dv] tag units; estimated from the image when `None`). `None` when
/// the quad is degenerate or a cell lies outside the image.
pub fn read_cells(img: &ImageView, corners: &[[f64; 2]; 4], bloom: Option<[f64; 2]>) -> Option<[[f64; GRID]; GRID]> {
    let h = square_to_quad(corners)?;
    crate::decode::read_cells(img, &h, bloom.unwrap_or_else(|| crate::decode::estimate_bloom(img, &h)))
}

/// The decoder's bloom estimate [du, dv] (tag units) for the quad `corners` on a gray image.
pub fn estimate_bloom(img: &ImageView, corners: &[[f64; 2]; 4]) -> Option<[f64; 2]> {
    square_to_quad(corners).map(|h| crate::decode::estimate_bloom(img, &h))
}
