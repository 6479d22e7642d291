//! The column index of the gated linking (paper 2.2, eq. 9 gates): the current clusters sorted
//! by x (a radix sort, shared with star identification) and cut into buckets of equal width, so
//! that each prediction finds the clusters within the position gate without a search. In: the
//! frame's clusters; out: `col_by_x`, `col_xy`, `col_bucket`. Never allocates (buffers sized by
//! [`Tracker::new`]); the plain reference of the sort is a comparison sort (tests).

use super::Tracker;
use crate::detect::Cluster;
use crate::total_order_bits;

/// Bucket of `x` in the column index of [`Tracker::sort_columns`]: `(x - x0) * inv` rounded
/// down, within `0..=nb` (the cast saturates, NaN gives 0).
#[inline]
pub(super) fn col_bucket_of(x: f64, x0: f64, inv: f64, nb: usize) -> usize {
    (((x - x0) * inv) as usize).min(nb)
}

/// Indices of the clusters with a finite centre, sorted by (x, index), into `out` (cleared; at
/// most the capacity of `keys`, `tmp` and `out`, which should hold every cluster). The keys are
/// integers: the bits of x mapped so that unsigned order is `total_cmp` order, above the index;
/// `tmp` is the radix sort's second buffer.
///
/// A comparison sort of a frame's ~160 keys mispredicts about every other comparison; here a
/// stable two-pass radix sort on a 16-bit prefix of the key's offset from the smallest (monotone
/// in the key, and spread over the frame's range) leaves the keys in order up to runs of equal
/// prefixes, which an insertion pass then sorts with a predictable branch per key.
pub fn clusters_by_x(clusters: &[Cluster], keys: &mut Vec<u128>, tmp: &mut Vec<u128>, out: &mut Vec<u32>) {
    keys.clear();
    let cap = keys.capacity().min(tmp.capacity()).min(out.capacity());
    for (j, c) in clusters.iter().enumerate() {
        if c.x.is_finite() && c.y.is_finite() && keys.len() < cap {
            keys.push(((total_order_bits(c.x) as u128) << 32) | j as u128);
        }
    }
    let n = keys.len();
    let x_of = |k: u128| (k >> 32) as u64;
    let lo = keys.iter().map(|&k| x_of(k)).min().unwrap_or(0);
    let hi = keys.iter().map(|&k| x_of(k)).max().unwrap_or(0);
    let shift = (64 - (hi - lo).leading_zeros()).saturating_sub(16);
    let prefix = |k: u128| ((x_of(k) - lo) >> shift) as usize;
    let mut hist = [[0u32; 256]; 2];
    for &k in keys.iter() {
        let p = prefix(k);
        hist[0][p & 0xff] += 1;
        hist[1][(p >> 8) & 0xff] += 1;
    }
    tmp.clear();
    tmp.resize(n, 0);
    let (mut src, mut dst) = (keys, tmp);
    for (b, h) in hist.iter().enumerate() {
        let digit = |k: u128| (prefix(k) >> (8 * b)) & 0xff;
        if src.first().is_none_or(|&k| h[digit(k)] as usize == n) {
            continue;
        }
        let mut pos = [0u32; 256];
        let mut acc = 0;
        for (p, &c) in pos.iter_mut().zip(h.iter()) {
            *p = acc;
            acc += c;
        }
        for &k in src.iter() {
            let p = &mut pos[digit(k)];
            if let Some(slot) = dst.get_mut(*p as usize) {
                *slot = k;
            }
            *p += 1;
        }
        core::mem::swap(&mut src, &mut dst);
    }
    for i in 1..n {
        let k = src[i];
        let mut m = i;
        while m > 0 && src[m - 1] > k {
            src[m] = src[m - 1];
            m -= 1;
        }
        src[m] = k;
    }
    out.clear();
    out.extend(src.iter().map(|&k| (k & 0xffff_ffff) as u32));
}

impl Tracker {
    /// The first `n` clusters with a finite centre into `col_by_x`, sorted by (x, index), and
    /// their centres into `col_xy`: once per frame for both linking passes ([`clusters_by_x`], or
    /// the caller's `x_order` when it holds valid indices). Then the bucket index of the x range
    /// (about one column per bucket), so that [`Tracker::fill_sparse`] finds the first column
    /// at or beyond an x without a binary search.
    pub(super) fn sort_columns(&mut self, clusters: &[Cluster], n: usize, x_order: &[u32]) {
        if x_order.is_empty() || x_order.len() > n || x_order.iter().any(|&j| j as usize >= n) {
            let clusters = &clusters[..n.min(self.col_keys.capacity())];
            clusters_by_x(clusters, &mut self.col_keys, &mut self.col_keys_tmp, &mut self.col_by_x);
        } else {
            self.col_by_x.clear();
            self.col_by_x.extend_from_slice(&x_order[..x_order.len().min(self.col_by_x.capacity())]);
        }
        self.col_xy.clear();
        for &j in &self.col_by_x {
            let c = &clusters[j as usize];
            self.col_xy.push([c.x, c.y]);
        }
        let len = self.col_xy.len();
        let nb = len.min(self.col_bucket.len().saturating_sub(1));
        let (x0, x1) = match (self.col_xy.first(), self.col_xy.last()) {
            (Some(a), Some(b)) => (a[0], b[0]),
            _ => (0.0, 0.0),
        };
        let inv = nb as f64 / (x1 - x0);
        // A zero or non-finite width puts every column into bucket 0: a plain scan, still exact.
        let inv = if inv.is_finite() && inv > 0.0 { inv } else { 0.0 };
        (self.col_x0, self.col_inv_bw, self.col_nb) = (x0, inv, nb);
        // `bucket` is monotone in x (each rounding step is), so every column before
        // `col_bucket[bucket(x)]` lies below x: the lookup never skips a column at or beyond x.
        let mut b = 0usize;
        for (k, p) in self.col_xy.iter().enumerate() {
            let bk = col_bucket_of(p[0], x0, inv, nb);
            while b <= bk {
                self.col_bucket[b] = k as u32;
                b += 1;
            }
        }
        while b <= nb {
            self.col_bucket[b] = len as u32;
            b += 1;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_clusters_by_x_equals_a_sort_of_the_keys() {
        let mut s: u64 = 0x2545_f491_4f6c_dd1d;
        let mut next = || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        let special = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY, 0.0, -0.0, -3.5, 751.5, 1e-300, 396.0];
        for round in 0..200 {
            let n = [0, 1, 2, 7, 160, 300][round % 6];
            let clusters: Vec<Cluster> = (0..n)
                .map(|_| {
                    let r = next();
                    let x = match r % 8 {
                        0 => special[(r >> 8) as usize % special.len()],
                        // Ties in x, and keys differing in one low byte only.
                        1 => 100.0 + ((r >> 8) % 4) as f64,
                        2 => f64::from_bits(0x4079_0000_0000_0000 | ((r >> 8) & 0xff)),
                        _ => -1.0 + 754.0 * ((r >> 11) as f64 / (1u64 << 53) as f64),
                    };
                    let y = if r % 29 == 0 { f64::NAN } else { 1.0 };
                    Cluster { x, y, ..Cluster::default() }
                })
                .collect();
            // A capacity below the count exercises the cut.
            for cap in [n.max(1), (n / 2).max(1)] {
                // Reference: the first `cap` finite clusters, sorted by (x total order, index).
                let mut want: Vec<(u64, usize)> = (0..n)
                    .filter(|&j| clusters[j].x.is_finite() && clusters[j].y.is_finite())
                    .take(cap)
                    .map(|j| (total_order_bits(clusters[j].x), j))
                    .collect();
                want.sort_unstable();
                let want: Vec<u32> = want.into_iter().map(|(_, j)| j as u32).collect();
                let (mut k2, mut t2, mut o2) = (Vec::with_capacity(cap), Vec::with_capacity(cap), Vec::with_capacity(cap));
                clusters_by_x(&clusters, &mut k2, &mut t2, &mut o2);
                assert_eq!(o2, want, "round {round} cap {cap}");
                assert!(k2.capacity() == cap && t2.capacity() == cap && o2.capacity() == cap);
            }
        }
    }
}
