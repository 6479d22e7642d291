//! The seed scan (paper 2.1: a cluster holds a pixel with `I > I2`): every row, 64 pixels at a
//! time, against the high threshold of its tile; a block with no seed is passed after one
//! branch-free vector test, a block with some gives their bit mask. In: a row and the tiles'
//! keys; out: the row's masks in the seed ring. Never allocates, never panics.

use super::threshold::TileKeys;
use super::{Detector, Pixel, BLOCK, SEED_LAG, SUB};

/// True if any pixel is `>= k`: branch-free over fixed-size blocks so that it becomes vector
/// compares (about half an instruction a pixel for u16 on baseline x86-64).
#[inline(always)]
fn any_at_least<T: Pixel>(pixels: &[T], k: T) -> bool {
    // Fixed lengths let the compiler unroll into straight vector code.
    if let Ok(full) = <&[T; BLOCK]>::try_from(pixels) {
        return T::any_at_least(full, k);
    }
    if let Ok(full) = <&[T; 8]>::try_from(pixels) {
        return T::any_at_least(full, k);
    }
    // A partial block (the end of a row): whole SUB-pixel parts, then the rest.
    let mut parts = pixels.chunks_exact(SUB);
    let mut any = false;
    for part in &mut parts {
        if let Ok(full) = <&[T; SUB]>::try_from(part) {
            any |= T::any_at_least(full, k);
        }
    }
    any | T::any_at_least(parts.remainder(), k)
}

/// [`seeds_of`] of a whole block by the tile's seed key (`block.len() == BLOCK`, else no seeds):
/// one load per block instead of the tests of `seed_on` and of the threshold's special values.
#[inline(always)]
fn seeds_of_block<T: Pixel>(block: &[T], tile: TileKeys) -> u64 {
    let Ok(full) = <&[T; BLOCK]>::try_from(block) else { return 0 };
    if !T::any_seed(full, T::from_bits32(tile.seed)) {
        return 0;
    }
    T::mask_at_least(full, T::from_bits32(tile.hi))
}

/// The pixels of a block at or above the high threshold of its tile: the seeds of clusters (the
/// low threshold never exceeds the high one, so every seed is a cluster pixel).
#[inline(always)]
fn seeds_of<T: Pixel>(block: &[T], tile: TileKeys) -> u64 {
    let khi = T::from_bits32(tile.hi);
    if !(tile.seed_on && any_at_least(block, khi)) {
        return 0;
    }
    match <&[T; BLOCK]>::try_from(block) {
        Ok(full) => T::mask_at_least(full, khi),
        Err(_) => {
            // The partial block at the end of a row.
            let mut m = 0u64;
            for (i, &v) in block.iter().enumerate().take(BLOCK) {
                m |= ((v >= khi) as u64) << i;
            }
            m
        }
    }
}

impl Detector {
    /// Seed masks of row `y` (pixels above the high threshold of their tile) into its slot of
    /// the seed ring; true if there is any.
    #[inline]
    pub(super) fn scan_seeds<T: Pixel>(&mut self, row: &[T], y: usize) -> bool {
        let bpr = self.width.div_ceil(BLOCK);
        let t0 = (y / self.tile_h) * self.n_tx;
        let keys = self.tile_keys.get(t0..t0 + self.n_tx).unwrap_or(&[]);
        let slot = (y % SEED_LAG) * bpr;
        let ring = self.seed_ring.get_mut(slot..slot + bpr).unwrap_or(&mut []);
        // Whole blocks as fixed-size arrays: straight vector code with no per-block length
        // bookkeeping; the partial block at the end of the row apart.
        let blocks = row.chunks_exact(BLOCK);
        let tail = blocks.remainder();
        let n_full = row.len() / BLOCK;
        let mut any = 0u64;
        // Whole blocks by the seed keys, else by the plain test (a rare frame).
        let keyed = self.seed_keyed;
        let mut put = |r: &mut u64, block: &[T], tile: TileKeys| {
            *r = if keyed { seeds_of_block(block, tile) } else { seeds_of(block, tile) };
            any |= *r;
        };
        if keys.len() == 1 {
            let tile = keys[0];
            for (r, block) in ring.iter_mut().zip(blocks) {
                put(r, block, tile);
            }
        } else {
            // Local thresholds: one tile per block.
            for ((r, block), &tile) in ring.iter_mut().zip(blocks).zip(keys.iter()) {
                put(r, block, tile);
            }
        }
        if !tail.is_empty() {
            let tile = if keys.len() == 1 { keys.first() } else { keys.get(n_full) };
            if let (Some(r), Some(&tile)) = (ring.get_mut(n_full), tile) {
                *r = seeds_of(tail, tile);
                any |= *r;
            }
        }
        any != 0
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::Rng;

    /// The seeds of a whole block by its seed key equal a bit-by-bit test, for every pixel type,
    /// at thresholds on, between and off the values, of 0 and the type's maximum, with the tile's
    /// seeds on and off; only a zero threshold of an unsigned type has no key.
    #[test]
    fn test_whole_block_seeds_equal_a_bit_by_bit_test() {
        fn check<T: Pixel>(rng: &mut Rng, val: impl Fn(u32) -> T, max: T) {
            let zero = val(0);
            let pick = |rng: &mut Rng, n: usize| match rng.below(12) {
                0 => zero,
                1 => max,
                _ => val(rng.below(n) as u32),
            };
            for _ in 0..600 {
                let block: Vec<T> = (0..BLOCK).map(|_| pick(rng, 300)).collect();
                let hi = pick(rng, 320);
                let seed_on = rng.below(5) > 0;
                let key = T::seed_key(seed_on.then_some(hi));
                let seed = key.map_or(0, |k| k.to_bits32());
                let tile = TileKeys { hi: hi.to_bits32(), seed_on, seed, ..TileKeys::default() };
                let want = (0..BLOCK).fold(0u64, |m, i| m | (((seed_on && block[i] >= hi) as u64) << i));
                if key.is_some() {
                    assert_eq!(seeds_of_block(&block, tile), want);
                } else {
                    assert!(T::IS_INTEGER && seed_on && hi.to_bits32() == 0);
                }
                assert_eq!(seeds_of(&block, tile), want);
                // A block that is not whole has no seeds by the whole-block path.
                assert_eq!(seeds_of_block(&block[..BLOCK - 1], tile), 0);
            }
        }
        let mut rng = Rng(5);
        check::<u8>(&mut rng, |v| v.min(255) as u8, u8::MAX);
        check::<u16>(&mut rng, |v| (v * 200) as u16, u16::MAX);
        check::<f32>(&mut rng, |v| v as f32 * 0.5, f32::INFINITY);
    }
}
