//! The background level B and noise sigma (paper 2.1: the thresholds I1, I2 relative to the
//! sky; step 1 of the detector). In: the frame; out: B and sigma, global or per mesh cell, in
//! the detector's buffers and in [`DetectStats`]. Allocates nothing per frame, never panics.
//!
//! | file | what |
//! |---|---|
//! | `global.rs` | the sampling grid, the every-pixel fallback, the global (median, sigma) |
//! | `mesh.rs` | per-cell statistics of the local mesh from the sampled grid (any data) |
//! | `one_pass.rs` | the local mesh of integer frames in one pass over the grid, by a slot table |
//! | `median_filter.rs` | the 3x3 median filter over the mesh, with its linear extension |
//! | `bilinear.rs` | B and sigma between the cell centres |

mod bilinear;
mod global;
mod median_filter;
mod mesh;
mod one_pass;

pub(super) use bilinear::axis_position;

use super::histogram::median_f64;
use super::{DetectStats, Detector, ImageView, Pixel, MIN_GLOBAL_SAMPLES};

impl Detector {
    /// Background estimate of the frame: global, then the mesh in `Local`.
    pub(super) fn estimate<T: Pixel>(&mut self, image: &ImageView<'_, T>, stats: &mut DetectStats) {
        if self.local && self.estimate_local_integer(image, stats) {
            return;
        }
        let mut s = self.sample_grid(image);
        let total = s.n + s.zeros + s.invalid;
        stats.zero_fraction = if total > 0 { s.zeros as f64 / total as f64 } else { 0.0 };
        let mut dense = false;
        if s.n < MIN_GLOBAL_SAMPLES && self.step > 1 {
            let d = self.sample_dense(image);
            if d.n > s.n {
                self.clear_hist();
                s = d;
                dense = true;
            }
        }
        let (bg, sigma) = self.global_stats::<T>(&s, dense);
        self.bg = if bg.is_finite() { bg } else { 0.0 };
        self.sigma = if sigma.is_finite() { sigma.max(0.0) } else { 0.0 };
        let sat = self.saturation;
        if self.local {
            if dense {
                self.cell_bg.fill(self.bg);
                self.cell_sigma.fill(self.sigma);
            } else {
                self.cell_stats::<T>(&s);
                self.median_filter_mesh();
            }
            let (b_med, s_med) = self.mesh_medians();
            stats.background = b_med / sat;
            stats.noise = s_med / sat;
        } else {
            stats.background = self.bg / sat;
            stats.noise = self.sigma / sat;
        }
    }

    /// The medians of the mesh's B and sigma over its cells (what [`DetectStats`] reports).
    fn mesh_medians(&mut self) -> (f64, f64) {
        let n_cells = self.cell_bg.len();
        self.mesh_tmp.copy_from_slice(&self.cell_bg);
        let b_med = median_f64(&mut self.mesh_tmp[..n_cells]);
        self.mesh_tmp.copy_from_slice(&self.cell_sigma);
        let s_med = median_f64(&mut self.mesh_tmp[..n_cells]);
        (b_med, s_med)
    }

    /// Read one pixel of every cache line of the sampled rows, before the background passes
    /// read them sample by sample. A fresh frame is not in cache, and those passes, dense in
    /// work per line and a new page every row, keep only a few misses in flight; these loads
    /// are independent and few, so many misses overlap (measured: most of the cost of a cold
    /// frame's background estimate). The value is discarded.
    pub(super) fn touch_grid_rows<T: Pixel>(&self, image: &ImageView<'_, T>) {
        let per_line = (64 / core::mem::size_of::<T>()).max(1);
        let mut acc = 0u32;
        for i in 0..self.n_sy {
            let row = image.row(self.y_off + i * self.step);
            // Whole chunks, then the rest: `chunks` costs a length computation per line.
            let chunks = row.chunks_exact(per_line);
            acc ^= chunks.remainder().first().map_or(0, |v| v.to_bits32());
            for c in chunks {
                acc ^= c[0].to_bits32();
            }
            acc ^= row.last().map_or(0, |v| v.to_bits32());
        }
        core::hint::black_box(acc);
    }
}

#[cfg(test)]
mod tests {
    use crate::detect::testutil::{frame, run, to_u16};
    use crate::detect::{BackgroundMode, Cluster, DetectConfig};
    use crate::testutil::Rng;

    #[test]
    fn test_background_and_noise_estimates_are_robust_to_stars() {
        let mut rng = Rng(5);
        let stars: Vec<(f64, f64, f64)> = (0..300)
            .map(|_| {
                (10.0 + rng.uniform() * 730.0, 10.0 + rng.uniform() * 560.0, 200.0 + rng.uniform() * 40000.0)
            })
            .collect();
        let img = frame(&mut rng, |_, _| 300.0, 5.0, &stars);
        let img16 = to_u16(&img, 4095.0);
        let imgf: Vec<f32> = img.iter().map(|&v| v as f32).collect(); // non-integer: selection path
        for background in [BackgroundMode::Global, BackgroundMode::Local] {
            let cfg = DetectConfig { background, ..DetectConfig::default() };
            let (_, s16) = run(cfg.clone(), &img16, 752, 580, 4095.0);
            let (_, sf) = run(cfg, &imgf, 752, 580, 4095.0);
            for (name, s) in [("u16", s16), ("f32", sf)] {
                let (b, n) = (s.background * 4095.0, s.noise * 4095.0);
                assert!((b - 300.0).abs() < 0.3, "{background:?} {name}: B = {b}");
                assert!((n - 5.0).abs() < 0.25, "{background:?} {name}: sigma = {n}");
                assert!((s.i1 - s.background - 3.0 * s.noise).abs() < 1e-12);
                assert_eq!(s.zero_fraction, 0.0);
            }
        }
    }

    #[test]
    fn test_local_background_finds_faint_stars_in_the_dark_corner_that_global_misses() {
        let mut rng = Rng(21);
        // A gradient from 100 DN (left) to 300 DN (right), noise 5 DN.
        let bg = |x: f64, _y: f64| 100.0 + 200.0 * x / 751.0;
        let faint: Vec<(f64, f64, f64)> =
            (0..6).map(|k| (30.0 + 25.0 * k as f64, 40.0 + 60.0 * k as f64, 700.0)).collect();
        let img = frame(&mut rng, bg, 5.0, &faint);
        let img16 = to_u16(&img, 4095.0);
        let (local, sl) = run(DetectConfig::default(), &img16, 752, 580, 4095.0);
        let (global, sg) = run(
            DetectConfig { background: BackgroundMode::Global, ..DetectConfig::default() },
            &img16,
            752,
            580,
            4095.0,
        );
        let found = |c: &[Cluster]| {
            faint
                .iter()
                .filter(|(x, y, _)| c.iter().any(|k| (k.x - x).abs() < 0.5 && (k.y - y).abs() < 0.5))
                .count()
        };
        assert_eq!(found(&local), faint.len(), "local found {} of {}", found(&local), faint.len());
        assert_eq!(local.len(), faint.len(), "local: no false clusters");
        assert_eq!(found(&global), 0, "global sigma is inflated by the gradient");
        assert!(sg.noise > 5.0 * sl.noise);
        // The local background at a star is the gradient there.
        for k in &local {
            assert!(
                (k.background * 4095.0 - bg(k.x, k.y)).abs() < 3.0,
                "{} vs {}",
                k.background * 4095.0,
                bg(k.x, k.y)
            );
        }
    }
}
