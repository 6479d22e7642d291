//! Rings of learned references (paper 2.2, the robust hot-spot and "moves like a star" tests):
//! the fixed-size rings of (key, value) entries the PSF and the centroid noise are learned into,
//! and their lists sorted by key for the nearest-reference queries, kept up to date by merging
//! each frame's new entries in. In: a ring and the positions written; out: its sorted list.
//! Never allocates (buffers sized by [`super::Tracker::new`]); the plain reference is the full
//! sort [`sort_ring`], which the tests compare against.

use crate::total_order_bits;

/// Write `e` into `ring` (capacity `cap`) at position `*next`, appended while the ring is not
/// full, and advance `*next` around the ring.
#[inline]
pub(super) fn ring_push(ring: &mut Vec<[f64; 2]>, next: &mut usize, cap: usize, e: [f64; 2]) {
    if ring.len() < cap {
        ring.push(e);
    } else if let Some(slot) = ring.get_mut(*next) {
        *slot = e;
    }
    *next = (*next + 1) % cap;
}

/// Sort key of a ring entry: (value in `total_cmp` order, ring index) as one integer.
#[inline]
fn ring_key(v: f64, k: usize) -> u128 {
    ((total_order_bits(v) as u128) << 16) | (k & 0xffff) as u128
}

/// Short sort key of a ring entry: the top 48 of the 64 order bits of `ring_key`, then the
/// 16-bit index, in one `u64` (a sort of these is several times cheaper than one of `u128`).
#[inline]
fn short_key(v: f64, k: usize) -> u64 {
    (total_order_bits(v) & !0xffff) | (k & 0xffff) as u64
}

/// Sort short keys of entries of `ring` into the order of their full keys (`ring_key`).
///
/// Sorted short keys are in full order except within a run of equal top bits, which they order
/// by index instead of by the value's low bits: each such run (adjacent, and rare: values
/// within a relative 1e-11) is then sorted by the full key.
fn sort_short_keys(ring: &[[f64; 2]], keys: &mut [u64]) {
    keys.sort_unstable();
    let full = |c: u64| {
        let k = (c & 0xffff) as usize;
        ring_key(ring.get(k).map_or(f64::NAN, |e| e[0]), k)
    };
    let mut t = 1;
    while t < keys.len() {
        if keys[t - 1] >> 16 != keys[t] >> 16 {
            t += 1;
            continue;
        }
        let g0 = t - 1;
        let mut g1 = t + 1;
        while g1 < keys.len() && keys[g1] >> 16 == keys[g0] >> 16 {
            g1 += 1;
        }
        keys[g0..g1].sort_unstable_by_key(|&c| full(c));
        t = g1;
    }
}

/// [`sort_ring`] after `count` entries were written at ring positions `next0, next0 + 1, ...`
/// (modulo `cap`, the ring's capacity) into a ring whose sorted list `out` was valid before
/// (`out_ok`, and `out` as long as the ring was then, `prev_len`). The same list as a full sort:
/// the unwritten entries keep their keys and their order, so the new list is the merge of the
/// old one without the written positions and the sorted keys of the written ones. Falls back
/// to the full sort when the old list is not valid or every position was written.
#[allow(clippy::too_many_arguments)]
pub(super) fn resort_ring(
    ring: &[[f64; 2]],
    cap: usize,
    next0: usize,
    count: usize,
    prev_len: usize,
    out_ok: bool,
    keys: &mut Vec<u64>,
    out: &mut Vec<(f64, u16)>,
    scratch: &mut Vec<(f64, u16)>,
) {
    let fits = ring.len() <= cap && cap <= 1 << 16 && keys.capacity() >= cap && scratch.capacity() >= ring.len();
    if !out_ok || out.len() != prev_len || count >= cap || !fits {
        sort_ring(ring, keys, out);
        return;
    }
    if count == 0 {
        return;
    }
    keys.clear();
    // `(next0 + t) % cap` by one conditional subtraction (t < count < cap): no division per entry.
    let n0 = next0 % cap;
    for t in 0..count {
        let k = if n0 + t >= cap { n0 + t - cap } else { n0 + t };
        if let Some(e) = ring.get(k) {
            keys.push(short_key(e[0], k));
        }
    }
    sort_short_keys(ring, keys);
    // Full key of the a-th new entry; past the end one above every key (they use 80 bits).
    let new_key = |a: usize| {
        keys.get(a).map_or(u128::MAX, |&c| {
            let j = (c & 0xffff) as usize;
            ring_key(ring.get(j).map_or(f64::NAN, |e| e[0]), j)
        })
    };
    scratch.clear();
    let (mut a, mut nk) = (0usize, new_key(0));
    for &(v, k) in out.iter() {
        // Position `k` was written when its distance after `next0` around the ring is below
        // `count`.
        let k = k as usize;
        let d = if k >= next0 { k - next0 } else { k + cap - next0 };
        if d < count {
            continue;
        }
        let key = ring_key(v, k);
        while nk <= key {
            let j = (keys[a] & 0xffff) as usize;
            scratch.push((ring[j][0], j as u16));
            a += 1;
            nk = new_key(a);
        }
        scratch.push((v, k as u16));
    }
    for &c in keys.get(a..).unwrap_or(&[]) {
        let j = (c & 0xffff) as usize;
        scratch.push((ring[j][0], j as u16));
    }
    core::mem::swap(out, scratch);
}

/// The ring's first coordinates with their ring index, sorted (value, then index).
///
/// The order is that of `f64::total_cmp` then the index, sorted as plain integers: the bits of
/// the value mapped so that unsigned order is `total_cmp` order, above the 16-bit index (short
/// keys, see [`sort_short_keys`]).
pub(super) fn sort_ring(ring: &[[f64; 2]], keys: &mut Vec<u64>, out: &mut Vec<(f64, u16)>) {
    keys.clear();
    for (k, e) in ring.iter().enumerate().take(keys.capacity().min(1 << 16)) {
        keys.push(short_key(e[0], k));
    }
    sort_short_keys(ring, keys);
    out.clear();
    for &key in keys.iter() {
        let k = (key & 0xffff) as usize;
        if let (Some(e), true) = (ring.get(k), out.len() < out.capacity()) {
            out.push((e[0], k as u16));
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::sim::Lcg;
    use super::*;

    #[test]
    fn test_incremental_ring_sort_equals_full_sort() {
        // Rings filling up and wrapping, with ties, batches of every size: the merged list is
        // the full sort.
        let mut rng = Lcg(29);
        let cap = 16;
        let (mut keys, mut scratch) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
        let (mut out, mut full) = (Vec::with_capacity(cap), Vec::with_capacity(cap));
        let mut ring: Vec<[f64; 2]> = Vec::with_capacity(cap);
        let mut next = 0usize;
        let mut ok = false;
        for step in 0..400 {
            let (next0, len0) = (next, ring.len());
            let count = [0usize, 1, 3, 7, 15, 16, 20][step % 7];
            for _ in 0..count {
                let v = if rng.uniform() < 0.3 { (4.0 * rng.uniform()).round() } else { rng.gauss() };
                let v = if rng.uniform() < 0.05 { -0.0 } else { v };
                // Values equal in all but the low 16 bits: the short keys' runs.
                let v = if rng.uniform() < 0.15 { f64::from_bits(1.5f64.to_bits() ^ (65536.0 * rng.uniform()) as u64) } else { v };
                if ring.len() < cap {
                    ring.push([v, 0.0]);
                } else {
                    ring[next] = [v, 0.0];
                }
                next = (next + 1) % cap;
            }
            resort_ring(&ring, cap, next0, count, len0, ok, &mut keys, &mut out, &mut scratch);
            ok = step % 37 != 36;
            sort_ring(&ring, &mut keys, &mut full);
            let bits = |v: &Vec<(f64, u16)>| v.iter().map(|e| (e.0.to_bits(), e.1)).collect::<Vec<_>>();
            assert_eq!(bits(&out), bits(&full), "step {step}");
            let mut reference: Vec<(f64, u16)> = ring.iter().enumerate().map(|(k, e)| (e[0], k as u16)).collect();
            reference.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)));
            assert_eq!(bits(&full), bits(&reference), "step {step}: full sort");
        }
    }
}
