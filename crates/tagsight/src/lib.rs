//! tagsight — planar-marker augmented reality.
//!
//! The detection pipeline is one module per stage, each with one entry point and a parameters struct,
//! run in this order by [`detect::Detector`]:
//!
//! | stage | module | entry point |
//! |---|---|---|
//! | adaptive threshold | [`threshold`] | [`threshold::threshold`] |
//! | connected components | [`segment`] | [`segment::segment`] |
//! | quad fitting | [`quad`] | [`quad::fit_quads`] |
//! | decoding (course tag) | [`decode`] | [`decode::decode`] |
//! | decoding (other families) | [`decode_family`] | [`decode_family::FamilyDecoder::decode`] |
//! | subpixel edge refinement | [`refine`] | [`refine::refine`] |
//! | camera pose | [`pose`] | [`pose::estimate_pose`] |
//!
//! and then, for AR: [`render`] (template overlay, cube, axes) and [`track`] (frame-to-frame tracking).
//! Geometry shared by all of them: [`homography`] (DLT + LM), [`camera`] (K, distortion, projection,
//! Rodrigues).
//!
//! Conventions (kept everywhere): image coordinates x right, y down, origin at the centre of the
//! top-left pixel (OpenCV's); tag corners in the order TL, TR, BR, BL of the upright tag; the world
//! frame of the handout: origin at the tag's top-left corner, x towards the top-right corner, y towards
//! the bottom-left corner, z into the tag (away from the camera).

#![deny(missing_docs)]

pub mod error;
pub mod image;
pub mod parallel;
pub mod params;

pub mod camera;
pub mod color;
pub mod homography;

pub mod family;
pub mod tag;

pub mod decode;
pub mod decode_family;
pub mod detect;
pub mod pose;
pub mod quad;
pub mod refine;
pub mod segment;
pub mod threshold;

pub mod debug;
pub mod render;
pub mod track;

#[cfg(test)]
mod testutil;

pub use error::{Error, Reject, Result};
pub use image::{ImageBuf, ImageView};
