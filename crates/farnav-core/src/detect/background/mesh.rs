//! The local mesh from the sampling grid, the general path for any data (paper 2.1, B and sigma
//! where the sky varies): per cell, bins a quarter of the pixel-to-pixel noise wide around the
//! global level, or exact selection. In: the grid; out: the cells' B and sigma, raw units. Never
//! allocates, never panics.

use super::global::SampleSummary;
use crate::detect::histogram::{hist_robust, select_median, selection_stats};
use crate::detect::{Detector, Pixel, CELL_BINS, MAD_TO_SIGMA};

/// Whole-count cell bins of integer samples: bin `(u - base) * m >> 24` in fixed point (see
/// `cell_stats`), or `u - base` with `UNIT` (bins of one count, `base` within i32 range), clamped
/// to the histogram's ends.
#[derive(Debug, Clone, Copy)]
pub(super) struct IntBins {
    pub(super) base: i64,
    pub(super) int_max: i64,
    pub(super) m: u64,
}

impl IntBins {
    #[inline(always)]
    pub(super) fn bin<const UNIT: bool>(&self, u: u32) -> usize {
        if UNIT {
            (u as i32 - self.base as i32).clamp(0, CELL_BINS as i32 - 1) as usize
        } else {
            let d = (u as i64 - self.base).clamp(0, self.int_max);
            ((d as u64 * self.m) >> 24).min(CELL_BINS as u64 - 1) as usize
        }
    }
}

/// Count a cell's integer samples (zeros excluded) into two histograms of CELL_BINS bins,
/// alternating, so that neighbours in the same bin do not wait on each other's increment;
/// returns the number counted.
#[inline(always)]
fn count_cell<const UNIT: bool>(cells: &[u32], counts: &mut [u32; CELL_BINS], counts_b: &mut [u32; CELL_BINS], bins: IntBins) -> usize {
    let mut fill = 0usize;
    let mut pairs = cells.chunks_exact(2);
    for p in &mut pairs {
        let (u, v) = (p[0], p[1]);
        counts[bins.bin::<UNIT>(u)] += (u != 0) as u32;
        counts_b[bins.bin::<UNIT>(v)] += (v != 0) as u32;
        fill += (u != 0) as usize + (v != 0) as usize;
    }
    for &u in pairs.remainder() {
        counts[bins.bin::<UNIT>(u)] += (u != 0) as u32;
        fill += (u != 0) as usize;
    }
    fill
}

impl Detector {
    /// Per-cell robust statistics from the grid samples: a histogram of each cell's samples in
    /// bins a quarter of the pixel noise wide (whole counts for integer data), centred on the
    /// global level; cells whose estimate reaches the histogram's ends use exact selection.
    pub(super) fn cell_stats<T: Pixel>(&mut self, s: &SampleSummary) {
        let integer = s.is_integer();
        let (bg, sigma) = (self.bg, self.sigma);
        let (n_sx, n_sy) = (self.n_sx, self.n_sy);
        let valid = |u: u32| -> Option<f32> {
            let v = T::from_bits32(u);
            let f = v.to_f32();
            if v.is_zero() || !f.is_finite() {
                None
            } else {
                Some(f)
            }
        };
        // Bin width from the pixel-to-pixel noise (differences of grid neighbours, every 8th pair
        // of every other row): the global sigma also holds the large-scale structure a mesh is
        // there to follow.
        let mut nd = 0;
        for i in (0..n_sy).step_by(2) {
            let row = &self.grid[i * n_sx..(i + 1) * n_sx];
            for j in (0..n_sx.saturating_sub(1)).step_by(8) {
                if let (Some(a), Some(b)) = (valid(row[j]), valid(row[j + 1])) {
                    if let Some(d) = self.work.get_mut(nd) {
                        *d = (b - a).abs();
                        nd += 1;
                    }
                }
            }
        }
        let noise = if nd >= 16 {
            MAD_TO_SIGMA * select_median(&mut self.work[..nd]) * core::f64::consts::FRAC_1_SQRT_2
        } else {
            sigma
        };
        let noise = if noise > 0.0 { noise } else { sigma };
        let w = if integer {
            (noise / 4.0).round().max(1.0)
        } else if noise > 0.0 {
            noise / 4.0
        } else {
            bg.abs().max(1.0) * 1e-6
        };
        let centre = if integer { bg.round() } else { bg };
        let e0 = centre - (CELL_BINS / 2) as f64 * w - if integer { 0.5 } else { 0.0 };
        let (e0f, inv_wf) = (e0 as f32, (1.0 / w) as f32);
        // Integer pixel types: the grid holds the values themselves, binned in integers. Bin b
        // holds base + b w ... base + b w + w - 1 (e0 = base - 0.5); m = ceil(2^24 / w) makes
        // (d m) >> 24 = floor(d / w) exact for d < 2^24 / w >= the 65536 possible values.
        let int_bins = T::IS_INTEGER && integer;
        let w_int = w as u64;
        let base_int = (e0 + 0.5) as i64;
        let m_int = (1u64 << 24).div_ceil(w_int.max(1));
        let int_max = (CELL_BINS as i64) * (w_int as i64);
        let unit_bins = w_int == 1 && (i32::MIN as i64 / 2..=i32::MAX as i64 / 2).contains(&base_int);
        let mut counts = [0u32; CELL_BINS];
        let mut counts_b = [0u32; CELL_BINS];
        for cy in 0..self.n_my {
            let (i0, i1) = (self.mesh_row_start[cy], self.mesh_row_start[cy + 1]);
            for cx in 0..self.n_mx {
                let c = cy * self.n_mx + cx;
                let (j0, j1) = (self.mesh_col_start[cx], self.mesh_col_start[cx + 1]);
                counts.fill(0);
                counts_b.fill(0);
                let mut fill = 0usize;
                for i in i0..i1 {
                    let cells = &self.grid[i * n_sx + j0..i * n_sx + j1];
                    if int_bins {
                        // Whole-count bins in fixed point: bin = (u - base) * m >> 24. Pairs of
                        // samples count into two histograms (merged below), so that neighbours in
                        // the same bin do not wait on each other's increment.
                        let bins = IntBins { base: base_int, int_max, m: m_int };
                        fill += if unit_bins {
                            count_cell::<true>(cells, &mut counts, &mut counts_b, bins)
                        } else {
                            count_cell::<false>(cells, &mut counts, &mut counts_b, bins)
                        };
                    } else {
                        for &u in cells {
                            if let Some(f) = valid(u) {
                                // The saturating cast truncates; offsets below the range go to bin 0.
                                let b = (((f - e0f) * inv_wf) as i32).clamp(0, CELL_BINS as i32 - 1) as usize;
                                counts[b] += 1;
                                fill += 1;
                            }
                        }
                    }
                }
                for (a, &b) in counts.iter_mut().zip(counts_b.iter()) {
                    *a += b;
                }
                if fill < (self.cell_cap[c] / 2).clamp(4, 16) {
                    // Mostly exact zeros (outside ROI windows) or invalid: no local information.
                    self.cell_bg[c] = bg;
                    self.cell_sigma[c] = sigma;
                    continue;
                }
                let (m, sd) = match hist_robust(&counts, fill as u64, e0, w, true) {
                    Some(r) => r,
                    None => {
                        // The cell is far from the global level (strong gradient): exact selection.
                        let mut k = 0;
                        for i in i0..i1 {
                            for &u in &self.grid[i * n_sx + j0..i * n_sx + j1] {
                                if let (Some(f), Some(d)) = (valid(u), self.samples.get_mut(k)) {
                                    *d = f;
                                    k += 1;
                                }
                            }
                        }
                        selection_stats(&self.samples[..k], &mut self.work[..k])
                    }
                };
                self.cell_bg[c] = m;
                self.cell_sigma[c] = sd.max(0.0);
            }
        }
    }
}
