//! The moments of each cluster (paper 2.1, eq. 1 brightness centre, eq. 2 weighted size): run
//! sums (exact integers for integer frames, equal to the f64 sums bit for bit), then centroid,
//! size and second moments with B subtracted. In: the fill's runs; out: [`Cluster`]s in raster
//! order, the brightest on overflow. Never allocates, never panics.

use super::{flags, Cluster, DetectStats, Detector, Pixel};

/// Moments of one cluster, raw pixel units, coordinates relative to `(x_ref, y_ref)` (its first
/// pixel) to keep the second moments precise.
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct Acc {
    pub(super) x_ref: f64,
    pub(super) y_ref: f64,
    pub(super) s0: f64,
    pub(super) sx: f64,
    pub(super) sy: f64,
    pub(super) sxx: f64,
    pub(super) sxy: f64,
    pub(super) syy: f64,
    pub(super) gx: f64,
    pub(super) gy: f64,
    pub(super) gxx: f64,
    pub(super) gxy: f64,
    pub(super) gyy: f64,
    pub(super) n: u32,
    pub(super) peak_raw: f64,
    pub(super) bbox: [u32; 4],
    pub(super) flags: u32,
    /// `(y << 32) | x` of the cluster's first pixel in raster order (the output order).
    pub(super) first_key: u64,
}

impl Acc {
    /// The empty record of the cluster seeded at pixel `(sx, sy)`, the origin of its offsets.
    #[inline(always)]
    pub(super) fn at_seed(sx: usize, sy: usize) -> Self {
        Acc {
            x_ref: sx as f64,
            y_ref: sy as f64,
            peak_raw: f64::NEG_INFINITY,
            bbox: [sx as u32, sy as u32, sx as u32, sy as u32],
            first_key: u64::MAX,
            ..Acc::default()
        }
    }
}

/// A cluster's moments in exact integers, for integer pixels on frames small enough that no sum
/// reaches 2^53 (see [`int_saturation`]): the f64 sums of the same integers would be exact too,
/// so the result is the same, without a conversion and four multiplies per pixel in floating
/// point. Offsets from the cluster's first seed, as in [`Acc`].
#[derive(Debug, Clone, Copy, Default)]
pub(super) struct IntSums {
    /// Sums of `I`, `I dx`, `I dy`, `I dx^2`, `I dx dy`, `I dy^2`.
    pub(super) s: [i64; 6],
    /// Sums of `dx`, `dy`, `dx^2`, `dx dy`, `dy^2`.
    pub(super) g: [i64; 5],
    /// Largest raw value, -1 before the first pixel.
    pub(super) peak: i64,
}

impl IntSums {
    /// Add the run `[x0, x1)` of `row` at offsets `dx0` (of `x0`) and `dy`, values clipped at `cap`.
    #[inline(always)]
    pub(super) fn add_run<T: Pixel>(&mut self, row: &[T], x0: usize, x1: usize, dx0: i64, dy: i64, cap: u32) {
        let (mut s0, mut sx, mut sxx, mut peak) = (0i64, 0i64, 0i64, self.peak);
        for (dx, &v) in (dx0..).zip(row.get(x0..x1).unwrap_or(&[])) {
            let raw = v.to_bits32();
            peak = peak.max(raw as i64);
            let val = raw.min(cap) as i64;
            s0 += val;
            sx += val * dx;
            sxx += val * dx * dx;
        }
        self.peak = peak;
        // Geometric sums of the run in closed form.
        let n = (x1 - x0) as i64;
        // Unsigned divisions of the (nonnegative) sums of 0..n and its squares: a shift and a
        // multiply, no sign fix-up.
        let (tri, sq) = {
            let m = n as u64;
            ((m * m.wrapping_sub(1) / 2) as i64, (m.wrapping_sub(1) * m * (2 * m).wrapping_sub(1) / 6) as i64)
        };
        let gx = n * dx0 + tri;
        let gxx = n * dx0 * dx0 + 2 * dx0 * tri + sq;
        let [a0, ax, ay, axx, axy, ayy] = &mut self.s;
        *a0 += s0;
        *ax += sx;
        *ay += dy * s0;
        *axx += sxx;
        *axy += dy * sx;
        *ayy += dy * dy * s0;
        let [bx, by, bxx, bxy, byy] = &mut self.g;
        *bx += gx;
        *by += dy * n;
        *bxx += gxx;
        *bxy += dy * gx;
        *byy += dy * dy * n;
    }

    /// The sums into `acc` (exact conversions: every sum is below 2^53).
    pub(super) fn store(&self, acc: &mut Acc) {
        let f = |v: i64| v as f64;
        let [s0, sx, sy, sxx, sxy, syy] = self.s.map(f);
        let [gx, gy, gxx, gxy, gyy] = self.g.map(f);
        (acc.s0, acc.sx, acc.sy, acc.sxx, acc.sxy, acc.syy) = (s0, sx, sy, sxx, sxy, syy);
        (acc.gx, acc.gy, acc.gxx, acc.gxy, acc.gyy) = (gx, gy, gxx, gxy, gyy);
        acc.peak_raw = if self.peak < 0 { f64::NEG_INFINITY } else { self.peak as f64 };
    }
}

/// The value at which integer pixels clip (`u32::MAX`: never) if a cluster's moments may be
/// summed in integers ([`IntSums`]) with the same result as in f64: integer pixel type, clipped
/// values integers too (integer `sat`, or none reaching it), and a frame small enough that
/// no sum over any set of its pixels reaches 2^53 (65535 times the largest of the sums of
/// `dx^2`, `dy^2`, `|dx dy|` and 1 over a whole frame, offsets from any pixel); 752x580 needs
/// 2^52.3.
pub(super) fn int_saturation<T: Pixel>(w: usize, h: usize, sat: f64) -> Option<u32> {
    if !T::IS_INTEGER {
        return None;
    }
    let cap = if sat >= 65535.0 {
        u32::MAX
    } else if (sat as u32) as f64 == sat {
        sat as u32
    } else {
        return None;
    };
    let (w, h) = (w as f64, h as f64);
    let sq = |n: f64| (n - 1.0) * n * (2.0 * n - 1.0) / 6.0;
    let tri = |n: f64| n * (n - 1.0) / 2.0;
    let bound = (h * sq(w)).max(w * sq(h)).max(tri(w) * tri(h)).max(w * h);
    // A margin for the rounding of this bound.
    (65535.0 * bound < 0.99 * 9_007_199_254_740_992.0).then_some(cap)
}

/// Add the run `[x0, x1)` of row `y` to a cluster's moments and peak in floating point.
#[inline]
pub(super) fn accumulate_run<T: Pixel>(acc: &mut Acc, row: &[T], x0: usize, x1: usize, y: usize, sat: f64) {
    let dy = y as f64 - acc.y_ref;
    let (mut s0, mut sx, mut sxx, mut gx, mut gxx) = (0.0, 0.0, 0.0, 0.0, 0.0);
    let mut peak = acc.peak_raw;
    for (i, &v) in row.get(x0..x1).unwrap_or(&[]).iter().enumerate() {
        let raw = v.to_f32() as f64;
        let val = raw.clamp(0.0, sat);
        let dx = (x0 + i) as f64 - acc.x_ref;
        s0 += val;
        sx += val * dx;
        sxx += val * dx * dx;
        gx += dx;
        gxx += dx * dx;
        peak = peak.max(raw);
    }
    acc.peak_raw = peak;
    let len = (x1 - x0) as f64;
    acc.s0 += s0;
    acc.sx += sx;
    acc.sy += dy * s0;
    acc.sxx += sxx;
    acc.sxy += dy * sx;
    acc.syy += dy * dy * s0;
    acc.gx += gx;
    acc.gy += dy * len;
    acc.gxx += gxx;
    acc.gxy += dy * gx;
    acc.gyy += dy * dy * len;
}

impl Detector {
    /// The cluster of eq. 1-2 from its moments.
    fn make_cluster(&self, acc: &Acc) -> Cluster {
        let sat = self.saturation;
        let n = acc.n.max(1) as f64;
        let (gcx, gcy) = (acc.gx / n, acc.gy / n);
        let b_raw = if self.estimate_background {
            self.background_level_raw_at(acc.x_ref + gcx, acc.y_ref + gcy)
        } else {
            0.0
        };
        // Weights I - B with a B constant over the cluster: subtract B times the geometric sums.
        let moments = |b: f64| {
            (
                acc.s0 - b * n,
                acc.sx - b * acc.gx,
                acc.sy - b * acc.gy,
                acc.sxx - b * acc.gxx,
                acc.sxy - b * acc.gxy,
                acc.syy - b * acc.gyy,
            )
        };
        let mut m = moments(if self.config.subtract_background { b_raw } else { 0.0 });
        if !(m.0 > 0.0) {
            m = moments(0.0);
        }
        let (wsum, sx, sy, sxx, sxy, syy) = m;
        let finite = [wsum, sx, sy, sxx, sxy, syy].iter().all(|v| v.is_finite());
        let (cx, cy, mxx, myy, mxy, size) = if wsum > 0.0 && finite {
            let cx = sx / wsum; // eq. 1
            let cy = sy / wsum;
            (cx, cy, sxx / wsum - cx * cx, syy / wsum - cy * cy, sxy / wsum - cx * cy, wsum / sat)
        // eq. 2
        } else if !finite {
            // A float frame with infinite (or f32::MAX-sized) pixels: their intensity clips to
            // full scale, so the cluster is the geometric centre of n full-scale pixels (the raw
            // moments would give inf / inf).
            (gcx, gcy, acc.gxx / n - gcx * gcx, acc.gyy / n - gcy * gcy, acc.gxy / n - gcx * gcy, n)
        } else {
            // All-zero weights: the geometric centre.
            (gcx, gcy, acc.gxx / n - gcx * gcx, acc.gyy / n - gcy * gcy, acc.gxy / n - gcx * gcy, 0.0)
        };
        let mut fl = acc.flags;
        if acc.peak_raw >= sat {
            fl |= flags::SATURATED;
        }
        let b16 = |v: u32| v.min(u16::MAX as u32) as u16;
        Cluster {
            x: acc.x_ref + cx,
            y: acc.y_ref + cy,
            weighted_size: size,
            n_pixels: acc.n,
            peak: acc.peak_raw.clamp(0.0, sat) / sat,
            mxx: mxx.max(0.0),
            myy: myy.max(0.0),
            mxy,
            bbox: [b16(acc.bbox[0]), b16(acc.bbox[1]), b16(acc.bbox[2]), b16(acc.bbox[3])],
            background: b_raw / sat,
            flags: fl,
        }
    }

    /// Emit the clusters in raster order; on overflow only the `max_clusters` largest by eq. 2
    /// weighted size (ties in raster order).
    pub(super) fn emit(&mut self, n_slots: usize, out: &mut Vec<Cluster>, stats: &mut DetectStats) {
        let max_out = self.capacity.max_clusters;
        stats.n_found = n_slots;
        stats.cluster_overflow = n_slots > max_out;
        if !stats.cluster_overflow {
            for acc in &self.accs[..n_slots] {
                out.push(self.make_cluster(acc));
            }
            return;
        }
        self.rank.clear();
        self.rank_tmp.clear();
        for slot in 0..n_slots {
            let acc = self.accs[slot];
            let size = self.make_cluster(&acc).weighted_size;
            self.rank.push(size);
            self.rank_tmp.push(size);
        }
        let (_, c, _) = self.rank_tmp.select_nth_unstable_by(max_out - 1, |a, b| b.total_cmp(a));
        let cut = *c;
        let above = self.rank.iter().filter(|&&r| r > cut).count();
        let mut ties = max_out.saturating_sub(above);
        for slot in 0..n_slots {
            let r = self.rank[slot];
            let keep = if r > cut {
                true
            } else if r == cut && ties > 0 {
                ties -= 1;
                true
            } else {
                false
            };
            if keep && out.len() < max_out {
                let acc = self.accs[slot];
                out.push(self.make_cluster(&acc));
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::detect::testutil::{add_star, fixed, frame, run, to_u16};
    use crate::detect::{BackgroundMode, DetectCapacity, DetectConfig, ImageView};
    use crate::testutil::Rng;

    #[test]
    fn test_centroid_of_gaussian_on_pedestal_is_unbiased_with_background_subtraction() {
        let (w, h) = (64, 48);
        let pedestal = 0.2;
        let sigma = 1.2;
        let flux = 5.0; // peak ~0.55 above the pedestal
        let mut worst_sub: f64 = 0.0;
        let mut worst_raw: f64 = 0.0;
        for &(dx, dy) in &[(0.0, 0.0), (0.1, 0.3), (0.25, -0.4), (0.4, 0.45), (0.5, 0.5), (-0.37, 0.12)] {
            let (x0, y0) = (31.0 + dx, 22.0 + dy);
            let mut img = vec![pedestal; w * h];
            add_star(&mut img, w, h, x0, y0, sigma, flux);
            let img32: Vec<f32> = img.iter().map(|&v| v as f32).collect();
            // Low threshold just above the pedestal so that the cluster holds ~all the flux.
            let cfg = DetectConfig {
                background: BackgroundMode::Global,
                ..fixed(pedestal + 1e-3, pedestal + 0.05, true)
            };
            let (c, st) = run(cfg.clone(), &img32, w, h, 1.0);
            assert_eq!(c.len(), 1);
            assert!((st.background - pedestal).abs() < 1e-6, "B {}", st.background);
            assert!((c[0].background - pedestal).abs() < 1e-6);
            worst_sub = worst_sub.max((c[0].x - x0).abs()).max((c[0].y - y0).abs());
            // eq. 2: the weighted size is the flux above the pedestal, summed over the cluster.
            let in_cluster: f64 = img32
                .iter()
                .filter(|&&v| v as f64 > pedestal + 1e-3)
                .map(|&v| v as f64 - st.background)
                .sum();
            assert!((c[0].weighted_size - in_cluster).abs() < 1e-9, "{} vs {in_cluster}", c[0].weighted_size);
            assert!((c[0].weighted_size - flux).abs() < 0.01 * flux);
            // Second moments: sigma^2 plus the pixel's 1/12.
            // (the 0.2 % of the flux below the low threshold, far out, lowers them a little).
            assert!((c[0].mxx - (sigma * sigma + 1.0 / 12.0)).abs() < 0.05, "mxx {}", c[0].mxx);
            assert!((c[0].myy - (sigma * sigma + 1.0 / 12.0)).abs() < 0.05, "myy {}", c[0].myy);
            assert!(c[0].mxy.abs() < 0.01);
            let (r, _) = run(DetectConfig { subtract_background: false, ..cfg }, &img32, w, h, 1.0);
            worst_raw = worst_raw.max((r[0].x - x0).abs()).max((r[0].y - y0).abs());
            // Without subtraction eq. 2 includes the pedestal under every pixel.
            assert!((r[0].weighted_size - (in_cluster + st.background * r[0].n_pixels as f64)).abs() < 1e-6);
        }
        assert!(worst_sub < 0.01, "with subtraction: worst bias {worst_sub} px");
        assert!(worst_raw > 0.03, "without subtraction the pedestal pulls the centroid: {worst_raw} px");
    }

    #[test]
    fn test_infinite_float_pixels_give_a_finite_saturated_cluster() {
        // Found by the fuzz target: inf / inf moments gave a NaN centre.
        for (hot, next) in [(f32::INFINITY, f32::MAX), (f32::MAX, f32::MAX), (f32::INFINITY, 500.0)] {
            let mut img = vec![100.0f32; 16 * 16];
            img[5 * 16 + 6] = hot;
            img[5 * 16 + 7] = next;
            img[6 * 16 + 6] = next;
            img[6 * 16 + 7] = 3000.0;
            // Pixels clip to the saturation: with a saturation near f64::MAX the clipped sums
            // overflow too.
            let fixed_all = DetectConfig { threshold: crate::detect::ThresholdMode::Fixed, i1: 0.0, i2: 0.0, ..DetectConfig::default() };
            let cfgs = [DetectConfig::default(), fixed_all];
            for (cfg, sat) in cfgs.into_iter().flat_map(|c| [(c.clone(), 4095.0), (c.clone(), 1e300), (c, f64::MAX)]) {
                let (out, _) = run(cfg, &img, 16, 16, sat);
                for c in &out {
                    assert!(c.x.is_finite() && c.y.is_finite() && c.weighted_size.is_finite(), "{hot} {next} {sat}: {c:?}");
                    assert!(c.mxx.is_finite() && c.myy.is_finite() && c.mxy.is_finite(), "{c:?}");
                }
            }
        }
    }

    #[test]
    fn test_cluster_capacity_overflow_keeps_the_brightest() {
        let mut rng = Rng(3);
        let stars: Vec<(f64, f64, f64)> = (0..40)
            .map(|k| {
                (20.0 + (k % 10) as f64 * 70.0, 30.0 + (k / 10) as f64 * 120.0, 1000.0 + 100.0 * k as f64)
            })
            .collect();
        let img = frame(&mut rng, |_, _| 100.0, 3.0, &stars);
        let img16 = to_u16(&img, 4095.0);
        let cap = DetectCapacity { max_clusters: 10, max_runs: 65536 };
        let mut det = Detector::new(DetectConfig::default(), 752, 580, 4095.0, cap).unwrap();
        let mut out = Vec::with_capacity(10);
        let st = det.detect(&ImageView::new(&img16, 752, 580, 752).unwrap(), &mut out).unwrap();
        assert!(st.cluster_overflow);
        assert_eq!(st.n_found, 40);
        assert_eq!(out.len(), 10);
        assert_eq!(out.capacity(), 10, "no reallocation");
        // The brightest 10 (stars 30..40) are kept, in raster order.
        for k in &out {
            assert!(k.weighted_size * 4095.0 > 3700.0, "{}", k.weighted_size * 4095.0);
        }
        for p in out.windows(2) {
            assert!((p[0].bbox[1], p[0].bbox[0]) <= (p[1].bbox[1], p[1].bbox[0]));
        }
        // No overflow with room to spare.
        let (all, st) = run(DetectConfig::default(), &img16, 752, 580, 4095.0);
        assert!(!st.cluster_overflow && all.len() == 40 && st.n_found == 40);
    }
}
