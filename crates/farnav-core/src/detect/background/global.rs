//! The global background (paper 2.1, B and sigma of the thresholds): the sampling grid, an
//! every-pixel fallback for nearly empty ROI frames, the robust (median, sigma). In: the frame;
//! out: the grid and (B, sigma) in raw units, exact zeros and non-finite values being no data.
//! Allocates nothing per frame, never panics.

use crate::detect::histogram::{hist_median_mad, selection_stats};
use crate::detect::{Detector, ImageView, Pixel, CLIP_SIGMAS, HIST_BINS, MAD_TO_SIGMA};

/// What the subsampling found.
#[derive(Debug, Clone, Copy)]
pub(super) struct SampleSummary {
    pub(super) n: usize,
    pub(super) zeros: usize,
    pub(super) invalid: usize,
    pub(super) min: f32,
    pub(super) max: f32,
    pub(super) integer: bool,
    /// The counting histogram already holds these samples.
    pub(super) in_hist: bool,
}

impl SampleSummary {
    pub(super) fn new() -> Self {
        Self {
            n: 0,
            zeros: 0,
            invalid: 0,
            min: f32::INFINITY,
            max: f32::NEG_INFINITY,
            integer: true,
            in_hist: false,
        }
    }
    /// Integer-valued within the counting histogram's range.
    pub(super) fn is_integer(&self) -> bool {
        self.integer && self.n > 0 && self.min >= 0.0 && self.max <= (HIST_BINS - 1) as f32
    }
}

impl Detector {
    /// Subsample on the grid (row-major, zeros included); integer pixel types are counted into the
    /// histogram on the way, zeros in bin 0.
    pub(super) fn sample_grid<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> SampleSummary {
        let (step, x_off, n_sx, local) = (self.step, self.x_off, self.n_sx, self.local);
        let Self { grid, hist, coarse, .. } = self;
        // Smallest non-zero value minus one (zeros wrap to u32::MAX) and largest value, kept in
        // registers: the coarse block counts are summed from the histogram afterwards, since
        // counting them here would chain every sample through one memory location (the
        // background's block) and serialise the loop.
        let (mut min_m1, mut max) = (u32::MAX, 0u32);
        for i in 0..self.n_sy {
            let row = image.row(self.y_off + i * step);
            let src = row.get(x_off..).unwrap_or(&[]);
            let dst = grid.get_mut(i * n_sx..(i + 1) * n_sx).unwrap_or(&mut []);
            if T::IS_INTEGER && !local {
                // Only the histogram is needed: the grid serves the mesh. (chunks_exact: `chunks`
                // and `step_by` cost a length check per sample.)
                let mut count = |v: T| {
                    let u = v.to_bits32() & 0xFFFF;
                    hist[u as usize] += 1;
                    min_m1 = min_m1.min(u.wrapping_sub(1));
                    max = max.max(u);
                };
                // The whole chunks, then the rest (a chained iterator tests which part it is in
                // at every sample).
                let mut chunks = src.chunks_exact(step);
                for c in &mut chunks {
                    if let Some(&v) = c.first() {
                        count(v);
                    }
                }
                if let Some(&v) = chunks.remainder().first() {
                    count(v);
                }
            } else if T::IS_INTEGER {
                for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step)) {
                    let u = v.to_bits32() & 0xFFFF;
                    *d = u;
                    hist[u as usize] += 1;
                    min_m1 = min_m1.min(u.wrapping_sub(1));
                    max = max.max(u);
                }
            } else {
                for (d, &v) in dst.iter_mut().zip(src.iter().step_by(step)) {
                    *d = v.to_bits32();
                }
            }
        }
        let mut s = SampleSummary::new();
        if T::IS_INTEGER {
            // Zeros are "no data": out of the histogram.
            s.zeros = hist[0] as usize;
            hist[0] = 0;
            s.n = grid.len() - s.zeros;
            s.in_hist = true;
            if s.n > 0 {
                let (vmin, vmax) = ((min_m1 + 1).min(0xFFFF) as usize, (max as usize).min(0xFFFF));
                for b in vmin >> 8..=vmax >> 8 {
                    coarse[b] = hist[b << 8..(b << 8) + 256].iter().sum();
                }
                s.min = vmin as f32;
                s.max = vmax as f32;
            }
        } else {
            let (mut fmin, mut fmax, mut integer) = (f32::INFINITY, f32::NEG_INFINITY, true);
            for &u in grid.iter() {
                let v = T::from_bits32(u);
                let f = v.to_f32();
                if v.is_zero() {
                    s.zeros += 1;
                } else if !f.is_finite() {
                    s.invalid += 1;
                } else {
                    s.n += 1;
                    fmin = fmin.min(f);
                    fmax = fmax.max(f);
                    integer &= f == (f as i32) as f32;
                }
            }
            s.min = fmin;
            s.max = fmax;
            s.integer = integer;
        }
        s
    }

    /// Clear the counting histogram after use (only the 256-bin blocks that were touched).
    pub(super) fn clear_hist(&mut self) {
        for b in 0..256 {
            if self.coarse[b] > 0 {
                self.hist[b << 8..(b << 8) + 256].fill(0);
                self.coarse[b] = 0;
            }
        }
        self.hist[0..256].fill(0);
    }

    /// Clear the counting histogram over values `vmin..=vmax` (nothing when vmin > vmax).
    pub(super) fn clear_hist_range(&mut self, vmin: u32, vmax: u32) {
        if vmin <= vmax {
            if let Some(h) = self.hist.get_mut(vmin as usize..=(vmax as usize).min(HIST_BINS - 1)) {
                h.fill(0);
            }
        }
    }

    /// Every-pixel fallback for nearly empty (ROI) frames: contiguous samples, up to the buffer.
    pub(super) fn sample_dense<T: Pixel>(&mut self, image: &ImageView<'_, T>) -> SampleSummary {
        let mut s = SampleSummary::new();
        let cap = self.samples.len();
        'rows: for y in 0..self.height {
            for &v in image.row(y) {
                if s.n >= cap {
                    break 'rows;
                }
                if v.is_zero() {
                    continue;
                }
                let f = v.to_f32();
                if !f.is_finite() {
                    continue;
                }
                self.samples[s.n] = f;
                s.n += 1;
                s.min = s.min.min(f);
                s.max = s.max.max(f);
                if !T::IS_INTEGER && f != (f as i32) as f32 {
                    s.integer = false;
                }
            }
        }
        s
    }

    /// Non-zero finite grid values as f32 into `samples`, returning their count.
    fn compact_grid<T: Pixel>(&mut self) -> usize {
        let mut k = 0;
        for &u in self.grid.iter() {
            let v = T::from_bits32(u);
            let f = v.to_f32();
            if !v.is_zero() && f.is_finite() {
                if let Some(d) = self.samples.get_mut(k) {
                    *d = f;
                    k += 1;
                }
            }
        }
        k
    }

    /// Robust global (median, sigma): `dense` = contiguous `samples[..n]`, else the grid.
    pub(super) fn global_stats<T: Pixel>(&mut self, s: &SampleSummary, dense: bool) -> (f64, f64) {
        if s.n == 0 {
            self.clear_hist();
            return (0.0, 0.0);
        }
        if s.is_integer() {
            if !s.in_hist {
                let n = if dense { s.n } else { self.compact_grid::<T>() };
                for k in 0..n {
                    let u = (self.samples[k] as usize).min(HIST_BINS - 1);
                    self.hist[u] += 1;
                    self.coarse[u >> 8] += 1;
                }
            }
            let r = self.integer_stats(s);
            self.clear_hist();
            return r;
        }
        let n = if dense { s.n } else { self.compact_grid::<T>() };
        selection_stats(&self.samples[..n], &mut self.work[..n])
    }

    /// Counting-histogram statistics of integer-valued samples (already in the histogram).
    pub(super) fn integer_stats(&mut self, s: &SampleSummary) -> (f64, f64) {
        let vmin = s.min as usize;
        let vmax = (s.max as usize).min(HIST_BINS - 1);
        let n = s.n as u64;
        let (hist, coarse) = (&self.hist, &self.coarse);
        let kth = |k: u64| -> usize {
            let mut acc = 0u64;
            let mut cb = vmin >> 8;
            while cb < (vmax >> 8) {
                let c = coarse[cb] as u64;
                if acc + c > k {
                    break;
                }
                acc += c;
                cb += 1;
            }
            let mut v = (cb << 8).max(vmin);
            while v <= vmax {
                acc += hist[v] as u64;
                if acc > k {
                    return v;
                }
                v += 1;
            }
            vmax
        };
        // First pass: median and a percentile sigma, robust to any number of bright samples.
        let m0 = kth(n / 2) as f64;
        let p16 = kth((0.158_655 * n as f64) as u64) as f64;
        let p84 = kth(((0.841_345 * n as f64) as u64).min(n - 1)) as f64;
        let h = (CLIP_SIGMAS * 0.5 * (p84 - p16)).max(3.0);
        let lo = ((m0 - h).floor().max(vmin as f64)) as usize;
        let hi = ((m0 + h).ceil().min(vmax as f64)) as usize;
        // Second pass inside the clip window, the CDF interpolated in each integer bin.
        match hist_median_mad(&self.hist[lo..=hi], lo as f64 - 0.5, 1.0) {
            Some((m, mad)) => (m, MAD_TO_SIGMA * mad),
            None => (m0, 0.5 * (p84 - p16)),
        }
    }
}
