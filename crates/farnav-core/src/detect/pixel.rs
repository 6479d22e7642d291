//! The pixel types the detector reads without conversion (paper 2.1: `I = value / saturation`).
//! In: raw u8, u16 or f32 values; out: their codes, threshold keys in the pixel's own type, and
//! branch-free block tests and bit masks for the seed scan. Never allocates, never panics.

use super::BLOCK;

/// A pixel type the core reads without conversion.
pub trait Pixel: Copy + PartialOrd + Send + Sync + 'static {
    /// Every value of the type is an integer in 0..=65535 (a counting histogram applies).
    const IS_INTEGER: bool = false;
    /// The raw value as f32 (no scaling).
    fn to_f32(self) -> f32;
    /// True for exact zero (ROI products are exactly 0 outside their windows).
    fn is_zero(self) -> bool;
    /// The smallest value of the type strictly above `t` (raw units), `None` if there is none,
    /// so that `v > t` is `v >= first_above(t)` evaluated in the pixel's own type.
    fn first_above(t: f64) -> Option<Self>;
    /// Lossless 32-bit code of the value (per-tile thresholds are stored type-independently).
    fn to_bits32(self) -> u32;
    /// Inverse of [`Pixel::to_bits32`].
    fn from_bits32(bits: u32) -> Self;
    /// The value as a count of a 65536-bin histogram: `Some` for every u8/u16, and for f32
    /// values that are integers in 0..=65535 (so that a float frame holding integers is
    /// estimated exactly like the integer frame).
    fn as_count(self) -> Option<u32>;
    /// True if any of `pixels` is `>= k`. Written branch-free so it vectorises; integer types
    /// override it with an OR of saturating differences (two vector operations per register).
    #[inline(always)]
    fn any_at_least(pixels: &[Self], k: Self) -> bool {
        let mut any = false;
        for &v in pixels {
            any |= v >= k;
        }
        any
    }
    /// The key of [`Pixel::any_seed`] for the threshold `k` (`None`: nothing is a seed), `None`
    /// if the type has no key for it.
    #[inline]
    fn seed_key(k: Option<Self>) -> Option<Self> {
        k
    }
    /// True if any of `block` is a seed by `key` (from [`Pixel::seed_key`] of the threshold `k`:
    /// `v >= k`), without a test of `k`'s special values.
    #[inline(always)]
    fn any_seed(block: &[Self; BLOCK], key: Self) -> bool {
        Self::any_at_least(block, key)
    }
    /// Bit `i` set where `block[i] >= k`.
    #[inline(always)]
    fn mask_at_least(block: &[Self; BLOCK], k: Self) -> u64 {
        let mut bytes = [0u8; BLOCK];
        for (b, &v) in bytes.iter_mut().zip(block.iter()) {
            *b = (v >= k) as u8;
        }
        pack_bits(&bytes)
    }
}

/// 64 bytes of 0 or 1 as the bits of a u64 (byte `i` to bit `i`), eight bytes at a time by one
/// multiply: with bytes `b_j` in {0, 1}, the top byte of `w * 0x0102_0408_1020_4080` is
/// `sum b_j 2^j`, without carries. The compares that make the bytes vectorise; a bit-per-pixel
/// loop does not.
#[inline(always)]
fn pack_bits(bytes: &[u8; BLOCK]) -> u64 {
    let mut m = 0u64;
    for (j, oct) in bytes.chunks_exact(8).enumerate() {
        let mut w = 0u64;
        for (i, &b) in oct.iter().enumerate() {
            w |= (b as u64) << (8 * i);
        }
        m |= (w.wrapping_mul(0x0102_0408_1020_4080) >> 56) << (8 * j);
    }
    m
}

/// `v >= k` for some `v` of an unsigned integer slice: with `k > 0`, `v >= k` iff
/// `v -sat (k - 1) != 0`, so the test is an OR of saturating differences.
macro_rules! any_at_least_unsigned {
    ($t:ty) => {
        #[inline(always)]
        fn any_at_least(pixels: &[$t], k: $t) -> bool {
            if k == 0 {
                return !pixels.is_empty();
            }
            let km1 = k - 1;
            let mut acc: $t = 0;
            for &v in pixels {
                acc |= v.saturating_sub(km1);
            }
            acc != 0
        }
        /// `k - 1`, so that the seeds are the pixels above it; `MAX` leaves none, and `k = 0`
        /// (every pixel) has no key.
        #[inline]
        fn seed_key(k: Option<$t>) -> Option<$t> {
            k.map_or(Some(<$t>::MAX), |k| k.checked_sub(1))
        }
        #[inline(always)]
        fn any_seed(block: &[$t; BLOCK], key: $t) -> bool {
            let mut acc: $t = 0;
            for &v in block {
                acc |= v.saturating_sub(key);
            }
            acc != 0
        }
    };
}

/// `floor(t) + 1` clamped below at 0, `None` above `max` (smallest integer strictly above t).
#[inline]
fn first_integer_above(t: f64, max: f64) -> Option<f64> {
    if t.is_nan() {
        return None;
    }
    if t < 0.0 {
        return Some(0.0);
    }
    if t >= max {
        return None;
    }
    // t in [0, max): the cast truncates, which is the floor (f64::floor is a libm call on baseline x86-64).
    Some((t as u64) as f64 + 1.0)
}

/// `Pixel` for an unsigned integer type: raw values compare as integers.
macro_rules! impl_unsigned_pixel {
    ($t:ty) => {
        impl Pixel for $t {
            const IS_INTEGER: bool = true;
            #[inline]
            fn to_f32(self) -> f32 {
                self as f32
            }
            #[inline]
            fn is_zero(self) -> bool {
                self == 0
            }
            #[inline]
            fn first_above(t: f64) -> Option<Self> {
                first_integer_above(t, <$t>::MAX as f64).map(|f| f as $t)
            }
            #[inline]
            fn to_bits32(self) -> u32 {
                self as u32
            }
            #[inline(always)]
            fn as_count(self) -> Option<u32> {
                Some(self as u32)
            }
            #[inline]
            fn from_bits32(bits: u32) -> Self {
                bits as $t
            }
            any_at_least_unsigned!($t);
        }
    };
}

impl_unsigned_pixel!(u8);

impl_unsigned_pixel!(u16);

impl Pixel for f32 {
    #[inline]
    fn to_f32(self) -> f32 {
        self
    }
    #[inline]
    fn is_zero(self) -> bool {
        self == 0.0
    }
    fn first_above(t: f64) -> Option<Self> {
        if t.is_nan() {
            return None;
        }
        let k = t as f32; // nearest, saturating to +-inf
        let k = if (k as f64) > t { k } else { next_up_f32(k) };
        if k == f32::INFINITY || k.is_nan() {
            None
        } else {
            Some(k)
        }
    }
    #[inline]
    fn to_bits32(self) -> u32 {
        self.to_bits()
    }
    #[inline(always)]
    fn as_count(self) -> Option<u32> {
        // The cast saturates (NaN to 0): the round trip tells integers in range from the rest.
        let u = self as u32;
        (u <= 0xFFFF && u as f32 == self).then_some(u)
    }
    #[inline]
    fn from_bits32(bits: u32) -> Self {
        f32::from_bits(bits)
    }
    /// `k`, or NaN (below nothing) for no seeds.
    #[inline]
    fn seed_key(k: Option<Self>) -> Option<Self> {
        Some(k.unwrap_or(f32::NAN))
    }
}

/// The next representable f32 above `k` (`f32::next_up`, kept local for the MSRV).
fn next_up_f32(k: f32) -> f32 {
    if k.is_nan() || k == f32::INFINITY {
        return k;
    }
    if k == 0.0 {
        return f32::from_bits(1);
    }
    let bits = k.to_bits();
    if k > 0.0 {
        f32::from_bits(bits + 1)
    } else {
        f32::from_bits(bits - 1)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn test_pixel_first_above_is_strictly_above() {
        assert_eq!(u16::first_above(99.5), Some(100));
        assert_eq!(u16::first_above(100.0), Some(101));
        assert_eq!(u16::first_above(-3.0), Some(0));
        assert_eq!(u16::first_above(65534.5), Some(65535));
        assert_eq!(u16::first_above(65535.0), None);
        assert_eq!(u16::first_above(f64::NAN), None);
        assert_eq!(u8::first_above(254.9), Some(255));
        assert_eq!(u8::first_above(255.0), None);
        for t in [0.1, 1.0, 123.456, -2.5, 1e-30, 3.4e38] {
            let k = f32::first_above(t).unwrap();
            assert!((k as f64) > t, "{t}");
            assert!((next_down(k) as f64) <= t, "{t}: {k} is not the first above");
        }
        assert_eq!(f32::first_above(f64::INFINITY), None);
        assert_eq!(f32::first_above(1e39), None);
    }

    fn next_down(k: f32) -> f32 {
        -next_up_f32(-k)
    }
}
