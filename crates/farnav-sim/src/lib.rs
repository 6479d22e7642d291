//! Fast detector rendering for the farnav simulator.
//!
//! The same model as `python/farnav/simulate/render.py`, which stays the reference its tests
//! compare against: sources drawn as pixel-integrated Gaussian stamps sampled along their motion
//! (and over a defocus pillbox), then the readout: Poisson photon noise of the sources, Gaussian
//! shot and read noise of the smooth background, bias, hot pixels, cosmic-ray streaks,
//! quantisation and saturation. Given the same inputs the noiseless stamps agree with the
//! reference to 1e-9 of their flux (`erf` is tabulated); the noise is drawn from its own generator (xoshiro, seeded by the
//! caller), so images agree in distribution, not in bytes.
//!
//! Images are row-major `f64` (signal, DN) or `u16` (frames), rows = y, pixel centres at integers.

#![forbid(unsafe_code)]
// `!(x > 0.0)` is meant: it also refuses NaN.
#![allow(clippy::neg_cmp_op_on_partial_ord)]

pub mod canvas;
pub mod detector;
pub mod stamps;

pub use canvas::Canvas;
pub use detector::{read_out, CosmicRays, Readout};
pub use stamps::{draw_stamps, Source};

/// Bad arguments of a rendering call.
#[derive(Debug, Clone, PartialEq)]
pub enum SimError {
    /// An image buffer whose length is not width x height.
    ImageSize { expected: usize, got: usize },
    /// A per-pixel map or per-source array of the wrong length.
    Length { what: &'static str, expected: usize, got: usize },
    /// A parameter outside its domain (e.g. sigma <= 0).
    Parameter { what: &'static str, value: f64 },
}

impl std::fmt::Display for SimError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            SimError::ImageSize { expected, got } => {
                write!(f, "image has {got} pixels, expected width x height = {expected}")
            }
            SimError::Length { what, expected, got } => {
                write!(f, "{what} has {got} values, expected {expected}")
            }
            SimError::Parameter { what, value } => write!(f, "{what} = {value} is out of range"),
        }
    }
}

impl std::error::Error for SimError {}
