//! Step 7 of [`super::FrameProcessor::process_frame`], the target report: the centre of the
//! chosen target (in robust mode corrected for a cluster cut by an ROI window edge or the image
//! border, [`crate::truncation`]) and its line of sight in J2000 (eq. 17) with the frame's
//! reported attitude. Allocates nothing.

use super::{FrameProcessor, Mode, TargetReport};
use crate::attitude;
use crate::detect::{ImageView, Pixel, ThresholdMode};
use crate::target::flags as tflags;
use crate::target::TargetChoice;
use crate::truncation::{self, Fallback, TruncationFix};
use crate::{Quat, Vec2};

impl FrameProcessor {
    /// Step 7: the report of the chosen target with its line of sight (eq. 17) under the camera
    /// attitude `q_cam` (filtered mount and telemetry); `None` without a choice, without clusters,
    /// or when the centre or the line of sight is not finite (the truncation offset is then
    /// forgotten).
    pub(super) fn report_target<T: Pixel>(&mut self, image: &ImageView<'_, T>, choice: Option<TargetChoice>, q_cam: &Quat) -> Option<TargetReport> {
        self.truncation = None;
        let target = match choice {
            Some(c) if !self.clusters.is_empty() && c.x_px.is_finite() && c.y_px.is_finite() => {
                let (x_px, y_px) = self.target_centre(image, &c);
                let r_cam = self.camera.unproject(&Vec2::new(x_px, y_px));
                let los = attitude::los_j2000(q_cam, &r_cam);
                los.iter().all(|v| v.is_finite()).then_some(TargetReport {
                    x_px,
                    y_px,
                    los_j2000: los,
                    confidence: c.confidence,
                    flags: c.flags,
                    cluster: c.cluster,
                })
            }
            _ => None,
        };
        if target.is_none() {
            self.truncation_offset = None;
        }
        target
    }

    /// The reported centre of the choice, pixels: the truncation-corrected centre when the
    /// correction applies, the choice's position shifted by the last measured correction when it
    /// comes from the selector's motion model, else the choice's eq. 1 centroid.
    fn target_centre<T: Pixel>(&mut self, image: &ImageView<'_, T>, c: &TargetChoice) -> (f64, f64) {
        if c.flags & (tflags::MERGED_STAR | tflags::COASTED) != 0 {
            // The selector's motion model runs on eq. 1 centroids: its position carries
            // the truncation bias of the frames before, which the last correction measured.
            let d = self.truncation_offset.unwrap_or([0.0, 0.0]);
            (c.x_px + d[0], c.y_px + d[1])
        } else {
            match self.truncation_fix(image, c) {
                Some(Ok(fix)) if fix.x_px.is_finite() && fix.y_px.is_finite() => {
                    self.truncation_offset = Some([fix.x_px - c.x_px, fix.y_px - c.y_px]);
                    (fix.x_px, fix.y_px)
                }
                _ => {
                    self.truncation_offset = None;
                    (c.x_px, c.y_px)
                }
            }
        }
    }

    /// Robust mode: the truncation-aware centre ([`crate::truncation`]) of the chosen target when
    /// its cluster touches exact zeros or the image border and the choice is that cluster's eq. 1
    /// centroid (not a merged or coasted position); records the outcome. `None` when not tried.
    fn truncation_fix<T: Pixel>(&mut self, image: &ImageView<'_, T>, choice: &TargetChoice) -> Option<Result<TruncationFix, Fallback>> {
        if self.config.mode != Mode::Robust
            || choice.flags & (tflags::TRUNCATED | tflags::IMAGE_BORDER) == 0
            || choice.flags & (tflags::MERGED_STAR | tflags::COASTED) != 0
        {
            return None;
        }
        let c = self.clusters.get(choice.cluster? as usize)?;
        if c.x != choice.x_px || c.y != choice.y_px {
            return None;
        }
        let d = &self.config.detect;
        let threshold = match d.threshold {
            ThresholdMode::Fixed => d.i1,
            ThresholdMode::Auto => {
                let (b, sigma) = self.detector.background_at(c.x, c.y);
                b + d.k_low * sigma
            }
        };
        let out = truncation::truncation_centre(image, c, threshold, self.camera.saturation, self.camera.fy / self.camera.fx);
        self.truncation = Some(out);
        Some(out)
    }
}
