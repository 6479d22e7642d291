//! Star catalog in the core (paper 2.1, eq. 3) with a sky index, so that a field-of-view query
//! costs the same whatever the catalog size.
//!
//! OWNER: identification.
//!
//! The ground segment propagates proper motion to the sequence epoch and cuts the magnitude; the
//! core receives RA, Dec (radians), magnitude and catalog id arrays and applies eq. 3 with the
//! standard convention `(cos d cos a, cos d sin a, sin d)` (the paper prints sin and cos of RA
//! swapped, a typo).

use crate::Vec3;

/// Catalog errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// The arrays have different lengths.
    LengthMismatch { ra: usize, dec: usize, mag: usize, id: usize },
    /// A value is not finite or out of range.
    InvalidStar { index: usize, field: &'static str, value: f64 },
    /// No stars.
    Empty,
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::LengthMismatch { ra, dec, mag, id } => {
                write!(f, "array lengths differ: ra {ra}, dec {dec}, mag {mag}, id {id}")
            }
            Error::InvalidStar { index, field, value } => write!(f, "star {index}: invalid {field} = {value}"),
            Error::Empty => write!(f, "the catalog has no stars"),
        }
    }
}

/// Star direction of eq. 3 (standard convention), J2000 unit vector.
pub fn radec_to_unit(ra_rad: f64, dec_rad: f64) -> Vec3 {
    let (sa, ca) = ra_rad.sin_cos();
    let (sd, cd) = dec_rad.sin_cos();
    Vec3::new(cd * ca, cd * sa, sd)
}

/// Catalog of unit directions with a sky index.
#[derive(Debug, Clone)]
pub struct StarCatalog {
    // unit vectors, magnitudes, ids, index cells...
}

impl StarCatalog {
    /// Build from arrays (radians, magnitudes, catalog ids such as HIP numbers).
    pub fn new(ra_rad: &[f64], dec_rad: &[f64], mag: &[f64], id: &[u32]) -> Result<Self, Error> {
        todo!()
    }
    /// Number of stars.
    pub fn len(&self) -> usize {
        todo!()
    }
    /// True when empty (never, after `new`).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Unit J2000 direction of star `i`.
    pub fn los_j2000(&self, i: u32) -> Vec3 {
        todo!()
    }
    /// Magnitude of star `i`.
    pub fn mag(&self, i: u32) -> f64 {
        todo!()
    }
    /// Catalog id (HIP) of star `i`.
    pub fn id(&self, i: u32) -> u32 {
        todo!()
    }
    /// Stars within `half_angle_rad` of `axis_j2000` with magnitude <= `mag_limit`, pushed into
    /// `out` (cleared first) up to its capacity; returns `false` if some did not fit.
    pub fn query_cone(&self, axis_j2000: &Vec3, half_angle_rad: f64, mag_limit: f64, out: &mut Vec<u32>) -> bool {
        todo!()
    }
}
