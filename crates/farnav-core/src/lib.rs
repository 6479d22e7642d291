//! farnav-core: the on-board far-range image processing pipeline.
//!
//! One module per stage of Benninghoff et al., "A far range image processing method for
//! autonomous tracking of an uncooperative target" (DLR, PRISMA/ARGON):
//!
//! | module | paper |
//! |---|---|
//! | [`detect`] | 2.1, eq. 1-2: hysteresis clusters, brightness centre, weighted size |
//! | [`catalog`] | 2.1, eq. 3: star directions and a sky index |
//! | [`camera`] | 2.1, the camera model h and its inverse |
//! | [`starid`] | 2.1, eq. 4: marking clusters as catalog stars |
//! | [`track`] | 2.2, eq. 5-10: linking clusters (with [`lap`]), velocities, hot spots |
//! | [`target`] | 2.3, eq. 11-13: target by motion segmentation |
//! | [`attitude`] | 2.4, eq. 14-17: q-method, mount filter, line of sight |
//! | [`aberration`] | 2.5, eq. 18-24: aberration correction quaternion |
//! | [`pipeline`] | Fig. 1: [`pipeline::FrameProcessor`] |
//! | [`sparse_mount`] | beside Fig. 1: the cold start's mount filter from one to three stars a frame |
//!
//! No file I/O, no allocation in steady state inside [`pipeline::FrameProcessor::process_frame`],
//! no panics on input: bad input is an [`Error`], and a frame where nothing is found is a result
//! with a status.
//!
//! Conventions: quaternions `q_b_from_a` rotate a vector's coordinates from frame A to frame B
//! (`q_b_from_a * r_a == r_b`, nalgebra's active rotation, equal to scipy's
//! `Rotation.from_quat([x, y, z, w]).apply`). Pixel `(x, y)` is (column, row), zero-based, pixel
//! centres at integers. The camera frame has `+z` on the boresight, `+x` along columns, `+y` along
//! rows.

#![forbid(unsafe_code)]
// `!(x > 0.0)` is how input checks reject NaN together with the out-of-range values: a
// `partial_cmp` spelling would hide that intent, not clarify it.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod aberration;
pub mod attitude;
pub mod camera;
pub mod catalog;
pub mod detect;
pub mod lap;
pub mod pipeline;
pub mod sparse_mount;
pub mod starid;
pub mod target;
pub mod track;

#[cfg(test)]
mod testutil;
pub mod truncation;

pub use camera::CameraModel;
pub use catalog::StarCatalog;
pub use detect::{ImageView, Pixel};
pub use pipeline::{Capacities, FrameInput, FrameProcessor, FrameResult, Mode, PipelineConfig};

/// 3-vector of f64.
pub type Vec3 = nalgebra::Vector3<f64>;
/// 2-vector of f64 (pixels).
pub type Vec2 = nalgebra::Vector2<f64>;
/// Unit quaternion of f64.
pub type Quat = nalgebra::UnitQuaternion<f64>;

/// Any error of the core. Each stage has its own error type with fields saying what was wrong.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A configuration value is out of range.
    Config { field: &'static str, reason: String },
    /// A camera model parameter is invalid.
    Camera(camera::Error),
    /// The star catalog arrays are invalid.
    Catalog(catalog::Error),
    /// The image does not fit the configured camera or is malformed.
    Image(detect::ImageError),
    /// A per-frame input (time, attitude, velocity) is invalid.
    Input { field: &'static str, reason: String },
    /// The assignment solver could not solve a problem it was given.
    Assignment(lap::Error),
    /// The attitude solver failed.
    Attitude(attitude::Error),
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Config { field, reason } => write!(f, "config field '{field}': {reason}"),
            Error::Camera(e) => write!(f, "camera: {e}"),
            Error::Catalog(e) => write!(f, "catalog: {e}"),
            Error::Image(e) => write!(f, "image: {e}"),
            Error::Input { field, reason } => write!(f, "frame input '{field}': {reason}"),
            Error::Assignment(e) => write!(f, "assignment: {e}"),
            Error::Attitude(e) => write!(f, "attitude: {e}"),
        }
    }
}

impl std::error::Error for Error {}

/// Result alias of the crate.
pub type Result<T> = core::result::Result<T, Error>;

/// Smallest norm (exclusive) of an input quaternion that is normalised rather than refused: the
/// one rule of the sequence format's readers (telemetry, camera.toml) and the core.
pub const QUAT_NORM_MIN: f64 = 0.5;
/// Largest norm (exclusive) of an input quaternion that is normalised rather than refused.
pub const QUAT_NORM_MAX: f64 = 1.5;

/// Quaternion from `[x, y, z, w]` (scalar last), normalised; `None` if not finite or its norm is
/// outside ([`QUAT_NORM_MIN`], [`QUAT_NORM_MAX`]) (a zero, a scale factor, a wrong column).
pub fn quat_from_xyzw(q: [f64; 4]) -> Option<Quat> {
    if !q.iter().all(|v| v.is_finite()) {
        return None;
    }
    let raw = nalgebra::Quaternion::new(q[3], q[0], q[1], q[2]);
    let n = raw.norm();
    if !(n > QUAT_NORM_MIN && n < QUAT_NORM_MAX) {
        return None;
    }
    Some(Quat::from_quaternion(raw))
}

/// `[x, y, z, w]` (scalar last) of a unit quaternion.
pub fn quat_to_xyzw(q: &Quat) -> [f64; 4] {
    let c = q.quaternion().coords; // nalgebra stores (i, j, k, w)
    [c[0], c[1], c[2], c[3]]
}

/// The bits of `v` mapped so that unsigned order is the order of `f64::total_cmp` (sort keys
/// of floats as integers).
#[inline]
pub(crate) fn total_order_bits(v: f64) -> u64 {
    let b = v.to_bits();
    if b >> 63 == 1 {
        !b
    } else {
        b | (1 << 63)
    }
}
