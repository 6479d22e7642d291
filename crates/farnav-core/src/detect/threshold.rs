//! The hysteresis thresholds I1 (low) and I2 (high) of paper 2.1, per tile: `B + k sigma` at
//! the tile centre from the background (auto) or the configured constants (fixed), converted
//! once to keys in the pixel type so that the scan and the fill compare raw values. In: B and
//! sigma; out: the tiles' keys and the thresholds in [`DetectStats`]. Never allocates, never panics.

use super::{DetectStats, Detector, Pixel, ThresholdMode};

/// Thresholds of one tile in the pixel type's 32-bit code (see [`Pixel::first_above`]).
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct TileKeys {
    pub(super) lo: u32,
    pub(super) hi: u32,
    pub(super) lo_on: bool,
    /// For integer pixels (whose code is the value): `lo`, or above every value when the low
    /// threshold is off, so that the fill's test is one integer compare.
    pub(super) lo_int: u32,
    /// Both thresholds are below saturation: the tile can hold seeds (a seed is a cluster
    /// pixel too).
    pub(super) seed_on: bool,
    /// The key of the seed test ([`Pixel::seed_key`]) of `hi` with `seed_on`, else of no seeds;
    /// unused when a tile of the frame has none.
    pub(super) seed: u32,
}

impl Detector {
    /// Low and high thresholds per tile, converted once to the pixel type.
    pub(super) fn set_thresholds<T: Pixel>(&mut self, stats: &mut DetectStats) {
        let c = &self.config;
        let sat = self.saturation;
        let auto = c.threshold == ThresholdMode::Auto;
        // Intensity is clipped at 1: nothing is above a threshold at or beyond saturation.
        let key = |t: f64| if t < sat { T::first_above(t) } else { None };
        let n_tx = self.n_tx;
        // The bilinear interpolation of `mesh_bilinear` in two steps: along x once per mesh row
        // and tile column (the same products), then along y per tile.
        let by_rows = auto && self.local && self.mesh_at_tile_x.len() == self.n_my * n_tx;
        if by_rows {
            let n = self.n_mx;
            let at = |v: &[f64], i: usize, j: usize| v.get(j * n + i).copied().unwrap_or(0.0);
            for (j, out) in self.mesh_at_tile_x.chunks_exact_mut(n_tx).enumerate() {
                for (o, &(i0, i1, tx)) in out.iter_mut().zip(self.tile_ix.iter()) {
                    let x = |v: &[f64]| at(v, i0, j) * (1.0 - tx) + at(v, i1, j) * tx;
                    *o = (x(&self.cell_bg), x(&self.cell_sigma));
                }
            }
        }
        let mut keyed = true;
        for ty in 0..self.n_ty {
            for tx in 0..self.n_tx {
                let t = ty * self.n_tx + tx;
                let (lo, hi) = if auto {
                    let (b, s) = if by_rows {
                        let (j0, j1, fy) = self.tile_iy[ty];
                        let row = |j: usize| self.mesh_at_tile_x.get(j * n_tx + tx).copied().unwrap_or((0.0, 0.0));
                        let ((b0, s0), (b1, s1)) = (row(j0), row(j1));
                        (b0 * (1.0 - fy) + b1 * fy, s0 * (1.0 - fy) + s1 * fy)
                    } else if self.local {
                        self.mesh_bilinear(self.tile_ix[tx], self.tile_iy[ty])
                    } else {
                        (self.bg, self.sigma)
                    };
                    (b + c.k_low * s, b + c.k_high * s)
                } else {
                    (c.i1 * sat, c.i2 * sat)
                };
                let (klo, khi) = (key(lo), key(hi));
                let seed_on = klo.is_some() && khi.is_some();
                let seed = T::seed_key(khi.filter(|_| seed_on));
                keyed &= seed.is_some();
                self.tile_keys[t] = TileKeys {
                    lo: klo.map_or(0, |k| k.to_bits32()),
                    hi: khi.map_or(0, |k| k.to_bits32()),
                    lo_on: klo.is_some(),
                    lo_int: klo.map_or(u32::MAX, |k| k.to_bits32()),
                    seed_on,
                    seed: seed.map_or(0, |k| k.to_bits32()),
                };
            }
        }
        self.seed_keyed = keyed;
        if auto {
            stats.i1 = stats.background + c.k_low * stats.noise;
            stats.i2 = stats.background + c.k_high * stats.noise;
        } else {
            stats.i1 = c.i1;
            stats.i2 = c.i2;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::testutil::to_u16;
    use crate::detect::{DetectCapacity, DetectConfig, ImageView};
    use crate::testutil::Rng;

    #[test]
    fn test_tile_thresholds_by_mesh_rows_and_cluster_background_equal_the_bilinear_mesh() {
        let mut rng = Rng(31);
        // A 2-D gradient and a noise that varies, so that no two mesh cells are alike; odd sizes
        // leave partial tiles and cells at the ends.
        for &(w, h) in &[(752usize, 580usize), (301, 207)] {
            let img: Vec<f64> = (0..w * h)
                .map(|i| {
                    let (x, y) = ((i % w) as f64, (i / w) as f64);
                    100.0 + 0.3 * x + 0.2 * y + 0.001 * x * y + (3.0 + 0.01 * x) * rng.normal()
                })
                .collect();
            let img16 = to_u16(&img, 4095.0);
            let mut det = Detector::new(DetectConfig::default(), w, h, 4095.0, DetectCapacity::default()).unwrap();
            assert!(det.local);
            let mut out = Vec::new();
            det.detect(&ImageView::new(&img16, w, h, w).unwrap(), &mut out).unwrap();
            // The clusters' B alone is the B of the full interpolation, inside and beyond the centres.
            for k in 0..500 {
                let (x, y) = (rng.uniform() * (w + 40) as f64 - 20.0, rng.uniform() * (h + 40) as f64 - 20.0);
                assert_eq!(det.background_level_raw_at(x, y).to_bits(), det.background_raw_at(x, y).0.to_bits(), "{w}x{h} {k}");
            }
            let c = det.config.clone();
            for ty in 0..det.n_ty {
                for tx in 0..det.n_tx {
                    let (b, s) = det.mesh_bilinear(det.tile_ix[tx], det.tile_iy[ty]);
                    let key = |t: f64| if t < 4095.0 { u16::first_above(t).map(|k| k as u32) } else { None };
                    let (lo, hi) = (key(b + c.k_low * s), key(b + c.k_high * s));
                    let k = det.tile_keys[ty * det.n_tx + tx];
                    assert_eq!((k.lo, k.hi, k.lo_on), (lo.unwrap_or(0), hi.unwrap_or(0), lo.is_some()), "{w}x{h} tile {tx} {ty}");
                }
            }
        }
    }
}
