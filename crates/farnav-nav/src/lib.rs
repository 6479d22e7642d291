//! farnav-nav: angles-only relative navigation of a chaser to a non-cooperative target.
//!
//! The state is the target's quasi-nonsingular relative orbit elements (ROE) with respect to the
//! chaser, in metres (the chaser's semi-major axis times D'Amico's dimensionless elements):
//! `(da, dlambda, dex, dey, dix, diy)`. The design follows the angles-only navigation of
//! PRISMA/ARGON and AVANTI (D'Amico et al. 2013; Gaias, D'Amico, Ardaens 2014):
//!
//! | module | content |
//! |---|---|
//! | [`roe`] | chaser geometry, the ROE <-> RTN maps, the J2 state transitions (secular; numerical), Gauss impulses |
//! | [`filter`] | [`filter::NavFilter`]: extended Kalman filter on the ROE, gated line-of-sight updates |
//! | [`iod`] | initial relative orbit determination: a batch over the first orbits, scale from maneuvers |
//!
//! The measurement is the unit line of sight in J2000, rotated into the chaser's RTN frame
//! (`R = r/|r|, N = (r x v)/|r x v|, T = N x R`). Range is observable only through maneuvers of
//! known size, the curvature of the orbit and J2 (Woffinden and Geller 2009): the filter stays
//! consistent before it is, by generous along-track uncertainty and process noise.
//!
//! No file I/O, no allocation per update (every buffer sized at construction), loops bounded,
//! no panics on input: bad input is an [`Error`], a filter that cannot proceed reports a status.

#![forbid(unsafe_code)]
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod filter;
pub mod iod;
pub mod roe;

pub use filter::{Estimate, NavConfig, NavFilter, Status};
pub use roe::{ChaserGeometry, Roe};

/// 3-vector of f64.
pub type Vec3 = nalgebra::Vector3<f64>;
/// 6-vector of f64 (ROE, or a Cartesian relative state).
pub type Vec6 = nalgebra::Vector6<f64>;
/// 6 x 6 matrix of f64.
pub type Mat6 = nalgebra::Matrix6<f64>;
/// 3 x 3 matrix of f64.
pub type Mat3 = nalgebra::Matrix3<f64>;

/// Any error of the crate.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// A configuration value is out of range.
    Config { field: &'static str, reason: String },
    /// A per-call input (time, chaser state, line of sight, maneuver, prior) is invalid.
    Input { field: &'static str, reason: String },
    /// A configured capacity is too small for the request (never grown silently).
    Capacity { field: &'static str, reason: String },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Config { field, reason } => write!(f, "config field '{field}': {reason}"),
            Error::Input { field, reason } => write!(f, "input '{field}': {reason}"),
            Error::Capacity { field, reason } => write!(f, "capacity '{field}': {reason}"),
        }
    }
}

impl std::error::Error for Error {}

/// Result alias of the crate.
pub type Result<T> = core::result::Result<T, Error>;

pub(crate) fn input_err(field: &'static str, reason: impl Into<String>) -> Error {
    Error::Input { field, reason: reason.into() }
}

pub(crate) fn config_err(field: &'static str, reason: impl Into<String>) -> Error {
    Error::Config { field, reason: reason.into() }
}

pub(crate) fn finite3(v: &Vec3) -> bool {
    v.iter().all(|x| x.is_finite())
}
