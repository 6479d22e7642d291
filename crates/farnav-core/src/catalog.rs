//! Star catalog in the core (paper 2.1, eq. 3) with a sky index, so that a field-of-view query
//! costs the same whatever the catalog size.
//!
//! OWNER: identification.
//!
//! The ground segment propagates proper motion to the sequence epoch and cuts the magnitude; the
//! core receives RA, Dec (radians), magnitude and catalog id arrays and applies eq. 3 with the
//! standard convention `(cos d cos a, cos d sin a, sin d)` (the paper prints sin and cos of RA
//! swapped, a typo).
//!
//! Sky index: the unit sphere is cut into the 6 faces of a cube and each face into `n x n` cells
//! of equal angle (the face coordinate `u = x / z` of a face is mapped through `atan`, so every
//! cell spans the same `90 / n` degrees along both face axes). Each cell lists its stars sorted by
//! magnitude (brightest first), so a query with a magnitude limit stops at the first star of a
//! cell that is too faint. A cone query bounds the cone on each face it can touch (the extreme
//! face coordinates of a cone are where a great circle `u = const` is tangent to it, a quadratic
//! in `u`), and within that box visits only cells whose bounding circle meets the cone. The work
//! of a query is therefore bounded by the stars brighter than the limit in the touched cells (plus
//! one per cell), whatever the number of fainter stars in the catalog.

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

/// Default number of index cells along each axis of a cube face (3.75 degree cells).
pub const DEFAULT_CELLS_PER_FACE: usize = 24;

/// Largest accepted `cells_per_face` (keeps the index below a few MB).
pub const MAX_CELLS_PER_FACE: usize = 256;

/// Work done by one cone query, for tests and benchmarks.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct QueryStats {
    /// Cells whose star lists were read.
    pub cells_visited: u32,
    /// Stars whose direction or magnitude was looked at.
    pub stars_examined: u32,
    /// Stars pushed into the output.
    pub stars_found: u32,
    /// Some stars did not fit into the output.
    pub overflow: bool,
}

/// Face axes `(e_u, e_v, e_n)`: a direction `p` on face `f` has face coordinates
/// `u = p.e_u / p.e_n`, `v = p.e_v / p.e_n` in [-1, 1]. Faces: +x, -x, +y, -y, +z, -z.
const FACE_AXES: [[[f64; 3]; 3]; 6] = [
    [[0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [1.0, 0.0, 0.0]],
    [[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]],
    [[-1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 1.0, 0.0]],
    [[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]],
    [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
    [[-1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, -1.0]],
];

/// Angular radius of a cube face seen from the centre of the sphere: acos(1/sqrt(3)), radians.
const FACE_RADIUS_RAD: f64 = 0.955_316_618_124_509_3;

#[inline]
fn axis(face: usize, k: usize) -> Vec3 {
    let a = FACE_AXES[face][k];
    Vec3::new(a[0], a[1], a[2])
}

/// Face of a unit direction: the axis of largest absolute component.
fn face_of(p: &Vec3) -> usize {
    let (ax, ay, az) = (p.x.abs(), p.y.abs(), p.z.abs());
    if ax >= ay && ax >= az {
        if p.x >= 0.0 {
            0
        } else {
            1
        }
    } else if ay >= az {
        if p.y >= 0.0 {
            2
        } else {
            3
        }
    } else if p.z >= 0.0 {
        4
    } else {
        5
    }
}

/// What a field-of-view query and star identification read of one star, stored in index order
/// ([`StarCatalog::cell_stars`]) so that the stars of a field are a few contiguous runs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CellStar {
    /// Unit J2000 direction.
    pub los: Vec3,
    /// Magnitude.
    pub mag: f64,
    /// Catalog (input-order) index.
    pub star: u32,
    /// Brightness rank ([`StarCatalog::rank`]).
    pub rank: u32,
}

/// What a cone query reads of one index cell, in one record (one cache line or two per cell
/// instead of one in each of several arrays).
#[derive(Debug, Clone, Copy, PartialEq)]
struct IndexCell {
    /// Unit centre.
    centre: Vec3,
    /// cos r, sin r and r of the angular radius r about the centre, radians.
    cos_r: f64,
    sin_r: f64,
    r: f64,
    /// The cell's stars are `cells[start..end]`.
    start: u32,
    end: u32,
}

/// Catalog of unit directions with a sky index.
#[derive(Debug, Clone)]
pub struct StarCatalog {
    /// Unit J2000 directions, input order.
    los: Vec<Vec3>,
    /// Magnitudes, input order.
    mag: Vec<f64>,
    /// Catalog ids, input order.
    id: Vec<u32>,
    /// Cells per face axis.
    n: usize,
    /// The `6 n^2` index cells.
    index: Vec<IndexCell>,
    /// The stars grouped by cell, each cell sorted by (magnitude, index), i.e. by rank.
    cells: Vec<CellStar>,
    /// Brightness rank of each star: its position in the (magnitude in `f64::total_cmp` order,
    /// index) order of the whole catalog.
    rank: Vec<u32>,
    /// Star index of each rank (the inverse of `rank`).
    by_rank: Vec<u32>,
}

impl StarCatalog {
    /// Build from arrays (radians, magnitudes, catalog ids such as HIP numbers).
    pub fn new(ra_rad: &[f64], dec_rad: &[f64], mag: &[f64], id: &[u32]) -> Result<Self, Error> {
        Self::with_cells_per_face(ra_rad, dec_rad, mag, id, DEFAULT_CELLS_PER_FACE)
    }

    /// As [`StarCatalog::new`] with `cells_per_face` index cells along each axis of a cube face
    /// (1 ..= [`MAX_CELLS_PER_FACE`]; values outside are clamped).
    pub fn with_cells_per_face(
        ra_rad: &[f64],
        dec_rad: &[f64],
        mag: &[f64],
        id: &[u32],
        cells_per_face: usize,
    ) -> Result<Self, Error> {
        let n_stars = ra_rad.len();
        if dec_rad.len() != n_stars || mag.len() != n_stars || id.len() != n_stars {
            return Err(Error::LengthMismatch { ra: ra_rad.len(), dec: dec_rad.len(), mag: mag.len(), id: id.len() });
        }
        if n_stars == 0 {
            return Err(Error::Empty);
        }
        if n_stars > u32::MAX as usize - 1 {
            return Err(Error::InvalidStar { index: u32::MAX as usize, field: "count", value: n_stars as f64 });
        }
        for i in 0..n_stars {
            if !ra_rad[i].is_finite() {
                return Err(Error::InvalidStar { index: i, field: "ra_rad", value: ra_rad[i] });
            }
            // A tiny tolerance admits poles computed in f64 from degrees.
            if !dec_rad[i].is_finite() || dec_rad[i].abs() > core::f64::consts::FRAC_PI_2 + 1e-12 {
                return Err(Error::InvalidStar { index: i, field: "dec_rad", value: dec_rad[i] });
            }
            if !mag[i].is_finite() {
                return Err(Error::InvalidStar { index: i, field: "mag", value: mag[i] });
            }
        }
        let n = cells_per_face.clamp(1, MAX_CELLS_PER_FACE);
        let n_cells = 6 * n * n;

        let los: Vec<Vec3> = (0..n_stars).map(|i| radec_to_unit(ra_rad[i], dec_rad[i])).collect();
        let cell_of: Vec<u32> = los.iter().map(|p| cell_index(n, p) as u32).collect();

        // Counting sort by cell, then by magnitude within each cell.
        let mut cell_start = vec![0u32; n_cells + 1];
        for &c in &cell_of {
            cell_start[c as usize + 1] += 1;
        }
        for c in 0..n_cells {
            cell_start[c + 1] += cell_start[c];
        }
        let mut fill: Vec<u32> = cell_start[..n_cells].to_vec();
        let mut cell_star = vec![0u32; n_stars];
        for (i, &c) in cell_of.iter().enumerate() {
            let slot = &mut fill[c as usize];
            cell_star[*slot as usize] = i as u32;
            *slot += 1;
        }
        for c in 0..n_cells {
            let (a, b) = (cell_start[c] as usize, cell_start[c + 1] as usize);
            cell_star[a..b].sort_unstable_by(|&p, &q| mag[p as usize].total_cmp(&mag[q as usize]).then(p.cmp(&q)));
        }

        let mut index = Vec::with_capacity(n_cells);
        for face in 0..6 {
            for iv in 0..n {
                for iu in 0..n {
                    let centre = face_point(face, n, iu as f64 + 0.5, iv as f64 + 0.5);
                    // The farthest point of a small convex spherical cell from its centre is a
                    // corner; edge midpoints are included as a cheap safety margin.
                    let mut cos_min: f64 = 1.0;
                    for (du, dv) in [(0.0, 0.0), (1.0, 0.0), (0.0, 1.0), (1.0, 1.0), (0.5, 0.0), (0.0, 0.5), (1.0, 0.5), (0.5, 1.0)] {
                        let p = face_point(face, n, iu as f64 + du, iv as f64 + dv);
                        cos_min = cos_min.min(centre.dot(&p));
                    }
                    let r = cos_min.clamp(-1.0, 1.0).acos() + 1e-9;
                    let c = index.len();
                    index.push(IndexCell {
                        centre,
                        cos_r: r.cos(),
                        sin_r: r.sin(),
                        r,
                        start: cell_start[c],
                        end: cell_start[c + 1],
                    });
                }
            }
        }

        let mut by_rank: Vec<u32> = (0..n_stars as u32).collect();
        by_rank.sort_unstable_by(|&p, &q| mag[p as usize].total_cmp(&mag[q as usize]).then(p.cmp(&q)));
        let mut rank = vec![0u32; n_stars];
        for (r, &i) in by_rank.iter().enumerate() {
            rank[i as usize] = r as u32;
        }
        let cells: Vec<CellStar> = cell_star
            .iter()
            .map(|&i| CellStar { los: los[i as usize], mag: mag[i as usize], star: i, rank: rank[i as usize] })
            .collect();

        Ok(Self {
            los,
            mag: mag.to_vec(),
            id: id.to_vec(),
            n,
            index,
            cells,
            rank,
            by_rank,
        })
    }

    /// Number of stars.
    pub fn len(&self) -> usize {
        self.los.len()
    }
    /// True when empty (never, after `new`).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Unit J2000 direction of star `i` (eq. 3); the zero vector if `i` is out of range.
    pub fn los_j2000(&self, i: u32) -> Vec3 {
        self.los.get(i as usize).copied().unwrap_or_else(Vec3::zeros)
    }
    /// Magnitude of star `i`; NaN if `i` is out of range.
    pub fn mag(&self, i: u32) -> f64 {
        self.mag.get(i as usize).copied().unwrap_or(f64::NAN)
    }
    /// Catalog id (HIP) of star `i`; 0 if `i` is out of range.
    pub fn id(&self, i: u32) -> u32 {
        self.id.get(i as usize).copied().unwrap_or(0)
    }
    /// Brightness rank of star `i`: its position when the catalog is sorted by magnitude
    /// (`f64::total_cmp` order), then index; `u32::MAX` if `i` is out of range. Ordering stars by
    /// rank orders them by (magnitude, index).
    pub fn rank(&self, i: u32) -> u32 {
        self.rank.get(i as usize).copied().unwrap_or(u32::MAX)
    }
    /// Star index of brightness rank `r` (the inverse of [`StarCatalog::rank`]); `u32::MAX` if
    /// `r` is out of range.
    pub fn star_of_rank(&self, r: u32) -> u32 {
        self.by_rank.get(r as usize).copied().unwrap_or(u32::MAX)
    }
    /// Index cells along each axis of a cube face.
    pub fn cells_per_face(&self) -> usize {
        self.n
    }

    /// The stars in index order: grouped by index cell, by (magnitude, index) within a cell.
    /// [`StarCatalog::query_cone_positions`] gives positions into this slice.
    pub fn cell_stars(&self) -> &[CellStar] {
        &self.cells
    }

    /// Stars within `half_angle_rad` of `axis_j2000` with magnitude <= `mag_limit`, pushed into
    /// `out` (cleared first) up to its capacity; returns `false` if some did not fit.
    ///
    /// The order is by index cell, and by magnitude within a cell. A non-finite or zero axis, or
    /// a negative or NaN half-angle, selects no star.
    pub fn query_cone(&self, axis_j2000: &Vec3, half_angle_rad: f64, mag_limit: f64, out: &mut Vec<u32>) -> bool {
        !self.query_cone_stats(axis_j2000, half_angle_rad, mag_limit, out).overflow
    }

    /// [`StarCatalog::query_cone`] that also reports the work done.
    pub fn query_cone_stats(&self, axis_j2000: &Vec3, half_angle_rad: f64, mag_limit: f64, out: &mut Vec<u32>) -> QueryStats {
        self.cone(axis_j2000, half_angle_rad, mag_limit, out, false)
    }

    /// [`StarCatalog::query_cone`] giving the stars' positions in [`StarCatalog::cell_stars`]
    /// instead of their catalog indices (same stars, same order): their data is then read from
    /// a few contiguous runs.
    pub fn query_cone_positions(&self, axis_j2000: &Vec3, half_angle_rad: f64, mag_limit: f64, out: &mut Vec<u32>) -> bool {
        !self.cone(axis_j2000, half_angle_rad, mag_limit, out, true).overflow
    }

    /// The cone query; `out` receives positions in `cells` when `positions`, catalog indices
    /// otherwise.
    fn cone(&self, axis_j2000: &Vec3, half_angle_rad: f64, mag_limit: f64, out: &mut Vec<u32>, positions: bool) -> QueryStats {
        out.clear();
        let cap = out.capacity();
        self.for_each_in_cone(axis_j2000, half_angle_rad, mag_limit, cap, |k, s| out.push(if positions { k } else { s.star }))
    }

    /// The stars of [`StarCatalog::query_cone`], in the same order, passed to `visit` with their
    /// position in [`StarCatalog::cell_stars`] instead of being stored: at most `max_stars` of
    /// them (`overflow` reports the rest). Lets a caller use each star's record while it is being
    /// read.
    pub fn for_each_in_cone(
        &self,
        axis_j2000: &Vec3,
        half_angle_rad: f64,
        mag_limit: f64,
        max_stars: usize,
        mut visit: impl FnMut(u32, &CellStar),
    ) -> QueryStats {
        let mut stats = QueryStats::default();
        let norm = axis_j2000.norm();
        if !(norm.is_finite() && norm > 1e-12 && half_angle_rad >= 0.0) || mag_limit.is_nan() {
            return stats;
        }
        let a = axis_j2000 / norm;
        let theta = half_angle_rad.min(core::f64::consts::PI);
        let (sin_t, cos_t) = theta.sin_cos();
        let n = self.n;
        let mut found = 0usize;

        for face in 0..6 {
            let e_u = axis(face, 0);
            let e_v = axis(face, 1);
            let e_n = axis(face, 2);
            let a_n = a.dot(&e_n);
            if theta + FACE_RADIUS_RAD < core::f64::consts::PI && a_n < (theta + FACE_RADIUS_RAD).cos() {
                continue;
            }
            let (iu0, iu1, iv0, iv1) = if theta < core::f64::consts::FRAC_PI_2 {
                let (iu0, iu1) = cone_cell_range(n, a.dot(&e_u), a_n, sin_t);
                let (iv0, iv1) = cone_cell_range(n, a.dot(&e_v), a_n, sin_t);
                (iu0, iu1, iv0, iv1)
            } else {
                (0, n - 1, 0, n - 1)
            };
            for iv in iv0..=iv1 {
                for iu in iu0..=iu1 {
                    let c = (face * n + iv) * n + iu;
                    let Some(cell) = self.index.get(c) else { continue };
                    // angle(a, centre) <= theta + r, with cos(theta + r) expanded.
                    if theta + cell.r < core::f64::consts::PI {
                        let cos_tr = cos_t * cell.cos_r - sin_t * cell.sin_r;
                        if a.dot(&cell.centre) < cos_tr {
                            continue;
                        }
                    }
                    stats.cells_visited += 1;
                    let (s0, s1) = (cell.start as usize, cell.end as usize);
                    for (k, s) in self.cells[s0..s1].iter().enumerate() {
                        stats.stars_examined += 1;
                        if s.mag > mag_limit {
                            break;
                        }
                        if a.dot(&s.los) >= cos_t {
                            if found < max_stars {
                                found += 1;
                                visit((s0 + k) as u32, s);
                            } else {
                                stats.overflow = true;
                            }
                        }
                    }
                }
            }
        }
        stats.stars_found = found as u32;
        stats
    }
}

/// Face-angle of a face coordinate, mapped to a cell coordinate in [0, n].
#[inline]
fn u_to_cell(n: usize, u: f64) -> f64 {
    (u.atan() + core::f64::consts::FRAC_PI_4) / core::f64::consts::FRAC_PI_2 * n as f64
}

/// Cell (clamped to the face) of a face coordinate.
#[inline]
fn u_to_index(n: usize, u: f64) -> usize {
    let c = u_to_cell(n, u).floor();
    if c.is_nan() || c < 0.0 {
        0
    } else {
        (c as usize).min(n - 1)
    }
}

/// Unit direction at cell coordinates (cu, cv) in [0, n] of a face.
fn face_point(face: usize, n: usize, cu: f64, cv: f64) -> Vec3 {
    let to_u = |c: f64| (c / n as f64 * core::f64::consts::FRAC_PI_2 - core::f64::consts::FRAC_PI_4).tan();
    let p = axis(face, 2) + axis(face, 0) * to_u(cu) + axis(face, 1) * to_u(cv);
    p.normalize()
}

/// Index cell of a unit direction.
fn cell_index(n: usize, p: &Vec3) -> usize {
    let face = face_of(p);
    let pn = p.dot(&axis(face, 2));
    let u = p.dot(&axis(face, 0)) / pn;
    let v = p.dot(&axis(face, 1)) / pn;
    (face * n + u_to_index(n, v)) * n + u_to_index(n, u)
}

/// Inclusive range of cell indices along one face axis that the cone can touch.
///
/// The great circle of constant face coordinate `u` has the normal `e_u - u e_n`; it meets the
/// cone of axis `a` and half-angle theta when `|a.e_u - u a.e_n| <= sin(theta) sqrt(1 + u^2)`,
/// that is `(a_n^2 - s^2) u^2 - 2 a_u a_n u + a_u^2 - s^2 <= 0` (theta < 90 deg). When the cone lies inside the
/// face's hemisphere (`a_n > s`) this is the interval between the two roots; otherwise the whole
/// face is kept and the per-cell test does the culling.
fn cone_cell_range(n: usize, a_u: f64, a_n: f64, s: f64) -> (usize, usize) {
    let qa = a_n * a_n - s * s;
    if !(a_n > s) || qa <= 1e-12 {
        return (0, n - 1);
    }
    let half_b = -a_u * a_n;
    let qc = a_u * a_u - s * s;
    let disc = half_b * half_b - qa * qc;
    if disc < 0.0 {
        // Cannot happen for a_n > s (the axis itself gives a point inside); be conservative.
        return (0, n - 1);
    }
    let root = disc.sqrt();
    let u_lo = (-half_b - root) / qa - 1e-9;
    let u_hi = (-half_b + root) / qa + 1e-9;
    if u_hi < -1.0 || u_lo > 1.0 {
        // The cone misses this face along this axis; an empty range is expressed by the caller's
        // cell test, so return the nearest edge cell only.
        let edge = if u_hi < -1.0 { 0 } else { n - 1 };
        return (edge, edge);
    }
    (u_to_index(n, u_lo.max(-1.0)), u_to_index(n, u_hi.min(1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Deterministic generator for tests (64-bit LCG, top 53 bits).
    struct Lcg(u64);
    impl Lcg {
        fn next_f64(&mut self) -> f64 {
            self.0 = self.0.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            (self.0 >> 11) as f64 / (1u64 << 53) as f64
        }
    }

    /// Uniform sky with a steep magnitude distribution (counts grow ~x2.8 per magnitude).
    fn random_sky(n: usize, mag_max: f64, seed: u64) -> (Vec<f64>, Vec<f64>, Vec<f64>, Vec<u32>) {
        let mut rng = Lcg(seed);
        let mut ra = Vec::new();
        let mut dec = Vec::new();
        let mut mag = Vec::new();
        for _ in 0..n {
            ra.push(rng.next_f64() * 2.0 * core::f64::consts::PI);
            dec.push((2.0 * rng.next_f64() - 1.0).asin());
            // N(<m) ~ 10^(0.45 m): m = m_max + log10(u) / 0.45.
            mag.push(mag_max + (rng.next_f64().max(1e-12)).log10() / 0.45);
        }
        let id = (1..=n as u32).collect();
        (ra, dec, mag, id)
    }

    fn brute(cat: &StarCatalog, axis: &Vec3, theta: f64, mag_limit: f64) -> Vec<u32> {
        let a = axis.normalize();
        let mut v: Vec<u32> = (0..cat.len() as u32)
            .filter(|&i| cat.mag(i) <= mag_limit && a.dot(&cat.los_j2000(i)) >= theta.min(core::f64::consts::PI).cos())
            .collect();
        v.sort_unstable();
        v
    }

    #[test]
    fn test_radec_to_unit_standard_convention() {
        let p = radec_to_unit(core::f64::consts::FRAC_PI_2, 0.0);
        assert!((p - Vec3::new(0.0, 1.0, 0.0)).norm() < 1e-15, "RA 90 deg is +y, not +x (eq. 3 typo)");
        let p = radec_to_unit(0.3, 0.4);
        assert!((p - Vec3::new(0.4f64.cos() * 0.3f64.cos(), 0.4f64.cos() * 0.3f64.sin(), 0.4f64.sin())).norm() < 1e-15);
        assert!((radec_to_unit(1.0, core::f64::consts::FRAC_PI_2) - Vec3::z()).norm() < 1e-15);
    }

    #[test]
    fn test_query_cone_equals_brute_force_on_random_catalog() {
        let (ra, dec, mag, id) = random_sky(20_000, 8.0, 7);
        let cat = StarCatalog::new(&ra, &dec, &mag, &id).unwrap();
        let mut rng = Lcg(99);
        let mut out = Vec::with_capacity(20_000);
        for trial in 0..200 {
            // Random axes, plus axes on cube edges and corners where faces meet.
            let axis = match trial {
                0 => Vec3::new(1.0, 1.0, 1.0),
                1 => Vec3::new(1.0, 1.0, 0.0),
                2 => Vec3::new(0.0, 0.0, -1.0),
                3 => Vec3::new(-1.0, 1e-9, 1.0),
                _ => Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5),
            };
            let theta = [0.01, 0.1, 0.2, 0.35, 0.8, 1.7, 3.2][trial % 7];
            let mag_limit = 5.0 + 3.5 * rng.next_f64();
            assert!(cat.query_cone(&axis, theta, mag_limit, &mut out));
            let mut got = out.clone();
            got.sort_unstable();
            let want = brute(&cat, &axis, theta, mag_limit);
            assert!(got == want, "trial {trial} theta {theta}: {} found, {} expected", got.len(), want.len());
        }
    }

    #[test]
    fn test_query_positions_give_the_same_stars_in_the_same_order() {
        let (ra, dec, mag, id) = random_sky(5_000, 8.0, 13);
        let cat = StarCatalog::new(&ra, &dec, &mag, &id).unwrap();
        let cells = cat.cell_stars();
        assert_eq!(cells.len(), cat.len());
        let mut seen = vec![false; cat.len()];
        for s in cells {
            assert!(!seen[s.star as usize], "each star once");
            seen[s.star as usize] = true;
            assert_eq!(s.los, cat.los_j2000(s.star));
            assert_eq!(s.mag.to_bits(), cat.mag(s.star).to_bits());
            assert_eq!(s.rank, cat.rank(s.star));
        }
        let mut rng = Lcg(21);
        let (mut by_index, mut by_pos) = (Vec::with_capacity(600), Vec::with_capacity(600));
        for _ in 0..50 {
            let axis = Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5);
            let theta = 0.05 + 0.4 * rng.next_f64();
            let a = cat.query_cone(&axis, theta, 7.5, &mut by_index);
            let b = cat.query_cone_positions(&axis, theta, 7.5, &mut by_pos);
            assert_eq!(a, b);
            let mapped: Vec<u32> = by_pos.iter().map(|&k| cells[k as usize].star).collect();
            assert_eq!(mapped, by_index);
        }
    }

    #[test]
    fn test_query_cone_reports_overflow_and_fills_capacity() {
        let (ra, dec, mag, id) = random_sky(5_000, 8.0, 3);
        let cat = StarCatalog::new(&ra, &dec, &mag, &id).unwrap();
        let axis = Vec3::new(0.2, -0.5, 0.8);
        let all = brute(&cat, &axis, 0.3, 8.0);
        assert!(all.len() > 10);
        let mut out = Vec::with_capacity(10);
        assert!(!cat.query_cone(&axis, 0.3, 8.0, &mut out));
        assert_eq!(out.len(), 10);
        assert_eq!(out.capacity(), 10, "the query must not grow the buffer");
        assert!(out.iter().all(|i| all.contains(i)));
    }

    #[test]
    fn test_query_cost_bounded_by_bright_stars_in_touched_cells() {
        // The same sky (same seed, same positions of the bright stars) as a 6 mag and as a 9 mag
        // catalog: the 9 mag catalog has ~22x more stars, the 6 mag query must cost the same.
        let (ra, dec, mag9, id) = random_sky(60_000, 9.0, 11);
        let keep: Vec<usize> = (0..mag9.len()).filter(|&i| mag9[i] <= 6.0).collect();
        let pick = |v: &[f64]| keep.iter().map(|&i| v[i]).collect::<Vec<f64>>();
        let id6: Vec<u32> = keep.iter().map(|&i| id[i]).collect();
        let cat9 = StarCatalog::new(&ra, &dec, &mag9, &id).unwrap();
        let cat6 = StarCatalog::new(&pick(&ra), &pick(&dec), &pick(&mag9), &id6).unwrap();
        assert!(cat9.len() > 15 * cat6.len());
        let mut out6 = Vec::with_capacity(4096);
        let mut out9 = Vec::with_capacity(4096);
        let mut rng = Lcg(5);
        for _ in 0..100 {
            let axis = Vec3::new(rng.next_f64() - 0.5, rng.next_f64() - 0.5, rng.next_f64() - 0.5);
            let theta = 0.2; // ~ the VBS half diagonal
            let s6 = cat6.query_cone_stats(&axis, theta, 6.0, &mut out6);
            let s9 = cat9.query_cone_stats(&axis, theta, 6.0, &mut out9);
            let mut a: Vec<u32> = out6.iter().map(|&i| cat6.id(i)).collect();
            let mut b: Vec<u32> = out9.iter().map(|&i| cat9.id(i)).collect();
            a.sort_unstable();
            b.sort_unstable();
            assert!(a == b, "{} vs {} stars", a.len(), b.len());
            assert_eq!(s6.cells_visited, s9.cells_visited);
            // Each visited cell reads its bright stars plus at most one too faint.
            assert!(s9.stars_examined <= s6.stars_examined + s9.cells_visited, "{s6:?} {s9:?}");
            // And the touched cells are few: a 0.2 rad cone covers ~0.13 sr, a cell ~4e-3 sr.
            assert!(s9.cells_visited < 120, "{s9:?}");
        }
    }

    #[test]
    fn test_new_rejects_bad_arrays() {
        assert_eq!(
            StarCatalog::new(&[0.0], &[0.0, 0.1], &[1.0], &[1]).unwrap_err(),
            Error::LengthMismatch { ra: 1, dec: 2, mag: 1, id: 1 }
        );
        assert_eq!(StarCatalog::new(&[], &[], &[], &[]).unwrap_err(), Error::Empty);
        match StarCatalog::new(&[0.0, f64::NAN], &[0.0, 0.0], &[1.0, 1.0], &[1, 2]).unwrap_err() {
            Error::InvalidStar { index: 1, field: "ra_rad", .. } => {}
            e => panic!("{e:?}"),
        }
        match StarCatalog::new(&[0.0], &[1.6], &[1.0], &[1]).unwrap_err() {
            Error::InvalidStar { index: 0, field: "dec_rad", .. } => {}
            e => panic!("{e:?}"),
        }
        match StarCatalog::new(&[0.0], &[0.0], &[f64::INFINITY], &[1]).unwrap_err() {
            Error::InvalidStar { index: 0, field: "mag", .. } => {}
            e => panic!("{e:?}"),
        }
    }

    #[test]
    fn test_accessors_and_bad_queries() {
        let cat = StarCatalog::new(&[0.5, 2.0], &[0.1, -core::f64::consts::FRAC_PI_2], &[3.0, 4.0], &[17, 42]).unwrap();
        assert_eq!(cat.len(), 2);
        assert!(!cat.is_empty());
        assert_eq!(cat.id(1), 42);
        assert_eq!(cat.mag(0), 3.0);
        assert!((cat.los_j2000(0) - radec_to_unit(0.5, 0.1)).norm() < 1e-15);
        assert_eq!(cat.id(5), 0);
        assert!(cat.mag(5).is_nan());
        let mut out = Vec::with_capacity(4);
        assert!(cat.query_cone(&Vec3::new(0.0, 0.0, -1.0), 0.01, 10.0, &mut out));
        assert_eq!(out, vec![1], "south pole star");
        assert!(cat.query_cone(&Vec3::new(0.0, 0.0, -1.0), 0.01, 3.5, &mut out));
        assert!(out.is_empty(), "magnitude cut");
        for (axis, theta) in [(Vec3::zeros(), 0.1), (Vec3::new(f64::NAN, 0.0, 1.0), 0.1), (Vec3::z(), f64::NAN), (Vec3::z(), -1.0)] {
            out.push(7);
            assert!(cat.query_cone(&axis, theta, 10.0, &mut out));
            assert!(out.is_empty());
        }
    }

    #[test]
    fn test_rank_orders_by_magnitude_then_index() {
        let (ra, dec, mut mag, id) = random_sky(500, 8.0, 11);
        // Ties, to exercise the index order.
        for k in (0..500).step_by(7) {
            mag[k] = 5.0;
        }
        let cat = StarCatalog::new(&ra, &dec, &mag, &id).unwrap();
        let mut order: Vec<u32> = (0..500).collect();
        order.sort_by(|&p, &q| mag[p as usize].total_cmp(&mag[q as usize]).then(p.cmp(&q)));
        for (r, &i) in order.iter().enumerate() {
            assert_eq!(cat.rank(i), r as u32);
            assert_eq!(cat.star_of_rank(r as u32), i);
        }
        assert_eq!(cat.rank(500), u32::MAX);
        assert_eq!(cat.star_of_rank(500), u32::MAX);
    }
}
