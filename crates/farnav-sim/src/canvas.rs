//! A frame drawn and read out in place: the expected-signal image kept from frame to frame with
//! a note of which blocks of pixels a stamp reached.
//!
//! [`draw_stamps`](crate::draw_stamps) into a fresh image and [`read_out`](crate::read_out) of
//! it touch every pixel three times (zeroing, the readout's read of the signal, the stamps'
//! scattered adds into a frame larger than the cache). Stars cover a tenth of a far-range
//! frame: the canvas reads out every block no stamp reached straight from the background's
//! table, and keeps what is drawn aside until the readout, which adds it into the image a band
//! of rows at a time, reads the band and zeroes it while it is in the cache. The draws and
//! their order are those of `read_out`, and every pixel's sum is added in drawing order, so a
//! canvas gives the same frame as `draw_stamps` + `read_out` for the same seed.

use crate::detector::{read_out, read_out_banded, Blocks, Readout, BAND_ROWS};
use crate::stamps::{render_stamps, Source, Stamp};
use crate::SimError;

/// Something drawn but not yet added into the image: `width` x `height` values of `pool` from
/// `at` on (row-major, DN), with the top-left at column `x0`, row `y0`.
#[derive(Debug, Clone, Copy)]
struct Pending {
    x0: i64,
    y0: i64,
    width: usize,
    height: usize,
    at: usize,
}

/// The expected signal of one frame, DN, row-major `width` x `height`, with the blocks it may
/// be non-zero in.
#[derive(Debug, Clone)]
pub struct Canvas {
    width: usize,
    height: usize,
    /// The whole image: only filled when asked for ([`Canvas::signal`]) or for a readout on a
    /// background that varies; `flushed` says it may hold signal.
    signal: Vec<f64>,
    flushed: bool,
    /// One band of rows of the image, what a readout on a flat background completes and reads
    /// at a time (zero between readouts).
    band: Vec<f64>,
    blocks: Blocks,
    /// Stamps and patches drawn but not yet added into an image, in drawing order.
    pending: Vec<Pending>,
    pool: Vec<f64>,
}

/// Columns (or rows) `lo..lo + n` clipped to `0..max`, in i128 so that no offset overflows.
fn clip(lo: i64, n: usize, max: usize) -> (usize, usize) {
    let a = (lo as i128).clamp(0, max as i128) as usize;
    let b = (lo as i128 + n as i128).clamp(0, max as i128) as usize;
    (a, b)
}

impl Canvas {
    /// An empty canvas.
    pub fn new(width: usize, height: usize) -> Self {
        Canvas {
            width,
            height,
            signal: vec![0.0; width * height],
            flushed: false,
            band: vec![0.0; width * BAND_ROWS.min(height)],
            blocks: Blocks::new(width, height),
            pending: Vec::new(),
            pool: Vec::new(),
        }
    }

    /// Width and height, px.
    pub fn size(&self) -> (usize, usize) {
        (self.width, self.height)
    }

    /// The expected signal drawn so far, DN. Completing it costs the readout of this frame its
    /// bands: it then reads the whole image (the same frame).
    pub fn signal(&mut self) -> &[f64] {
        add_rows(&mut self.signal, self.width, &self.pending, &self.pool, 0, self.height, 0);
        self.pending.clear();
        self.pool.clear();
        self.flushed = true;
        &self.signal
    }

    /// Set `values` aside for the readout and mark the blocks it reaches; nothing if it lies
    /// outside the frame.
    fn push(&mut self, x0: i64, y0: i64, width: usize, height: usize, values: &[f64]) {
        let (xa, xb) = clip(x0, width, self.width);
        let (ya, yb) = clip(y0, height, self.height);
        if xa >= xb || ya >= yb {
            return;
        }
        self.blocks.mark(xa, xb, ya, yb);
        self.pending.push(Pending { x0, y0, width, height, at: self.pool.len() });
        self.pool.extend_from_slice(values);
    }

    /// Add a batch of stamps ([`draw_stamps`](crate::draw_stamps)); each stamp's peak, DN.
    pub fn draw_stamps(
        &mut self,
        sources: &[Source],
        sigma_px: f64,
        offsets: &[(f64, f64)],
        defocus_radius_px: f64,
        max_blur_steps: usize,
    ) -> Result<Vec<f64>, SimError> {
        render_stamps(sources, sigma_px, offsets, defocus_radius_px, max_blur_steps, |st: &Stamp<'_>| {
            self.push(st.x0, st.y0, st.size, st.size, st.values)
        })
    }

    /// Add `patch` (row-major, `patch_width` x `patch_height`, DN) with its top-left pixel at
    /// column `x0`, row `y0`, clipped at the frame's borders (the part outside is dropped), and
    /// mark the blocks it reached. For a source drawn elsewhere and changed before it lands,
    /// such as a target clipped at full well. A patch of the wrong length or with a value that
    /// is not finite is an error, and the canvas is left as it was.
    pub fn add_patch(
        &mut self,
        patch: &[f64],
        patch_width: usize,
        patch_height: usize,
        x0: i64,
        y0: i64,
    ) -> Result<(), SimError> {
        let expected = patch_width.checked_mul(patch_height).ok_or(SimError::Length {
            what: "patch",
            expected: usize::MAX,
            got: patch.len(),
        })?;
        if patch.len() != expected {
            return Err(SimError::Length { what: "patch", expected, got: patch.len() });
        }
        if let Some(&v) = patch.iter().find(|v| !v.is_finite()) {
            return Err(SimError::Parameter { what: "patch value", value: v });
        }
        self.push(x0, y0, patch_width, patch_height, patch);
        Ok(())
    }

    /// Read the frame out ([`read_out`](crate::read_out)) and clear the canvas for the next.
    pub fn read_out(
        &mut self,
        p: &Readout,
        vignetting: Option<&[f64]>,
        static_bg: Option<&[f64]>,
        hot: &[(usize, usize, f64)],
        seed: u64,
    ) -> Result<Vec<u16>, SimError> {
        let (w, h) = (self.width, self.height);
        let frame = if vignetting.is_none() && static_bg.is_none() && !self.flushed {
            let (pending, pool) = (&self.pending, &self.pool);
            read_out_banded(&mut self.band, w, h, p, hot, seed, &mut self.blocks, |band, y0, y1| {
                add_rows(band, w, pending, pool, y0, y1, y0)
            })
        } else {
            read_out(self.signal(), w, h, p, vignetting, static_bg, hot, seed)
        };
        // What a banded readout left (nothing after success), or what is left after an error.
        self.clear();
        frame
    }

    /// Nothing drawn, nothing left in the images or marked.
    #[cfg(test)]
    fn is_clear(&self) -> bool {
        self.pending.is_empty()
            && self.pool.is_empty()
            && self.signal.iter().chain(&self.band).all(|&v| v == 0.0)
            && !self.blocks.touched.iter().any(|&t| t)
    }

    /// Zero what was drawn.
    pub fn clear(&mut self) {
        self.pending.clear();
        self.pool.clear();
        let flushed = std::mem::take(&mut self.flushed);
        if !std::mem::take(&mut self.blocks.any) {
            return;
        }
        let per_row = self.blocks.per_row;
        for (k, t) in self.blocks.touched.iter_mut().enumerate() {
            if std::mem::take(t) && flushed {
                let (y, b) = (k / per_row, k % per_row);
                let lo = y * self.width + b * crate::detector::BLOCK_PX;
                let hi = (lo + crate::detector::BLOCK_PX).min((y + 1) * self.width);
                self.signal[lo..hi].fill(0.0);
            }
        }
    }
}

/// Add the rows `y0..y1` of the frame of everything `pending` into `dst` (row-major, `width`
/// wide, its first row the frame's row `dst_row0`), in drawing order.
fn add_rows(dst: &mut [f64], width: usize, pending: &[Pending], pool: &[f64], y0: usize, y1: usize, dst_row0: usize) {
    let height = dst_row0 + dst.len() / width.max(1);
    for q in pending {
        let (xa, xb) = clip(q.x0, q.width, width);
        let (ya, yb) = clip(q.y0, q.height, height);
        let (ya, yb) = (ya.max(y0), yb.min(y1));
        // Offsets into the values: both are within the item, which reaches the frame.
        let c0 = (xa as i128 - q.x0 as i128) as usize;
        for y in ya..yb {
            let r = (y as i128 - q.y0 as i128) as usize;
            let src = &pool[q.at + r * q.width + c0..q.at + r * q.width + c0 + (xb - xa)];
            let row = (y - dst_row0) * width;
            for (d, &v) in dst[row + xa..row + xb].iter_mut().zip(src) {
                *d += v;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::{draw_stamps, read_out, CosmicRays};

    fn params() -> Readout {
        Readout {
            gain_dn_per_e: 1.5,
            read_noise_dn: 2.0,
            bias_dn: 10.0,
            sky_dn: 20.0,
            dark_dn: 5.0,
            saturation: 4095.0,
            cosmic: CosmicRays { per_frame: 4.0, dn: 1500.0, max_len_px: 6.0 },
        }
    }

    fn sources(k: usize) -> Vec<Source> {
        // Streaks all over the frame, some across its borders, one not finite.
        let mut v: Vec<Source> = (0..60)
            .map(|i| {
                let x = -3.0 + ((i * 37 + k * 11) % 110) as f64 * 0.93;
                let y = -2.0 + ((i * 53 + k * 7) % 75) as f64 * 0.97;
                Source { x_start: x, y_start: y, x_end: x + 2.6, y_end: y + 0.4, total_dn: 20.0 + 30.0 * i as f64 }
            })
            .collect();
        v.push(Source { x_start: f64::NAN, y_start: 1.0, x_end: 2.0, y_end: 1.0, total_dn: 5.0 });
        v
    }

    #[test]
    fn a_canvas_gives_the_frame_of_draw_stamps_and_read_out() {
        let (w, h) = (101, 70); // not a multiple of the block
        let hot = [(0, 0, 300.0), (100, 69, 40.0), (17, 33, 90.0), (17, 33, 10.0)];
        let vig: Vec<f64> = (0..w * h).map(|i| 1.0 - 0.2 * ((i % w) as f64 / w as f64)).collect();
        // `canvas` is read out band by band (frame 3, vignetted, whole); `shown` is asked for its
        // signal first, which completes it, and is then read out whole.
        let (mut canvas, mut shown) = (Canvas::new(w, h), Canvas::new(w, h));
        for frame in 0..6 {
            let vignetting = if frame == 3 { Some(vig.as_slice()) } else { None };
            let src = sources(frame);
            let mut img = vec![0.0; w * h];
            let a = draw_stamps(&mut img, w, h, &src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
            let b = canvas.draw_stamps(&src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
            shown.draw_stamps(&src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
            assert_eq!(a, b);
            assert_eq!(shown.signal(), img.as_slice());
            let seed = 40 + frame as u64;
            let want = read_out(&img, w, h, &params(), vignetting, None, &hot, seed).unwrap();
            let got = canvas.read_out(&params(), vignetting, None, &hot, seed).unwrap();
            assert_eq!(got, want, "frame {frame}");
            assert_eq!(shown.read_out(&params(), vignetting, None, &hot, seed).unwrap(), want);
            // Cleared for the next frame.
            assert!(canvas.is_clear() && shown.is_clear());
        }
    }

    #[test]
    fn a_patch_adds_clipped_and_its_blocks_are_read_and_cleared() {
        let (w, h) = (53, 40);
        let (pw, ph) = (7, 5);
        let patch: Vec<f64> = (0..pw * ph).map(|i| 100.0 + 10.0 * i as f64).collect();
        // Inside, across the left/top corner, across the right/bottom corner, fully outside.
        let places = [(20, 11), (-3, -2), (50, 37), (60, 5), (-7, 0), (i64::MIN, i64::MAX)];
        let mut canvas = Canvas::new(w, h);
        let mut want = vec![0.0; w * h];
        for &(x0, y0) in &places {
            canvas.add_patch(&patch, pw, ph, x0, y0).unwrap();
            for r in 0..ph as i64 {
                for c in 0..pw as i64 {
                    let (x, y) = (x0.saturating_add(c), y0.saturating_add(r));
                    if (0..w as i64).contains(&x) && (0..h as i64).contains(&y) {
                        want[y as usize * w + x as usize] += patch[(r as usize) * pw + c as usize];
                    }
                }
            }
        }
        assert_eq!(canvas.signal(), want.as_slice());
        // A stamp on top adds as it would on an image.
        let src = [Source { x_start: 22.0, y_start: 12.0, x_end: 23.0, y_end: 12.5, total_dn: 900.0 }];
        draw_stamps(&mut want, w, h, &src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        canvas.draw_stamps(&src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        assert_eq!(canvas.signal(), want.as_slice());
        // The patch's blocks are read (the same frame as a full readout) and cleared after,
        // band by band as well as whole.
        let want_frame = read_out(&want, w, h, &params(), None, None, &[], 7).unwrap();
        assert_eq!(canvas.read_out(&params(), None, None, &[], 7).unwrap(), want_frame);
        assert!(canvas.is_clear());
        for &(x0, y0) in &places {
            canvas.add_patch(&patch, pw, ph, x0, y0).unwrap();
        }
        canvas.draw_stamps(&src, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        assert_eq!(canvas.read_out(&params(), None, None, &[], 7).unwrap(), want_frame);
        assert!(canvas.is_clear());
    }

    #[test]
    fn a_bad_patch_is_an_error_and_changes_nothing() {
        let mut canvas = Canvas::new(20, 10);
        assert_eq!(
            canvas.add_patch(&[1.0; 5], 2, 3, 0, 0),
            Err(SimError::Length { what: "patch", expected: 6, got: 5 })
        );
        assert!(canvas.add_patch(&[1.0; 5], usize::MAX, 2, 0, 0).is_err());
        assert!(canvas.add_patch(&[1.0, f64::NAN, 1.0, 1.0], 2, 2, 0, 0).is_err());
        assert!(canvas.add_patch(&[1.0, f64::INFINITY], 2, 1, 0, 0).is_err());
        assert!(canvas.signal().iter().all(|&v| v == 0.0));
        canvas.add_patch(&[], 0, 0, 3, 3).unwrap();
        canvas.add_patch(&[], 0, 4, 3, 3).unwrap();
        assert!(canvas.signal().iter().all(|&v| v == 0.0));
    }

    #[test]
    fn bad_arguments_are_errors_and_leave_the_canvas_clear() {
        let mut canvas = Canvas::new(20, 10);
        assert!(canvas.draw_stamps(&sources(0), 0.0, &[(0.0, 0.0)], 0.0, 64).is_err());
        canvas.draw_stamps(&sources(0), 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        let mut p = params();
        p.gain_dn_per_e = 0.0;
        assert!(canvas.read_out(&p, None, None, &[], 1).is_err());
        assert!(canvas.signal().iter().all(|&v| v == 0.0));
        assert!(canvas.read_out(&params(), Some(&[1.0; 3]), None, &[], 1).is_err());
    }
}
