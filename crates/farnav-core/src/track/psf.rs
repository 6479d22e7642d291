//! The optics learned from identified stars (paper 2.2, robust hot-spot and "moves like a star"
//! tests): the PSF (`mxx + myy` against ln peak) and the frame-to-frame centroid noise (link
//! residual against ln weighted size), each in a ring; the shape of a cluster against the PSF of
//! stars of comparable peak, and the expected noise of a cluster's size, from the k nearest
//! references. In: this frame's identified stars and their links; out: [`Shape`], reference
//! noise, the stars' median residual. Never allocates; the plain reference of every query is a
//! scan of the whole ring, which the tests compare against.

use super::rings::{resort_ring, ring_push};
use super::{dist, finite2, is_star, Shape, Tracker};
use crate::detect::{flags as dflags, Cluster};

/// Ring of (ln peak, mxx + myy) of identified stars: the learned PSF.
pub(super) const PSF_RING: usize = 256;
/// Nearest reference stars (in ln peak) whose median moment is the reference.
const PSF_K: usize = 7;
/// Fewest reference stars for a shape statement.
const PSF_MIN_REF: usize = 3;
/// Reference moments below this (undersampled optics) make no shape statement, pixels^2.
const PSF_MIN_MOMENT: f64 = 0.2;
/// Reference stars may be at most this much brighter (peak ratio) than the query; fainter ones
/// are always allowed because their thresholded moments are smaller (conservative for "sharp").
const PSF_MAX_BRIGHTER: f64 = 4.0;
/// Ring of (ln weighted size, link residual) of identified stars: the learned centroid noise.
pub(super) const NOISE_RING: usize = 256;
/// Nearest reference stars (in ln weighted size) for the centroid noise.
const NOISE_K: usize = 9;
/// "Moves like a star" tolerance in units of the reference median link residual.
pub(super) const NOISE_TOL: f64 = 5.0;
/// Longest ring of nearest-reference queries ([`knn_select`]).
const KNN_MAX: usize = if PSF_RING > NOISE_RING { PSF_RING } else { NOISE_RING };

/// Keep `(d, value())` among the `K` nearest so far (`best_d` ascending, `best_v` alongside):
/// an entry is taken only when strictly nearer than the `K`-th, so ties keep the earlier one.
/// `value` is evaluated only for an entry taken.
#[inline]
fn keep_nearest<const K: usize>(best_d: &mut [f64; K], best_v: &mut [f64; K], d: f64, value: impl FnOnce() -> f64) {
    if K == 0 || !(d < best_d[K - 1]) {
        return;
    }
    let mut k = K - 1;
    while k > 0 && best_d[k - 1] > d {
        best_d[k] = best_d[k - 1];
        best_v[k] = best_v[k - 1];
        k -= 1;
    }
    best_d[k] = d;
    best_v[k] = value();
}

/// The range of every entry of `sorted` (value-sorted, finite query `q`) whose distance
/// `|v - q|` is at most `dk`, that of the `k`-th nearest (the farthest when fewer; -inf when
/// none), and `dk`: every entry left out is strictly farther than `k` in it. `|v - q|` as
/// computed is monotone on either side of `q`, so the set is one contiguous range of `sorted`.
fn knn_range(sorted: &[(f64, u16)], q: f64, k: usize) -> (usize, usize, f64) {
    let d = |e: &(f64, u16)| (e.0 - q).abs();
    let pos = sorted.partition_point(|e| e.0 < q);
    let (mut lo, mut hi) = (pos, pos);
    let mut dk = f64::NEG_INFINITY;
    for _ in 0..k {
        let dl = if lo > 0 { d(&sorted[lo - 1]) } else { f64::INFINITY };
        let dr = if hi < sorted.len() { d(&sorted[hi]) } else { f64::INFINITY };
        if lo > 0 && (hi >= sorted.len() || dl <= dr) {
            lo -= 1;
            dk = dk.max(dl);
        } else if hi < sorted.len() {
            hi += 1;
            dk = dk.max(dr);
        } else {
            break;
        }
    }
    while lo > 0 && d(&sorted[lo - 1]) <= dk {
        lo -= 1;
    }
    while hi < sorted.len() && d(&sorted[hi]) <= dk {
        hi += 1;
    }
    (lo, hi, dk)
}

/// Ring indices of the `k` entries of `sorted` (value-sorted, finite query `q`) nearest to `q`,
/// ties in distance broken by the lower ring index (all entries when fewer): the set a scan of
/// the ring in index order keeps, taking an entry only when strictly nearer than the `k`-th kept.
/// Into `out` (at least `k` long), in no particular order; returns the count.
///
/// Of the range of [`knn_range`], every entry nearer than `dk` is in the set, and those at
/// exactly `dk` fill it up in index order: no sort of the candidates nor insertion by distance.
/// `sorted` is at most [`KNN_MAX`] long (a ring's sorted list).
fn knn_select(sorted: &[(f64, u16)], q: f64, k: usize, out: &mut [u16]) -> usize {
    let (lo, hi, dk) = knn_range(sorted, q, k);
    let nearer = |e: &(f64, u16)| (e.0 - q).abs() < dk;
    let range = sorted.get(lo..hi).unwrap_or(&[]);
    let mut n = 0;
    let mut n_tie = 0;
    for e in range {
        if nearer(e) {
            if let Some(slot) = out.get_mut(n) {
                *slot = e.1;
                n += 1;
            }
        } else {
            n_tie += 1;
        }
    }
    let need = k.saturating_sub(n);
    if n_tie <= need {
        for e in range.iter().filter(|e| !nearer(e)) {
            if let Some(slot) = out.get_mut(n) {
                *slot = e.1;
                n += 1;
            }
        }
        return n;
    }
    // More entries at `dk` than places: the lowest ring indices.
    let mut ties = [0u16; KNN_MAX];
    let mut nt = 0;
    for e in range.iter().filter(|e| !nearer(e)) {
        if let Some(slot) = ties.get_mut(nt) {
            *slot = e.1;
            nt += 1;
        }
    }
    ties[..nt].sort_unstable();
    for &t in ties[..nt].iter().take(need) {
        if let Some(slot) = out.get_mut(n) {
            *slot = t;
            n += 1;
        }
    }
    n
}

/// Median of the first `n` values of `buf` (reordered); NaN when empty.
pub(crate) fn median(buf: &mut [f64]) -> f64 {
    let n = buf.len();
    if n == 0 {
        return f64::NAN;
    }
    let mid = n / 2;
    buf.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    let hi = buf[mid];
    if n % 2 == 1 {
        hi
    } else {
        let lo = buf[..mid].iter().copied().fold(f64::NEG_INFINITY, f64::max);
        0.5 * (lo + hi)
    }
}

impl Tracker {
    /// Shape of a non-star cluster against the learned PSF. Without a reference a single-pixel
    /// cluster counts as sharp; with undersampled optics (tiny star moments) nothing is said.
    pub(super) fn shape_of(&self, c: &Cluster) -> Shape {
        let single = c.n_pixels <= 1;
        let m = if single { 0.0 } else { c.mxx + c.myy };
        let p = c.peak - c.background;
        if !(m.is_finite() && p.is_finite() && p > 0.0) {
            return if single { Shape::Sharp } else { Shape::Unknown };
        }
        let lp = p.ln();
        let lmax = lp + PSF_MAX_BRIGHTER.ln();
        // K nearest reference stars in ln peak among those not much brighter.
        let mut best_d = [f64::INFINITY; PSF_K];
        let mut best_m = [0.0f64; PSF_K];
        let sorted = self.psf_sorted_ok && self.psf_sorted.len() == self.psf.len();
        if sorted {
            // The median needs only the set of the K nearest (see knn_select).
            let lim = self.psf_sorted.partition_point(|e| e.0 <= lmax);
            let mut sel = [0u16; PSF_K];
            let n = knn_select(&self.psf_sorted[..lim], lp, PSF_K, &mut sel);
            for (slot, &k) in best_m.iter_mut().zip(&sel[..n]) {
                *slot = self.psf.get(k as usize).map_or(f64::NAN, |e| e[1]);
            }
            return self.shape_from_refs(m, single, &mut best_m[..n]);
        }
        let mut visit = |e: &[f64; 2]| {
            if e[0] > lmax {
                return;
            }
            keep_nearest(&mut best_d, &mut best_m, (e[0] - lp).abs(), || e[1]);
        };
        self.psf.iter().for_each(&mut visit);
        let n = best_d.iter().filter(|d| d.is_finite()).count();
        self.shape_from_refs(m, single, &mut best_m[..n])
    }

    /// The shape of [`Tracker::shape_of`] for moment `m` against the moments of the nearest
    /// reference stars (reordered).
    fn shape_from_refs(&self, m: f64, single: bool, refs: &mut [f64]) -> Shape {
        if refs.len() < PSF_MIN_REF {
            return if single { Shape::Sharp } else { Shape::Unknown };
        }
        let m_ref = median(refs);
        if !(m_ref >= PSF_MIN_MOMENT) {
            return Shape::Unknown;
        }
        if m < self.config.sharp_ratio * m_ref {
            Shape::Sharp
        } else if m >= self.config.psf_ratio * m_ref {
            Shape::PsfLike
        } else {
            Shape::Intermediate
        }
    }

    /// Learn the PSF from this frame's identified, clean stars.
    pub(super) fn learn_psf(&mut self, clusters: &[Cluster], star: &[Option<u32>], n: usize) {
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        let (next0, len0) = (self.psf_next, self.psf.len());
        let mut count = 0usize;
        for (j, c) in clusters.iter().enumerate().take(n) {
            if star.get(j).copied().flatten().is_none() || c.flags & bad != 0 {
                continue;
            }
            let m = c.mxx + c.myy;
            let p = c.peak - c.background;
            if !(m.is_finite() && m >= 0.0 && p.is_finite() && p > 0.0) {
                continue;
            }
            ring_push(&mut self.psf, &mut self.psf_next, PSF_RING, [p.ln(), m]);
            count += 1;
        }
        resort_ring(&self.psf, PSF_RING, next0, count, len0, self.psf_sorted_ok, &mut self.sort_keys, &mut self.psf_sorted, &mut self.ring_scratch);
        self.psf_sorted_ok = true;
    }

    /// Expected link residual of a star-like object of weighted size `s` (median of the nearest
    /// identified stars in ln size; a fainter object's residual scaled up by the size ratio, as
    /// centroid noise grows like 1 / flux against a noise floor). `None` without references.
    #[cfg(test)]
    fn noise_ref(&self, s: f64) -> Option<f64> {
        self.noise_ref_ln(s, s.ln())
    }

    /// The reference noise of weighted size `s` with `ls == s.ln()` already computed.
    pub(super) fn noise_ref_ln(&self, s: f64, ls: f64) -> Option<f64> {
        if !(s > 0.0 && s.is_finite()) {
            return None;
        }
        let mut best_d = [f64::INFINITY; NOISE_K];
        let mut best_r = [0.0f64; NOISE_K];
        // exp of a non-positive (or NaN) difference is at most 1 (exp is faithfully rounded,
        // exp(0) = 1), so `max(1.0)` gives 1 there: no call.
        let scaled = |e: &[f64; 2]| {
            let x = e[0] - ls;
            e[1] * if x > 0.0 { x.exp().max(1.0) } else { 1.0 }
        };
        let sorted = self.noise_sorted_ok && self.noise_sorted.len() == self.noise.len();
        let n = if sorted {
            // The median needs only the set of the K nearest (see knn_select).
            let mut sel = [0u16; NOISE_K];
            let n = knn_select(&self.noise_sorted, ls, NOISE_K, &mut sel);
            for (slot, &k) in best_r.iter_mut().zip(&sel[..n]) {
                *slot = self.noise.get(k as usize).map_or(f64::NAN, scaled);
            }
            n
        } else {
            self.noise.iter().for_each(|e| keep_nearest(&mut best_d, &mut best_r, (e[0] - ls).abs(), || scaled(e)));
            best_d.iter().filter(|d| d.is_finite()).count()
        };
        if n < PSF_MIN_REF {
            return None;
        }
        let r = median(&mut best_r[..n]);
        if r.is_finite() {
            Some(r)
        } else {
            None
        }
    }

    /// Residuals of the linked stars around their offset-corrected prediction: the noise floor
    /// of "moves like a star", per frame (the median, returned; 0 without linked stars) and,
    /// for the same star in both frames, learned against flux into the noise ring.
    #[inline]
    pub(super) fn learn_noise(&mut self, clusters: &[Cluster], star: &[Option<u32>], n: usize) -> f64 {
        let off = self.star_offset;
        self.scratch_x.clear();
        let bad = dflags::SATURATED | dflags::ZERO_BORDER | dflags::IMAGE_BORDER | dflags::PARTIAL;
        let (next0, len0) = (self.noise_next, self.noise.len());
        let mut count = 0usize;
        for (j, c) in clusters.iter().enumerate().take(n) {
            let Some(i) = self.col_to_row[j] else { continue };
            let i = i as usize;
            if !(self.prev[i].star && is_star(star, j)) {
                continue;
            }
            let pr = self.prop[i];
            if !finite2(pr) {
                continue;
            }
            let r = dist([c.x, c.y], [pr[0] + off[0], pr[1] + off[1]]);
            if self.scratch_x.len() < self.scratch_x.capacity() {
                self.scratch_x.push(r);
            }
            let same = self.prev[i].star_id.is_some() && self.prev[i].star_id == star.get(j).copied().flatten();
            if same && c.flags & bad == 0 && c.weighted_size > 0.0 && r.is_finite() {
                ring_push(&mut self.noise, &mut self.noise_next, NOISE_RING, [self.ln_size[j], r]);
                count += 1;
            }
        }
        resort_ring(&self.noise, NOISE_RING, next0, count, len0, self.noise_sorted_ok, &mut self.sort_keys, &mut self.noise_sorted, &mut self.ring_scratch);
        self.noise_sorted_ok = true;
        if self.scratch_x.is_empty() {
            0.0
        } else {
            median(&mut self.scratch_x)
        }
    }

    /// Median ln weighted size of recently identified stars (the noise ring): below it a
    /// cluster is "faint"; infinite with fewer than [`PSF_MIN_REF`] stars.
    #[inline]
    pub(super) fn ln_size_median(&mut self) -> f64 {
        // The ring's values are in `noise_sorted`, in order (no NaN: logarithms of positive
        // sizes), so the median is read there, as `median` of them would compute it.
        if self.noise.len() >= PSF_MIN_REF && self.noise_sorted.len() == self.noise.len() {
            let (v, mid) = (&self.noise_sorted, self.noise_sorted.len() / 2);
            if v.len() % 2 == 1 {
                v[mid].0
            } else {
                0.5 * (v[mid - 1].0 + v[mid].0)
            }
        } else if self.noise.len() >= PSF_MIN_REF {
            self.scratch_y.clear();
            self.scratch_y.extend(self.noise.iter().map(|e| e[0]).take(self.scratch_y.capacity()));
            median(&mut self.scratch_y)
        } else {
            f64::INFINITY
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::rings::sort_ring;
    use super::super::sim::*;
    use super::super::{TrackConfig, Tracker};
    use super::*;
    use crate::camera::CameraModel;

    #[test]
    fn test_nearest_reference_queries_match_full_ring_scan() {
        // Rings with many exact ties (quantised values): the sorted candidate scan must keep the
        // same K nearest as the scan of the whole ring, whatever the tie order.
        let mut rng = Lcg(17);
        for trial in 0..60 {
            let mut tr = Tracker::new(TrackConfig::default(), 8, 4).unwrap();
            let len = [2usize, 5, 9, 40, 256][trial % 5];
            let q = if trial % 3 == 0 { 0.25 } else { 1e-3 };
            for _ in 0..len {
                let v = (6.0 * rng.uniform() / q).round() * q;
                tr.psf.push([v, 0.1 + 2.0 * rng.uniform()]);
                tr.noise.push([v - 3.0, 0.01 + rng.uniform()]);
            }
            sort_ring(&tr.psf, &mut tr.sort_keys, &mut tr.psf_sorted);
            sort_ring(&tr.noise, &mut tr.sort_keys, &mut tr.noise_sorted);
            for _ in 0..40 {
                let ln_v = 7.0 * rng.uniform() - 0.5;
                let mut c = psf_cluster(10.0, 10.0, 3.0);
                c.peak = c.background + ln_v.exp();
                c.mxx = 2.0 * rng.uniform();
                c.myy = 0.0;
                let s = (ln_v - 3.0).exp();
                tr.psf_sorted_ok = true;
                tr.noise_sorted_ok = true;
                let fast = (tr.shape_of(&c), tr.noise_ref(s));
                tr.psf_sorted_ok = false;
                tr.noise_sorted_ok = false;
                let full = (tr.shape_of(&c), tr.noise_ref(s));
                assert_eq!(fast, full, "trial {trial} len {len} query {ln_v}");
            }
        }
    }

    #[test]
    fn test_knn_select_equals_nearest_by_distance_then_index() {
        // Quantised values (many exact distance ties, on one side and across the query) and
        // short lists: the set is the first k of a sort by (distance, ring index).
        let mut rng = Lcg(23);
        for trial in 0..400 {
            let len = [0usize, 1, 3, 7, 9, 12, 40, 256][trial % 8];
            let step = [0.25, 1e-3, 1.0][trial % 3];
            let mut ring: Vec<[f64; 2]> = (0..len).map(|_| [(4.0 * rng.uniform() / step).round() * step, 0.0]).collect();
            if trial % 5 == 0 {
                ring.iter_mut().for_each(|e| e[0] = 1.0);
            }
            let (mut keys, mut sorted) = (Vec::with_capacity(256), Vec::with_capacity(256));
            sort_ring(&ring, &mut keys, &mut sorted);
            for _ in 0..20 {
                let q = if rng.uniform() < 0.3 { (4.0 * rng.uniform() / step).round() * step + 0.5 * step } else { 4.0 * rng.uniform() };
                for k in [1, PSF_K, NOISE_K] {
                    let mut out = [0u16; NOISE_K];
                    let n = knn_select(&sorted, q, k, &mut out);
                    let mut got: Vec<u16> = out[..n].to_vec();
                    got.sort_unstable();
                    let mut all: Vec<(f64, u16)> = ring.iter().enumerate().map(|(i, e)| ((e[0] - q).abs(), i as u16)).collect();
                    all.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
                    let mut want: Vec<u16> = all.iter().take(k).map(|e| e.1).collect();
                    want.sort_unstable();
                    assert_eq!(got, want, "trial {trial} len {len} q {q} k {k}");
                }
            }
        }
    }

    #[test]
    fn test_median_equals_full_sort() {
        // Short (K nearest references) and long (per-frame residuals) lengths against a full
        // sort, with ties.
        let mut rng = Lcg(41);
        for trial in 0..400 {
            let n = 1 + trial % 40;
            let v: Vec<f64> = (0..n).map(|_| if rng.uniform() < 0.4 { (3.0 * rng.uniform()).round() } else { rng.gauss() }).collect();
            let mut sorted = v.clone();
            sorted.sort_by(|a, b| a.total_cmp(b));
            let expect = if n % 2 == 1 { sorted[n / 2] } else { 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]) };
            let mut buf = v.clone();
            assert_eq!(median(&mut buf).to_bits(), expect.to_bits(), "trial {trial} n {n}");
        }
        assert!(median(&mut []).is_nan());
    }

    #[test]
    fn test_robust_psf_learned_from_stars_classifies_shapes() {
        let frames = render(&Scene { n_frames: 3, hot: vec![([200.0, 150.0], 1, 0.0), ([500.0, 400.0], 2, 0.25)], ..Scene::default() });
        let cam = CameraModel::vbs();
        let mut tr = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        for f in frames.iter() {
            tr.update(&track_frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
        }
        let f = frames.last().unwrap();
        let t = tr.tracks();
        assert_eq!(t[f.hot[0]].shape, Shape::Sharp);
        // A 2-px pair: mxx + myy = 0.25 against the stars' 1.3.
        assert_eq!(t[f.hot[1]].shape, Shape::Sharp);
        // A PSF-sized cluster with the stars' width is PSF-like.
        let c = psf_cluster(300.0, 300.0, 3.0);
        assert_eq!(tr.shape_of(&c), Shape::PsfLike);
        let mut c2 = c;
        c2.mxx = 0.3;
        c2.myy = 0.3;
        assert_eq!(tr.shape_of(&c2), Shape::Intermediate);
    }
}
