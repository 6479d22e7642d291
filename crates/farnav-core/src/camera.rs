//! Camera model h (paper 2.1) of the sequence format: pinhole with pixel-unit radial and
//! tangential distortion, and its iterative inverse.
//!
//! OWNER: stages. Skeleton signatures are the contract other modules use; keep them.

use crate::{Vec2, Vec3};

/// Camera model errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A parameter is not finite or out of range.
    InvalidParameter { name: &'static str, value: f64 },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::InvalidParameter { name, value } => write!(f, "invalid {name} = {value}"),
        }
    }
}

/// Intrinsics of the spec's camera model (all distortion coefficients in pixel units).
#[derive(Debug, Clone, PartialEq)]
pub struct CameraModel {
    /// Image columns, pixels.
    pub width: u32,
    /// Image rows, pixels.
    pub height: u32,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
    /// Focal length along x, pixels (`focal_length_mm / pixel_size_x_mm`).
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Radial coefficients k1, k2, k3 on r^2, r^4, r^6, r in pixels.
    pub radial: [f64; 3],
    /// Tangential coefficients p1, p2, offsets in pixels.
    pub tangential: [f64; 2],
    /// Pixel value of full scale; intensity I = value / saturation, clipped to [0, 1].
    pub saturation: f64,
}

impl CameraModel {
    /// Build from the spec's camera.toml quantities, validating every field.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        width: u32,
        height: u32,
        principal_point: [f64; 2],
        focal_length_mm: f64,
        pixel_size_um: [f64; 2],
        radial: [f64; 3],
        tangential: [f64; 2],
        saturation: f64,
    ) -> Result<Self, Error> {
        todo!()
    }

    /// The VBS far range camera of the paper's Tab. 1, 12-bit (saturation 4095).
    pub fn vbs() -> Self {
        todo!()
    }

    /// Distorted pixel of a camera-frame direction; `None` when `dir_cam.z <= 0`.
    pub fn project(&self, dir_cam: &Vec3) -> Option<Vec2> {
        todo!()
    }

    /// Unit camera-frame direction of a distorted pixel (iterative inverse, bounded iterations,
    /// round trip < 1e-3 px over the image).
    pub fn unproject(&self, pixel: &Vec2) -> Vec3 {
        todo!()
    }

    /// True if `pixel` lies on the image at least `margin_px` inside its outer pixel edges.
    pub fn in_image(&self, pixel: &Vec2, margin_px: f64) -> bool {
        todo!()
    }

    /// Half-angle of a cone around the boresight that contains the whole image, radians.
    pub fn half_diagonal_fov_rad(&self) -> f64 {
        todo!()
    }
}
