//! Hot spots (paper 2.2, the hot-spot rule after eq. 10; robust evidence): the persistent
//! hot-pixel map (the user's list and the learned entries, looked up by x), the evidence that a
//! static cluster does not move with the camera, and the rules that flag a cluster hot. In: a
//! track's link and shape; out: its hot and hot-suspect flags and new map entries. Never
//! allocates (a full map is reported in [`TrackStats::hot_overflow`]); the plain reference of
//! the lookup is a scan of every entry (tests).

use super::{finite2, norm2, ClusterTrack, HotspotMethod, LinkMethod, Shape, State, TrackConfig, TrackStats, Tracker};
use crate::detect::Cluster;

/// One entry of the hot-pixel map.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct HotEntry {
    x: f64,
    y: f64,
    user: bool,
}

/// Displacement of a fixed inertial direction that counts as "the stars move", pixels.
const STARS_MOVE_PX: f64 = 0.5;

/// Hot-pixel evidence of a track linked from `p` with image displacement `d` (length `dn`) while
/// a star at `p` moved by `a`, for a cluster of shape `shape`: the static run, moved frames and
/// evidence score into `s` and `t`. Returns (static this frame, moving now: then never hot).
#[allow(clippy::too_many_arguments)]
#[inline]
pub(super) fn hot_evidence(p: &State, shape: Shape, dn: f64, d: [f64; 2], a: [f64; 2], cfg: &TrackConfig, s: &mut State, t: &mut ClusterTrack) -> (bool, bool) {
    let mut moving_now = false;
    let is_static = dn <= cfg.static_tol_px;
    s.hot_latched = p.hot_latched;
    if is_static {
        t.static_run = p.static_run.saturating_add(1);
        t.moved_frames = p.moved_frames;
        let jitter = if p.has_da {
            let r = [(d[0] - a[0]) - p.da[0], (d[1] - a[1]) - p.da[1]];
            norm2(r[0], r[1])
        } else {
            0.0
        };
        let stars_move = norm2(a[0], a[1]) >= STARS_MOVE_PX;
        s.hot_score = match shape {
            Shape::Sharp => p.hot_score + 2.0,
            Shape::PsfLike => 0.0,
            Shape::Intermediate if stars_move || jitter >= cfg.jitter_min_px => p.hot_score + 1.0,
            _ => p.hot_score,
        };
    } else {
        t.static_run = 0;
        t.moved_frames = p.moved_frames.saturating_add(1);
        s.hot_score = 0.0;
        moving_now = dn > 4.0 * cfg.static_tol_px && t.moved_frames >= 2;
        if moving_now {
            s.hot_latched = false;
        }
    }
    s.has_da = true;
    s.da = [d[0] - a[0], d[1] - a[1]];
    (is_static, moving_now)
}

impl Tracker {
    /// Seed the persistent hot-pixel map with the user's list (pixels). Replaces the entries of
    /// an earlier user list and keeps the learned ones; non-finite entries are skipped. Entries
    /// beyond the map's capacity are dropped (see [`Tracker::hot_map_len`]).
    pub fn set_user_hotspots(&mut self, xy_px: &[[f64; 2]]) {
        self.hot.retain(|e| !e.user);
        for p in xy_px {
            if !finite2(*p) {
                continue;
            }
            if self.hot.len() >= self.max_hot {
                break;
            }
            self.hot.push(HotEntry { x: p[0], y: p[1], user: true });
        }
        self.hot_by_x.clear();
        self.hot_by_x.extend(self.hot.iter().filter(|e| e.x.is_finite() && e.y.is_finite()).map(|e| [e.x, e.y]));
        self.hot_by_x.sort_unstable_by(|a, b| a[0].total_cmp(&b[0]));
        self.hot_gen = self.hot_gen.wrapping_add(1);
    }

    /// Entries in the hot-pixel map (user and learned).
    pub fn hot_map_len(&self) -> usize {
        self.hot.len()
    }

    /// Whether a pixel position is in the hot-pixel map.
    pub fn is_hot(&self, x_px: f64, y_px: f64) -> bool {
        if !(x_px.is_finite() && y_px.is_finite()) {
            return false;
        }
        let r = self.config.hot_radius_px;
        // Squared distances against the squared radius: no square root per entry.
        let r2 = r * r;
        // Only entries with x within `reach` of `x_px` are tested. Every entry outside has
        // |dx| > 1.005 r and |dx| > 1e-7 after rounding, so dx^2 > r2: it fails the test anyway.
        let reach = 1.01 * r + 1e-6 * (1.0 + x_px.abs());
        let (lo, hi) = (x_px - reach, x_px + reach);
        let a = self.hot_by_x.partition_point(|e| e[0] < lo);
        for e in self.hot_by_x.get(a..).unwrap_or(&[]) {
            if e[0] > hi {
                break;
            }
            let (dx, dy) = (e[0] - x_px, e[1] - y_px);
            if dx * dx + dy * dy <= r2 {
                return true;
            }
        }
        false
    }

    /// Add a learned entry unless one is already within the radius; false when the map is full.
    fn add_hot(&mut self, x: f64, y: f64) -> bool {
        if self.is_hot(x, y) {
            return true;
        }
        if self.hot.len() >= self.max_hot {
            return false;
        }
        self.hot.push(HotEntry { x, y, user: false });
        if x.is_finite() && y.is_finite() && self.hot_by_x.len() < self.hot_by_x.capacity() {
            let at = self.hot_by_x.partition_point(|e| e[0] < x);
            self.hot_by_x.insert(at, [x, y]);
        }
        self.hot_gen = self.hot_gen.wrapping_add(1);
        true
    }

    /// [`Tracker::is_hot`] of each cluster's centre appended to `out`. Remembered with the
    /// centres: an update of these clusters before the map changes again tests them once only.
    pub(crate) fn mark_hot(&mut self, clusters: &[Cluster], out: &mut Vec<bool>) {
        self.hot_marked.clear();
        for c in clusters {
            let hot = self.is_hot(c.x, c.y);
            out.push(hot);
            if self.hot_marked.len() < self.hot_marked.capacity() {
                self.hot_marked.push((c.x, c.y, hot));
            }
        }
        self.hot_marked_gen = self.hot_gen;
    }

    /// [`Tracker::is_hot`] of cluster `j` of the frame, from [`Tracker::mark_hot`] when it tested
    /// this centre against the map as it is now.
    #[inline]
    fn is_hot_cluster(&self, j: usize, c: &Cluster) -> bool {
        match self.hot_marked.get(j) {
            Some(&(x, y, hot)) if self.hot_marked_gen == self.hot_gen && x.to_bits() == c.x.to_bits() && y.to_bits() == c.y.to_bits() => hot,
            _ => self.is_hot(c.x, c.y),
        }
    }

    /// The hot-spot rule of the configured method for a linked cluster `c` (static this frame
    /// or not): the paper's N > N_min and |v| < v_min, or enough evidence (robust); a flagged
    /// cluster latches and enters the map.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn apply_hot_rule(&mut self, c: &Cluster, st_j: bool, is_static: bool, cfg: &TrackConfig, s: &mut State, t: &ClusterTrack, stats: &mut TrackStats) {
        match cfg.hotspot_method {
            HotspotMethod::Velocity => {
                let v = norm2(t.velocity_px_s[0], t.velocity_px_s[1]);
                if t.n_linked > cfg.n_min && v < cfg.v_min_px_s {
                    s.hot_latched = true;
                    if !self.add_hot(c.x, c.y) {
                        stats.hot_overflow = true;
                    }
                }
            }
            HotspotMethod::Evidence => {
                if !st_j && is_static && t.static_run >= 2 && s.hot_score >= cfg.hot_evidence {
                    s.hot_latched = true;
                    if !self.add_hot(c.x, c.y) {
                        stats.hot_overflow = true;
                    }
                }
            }
            HotspotMethod::UserListOnly => {}
        }
    }

    /// Whether current cluster `j` is hot: on the map or latched by its track, unless the track
    /// is moving now (robust); with the user's list only, on the map.
    #[inline]
    pub(super) fn hot_flag(&self, j: usize, c: &Cluster, cfg: &TrackConfig, hot_latched: bool, moving_now: bool) -> bool {
        let robust = cfg.link == LinkMethod::MotionModel;
        let on_map = self.is_hot_cluster(j, c);
        let hot = match cfg.link {
            // A moving track passing over a map entry is not a hot pixel (robust only).
            LinkMethod::MotionModel => (on_map || hot_latched) && !moving_now,
            LinkMethod::Paper => on_map || hot_latched,
        };
        if cfg.hotspot_method == HotspotMethod::UserListOnly {
            on_map && !(robust && moving_now)
        } else {
            hot
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::sim::*;
    use super::super::{HotspotMethod, TrackConfig, Tracker};
    use crate::camera::CameraModel;
    use crate::Quat;

    #[test]
    fn test_hot_lookup_by_x_equals_full_scan() {
        // Random map entries (user and learned, some on a radius boundary) against the plain
        // test over every entry, for several radii including zero.
        let mut rng = Lcg(47);
        for (trial, r) in [0.0, 0.5, 1.5, 3.0, 40.0].into_iter().enumerate() {
            let mut tr = Tracker::new(TrackConfig { hot_radius_px: r, ..TrackConfig::default() }, 8, 64).unwrap();
            let user: Vec<[f64; 2]> = (0..20).map(|_| [(100.0 * rng.uniform()).round(), (100.0 * rng.uniform()).round()]).collect();
            tr.set_user_hotspots(&user);
            for _ in 0..30 {
                assert!(tr.add_hot(100.0 * rng.uniform(), 100.0 * rng.uniform()));
            }
            let entries: Vec<[f64; 2]> = tr.hot.iter().map(|e| [e.x, e.y]).collect();
            for k in 0..2000 {
                let (x, y) = if k % 4 == 0 {
                    let e = entries[k / 4 % entries.len()];
                    (e[0] + r, e[1])
                } else {
                    (100.0 * rng.uniform(), 100.0 * rng.uniform())
                };
                let full = entries.iter().any(|e| (e[0] - x) * (e[0] - x) + (e[1] - y) * (e[1] - y) <= r * r);
                assert_eq!(tr.is_hot(x, y), full, "trial {trial} query {x} {y}");
            }
        }
    }

    #[test]
    fn test_hot_tests_marked_before_the_update_equal_fresh_ones() {
        // Hot pixels learned over the frames (the map changes inside updates), a user list
        // replaced between marking and updating, and marks of other clusters: the tracks and
        // statistics are those of a tracker that tests every cluster itself.
        let hot = vec![([200.0, 150.0], 1, 0.0), ([500.0, 400.0], 2, 0.25), ([620.0, 90.0], 1, 0.0)];
        let frames = render(&Scene { n_frames: 24, hot, ..Scene::default() });
        let cam = CameraModel::vbs();
        let mut plain = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut marked = Tracker::new(TrackConfig::default(), 512, 64).unwrap();
        let mut learned = 0;
        for (k, f) in frames.iter().enumerate() {
            let mut flags = Vec::new();
            let other = &frames[(k + 1) % frames.len()].clusters;
            marked.mark_hot(if k % 5 == 3 { other } else { &f.clusters }, &mut flags);
            if k % 7 == 4 {
                let user = [[f.clusters[0].x, f.clusters[0].y]];
                marked.set_user_hotspots(&user);
                plain.set_user_hotspots(&user);
            }
            let len0 = plain.hot_map_len();
            let a = plain.update(&track_frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            let b = marked.update(&track_frame(&f.clusters, &f.star, &f.q_meas, f.t, &cam));
            learned += plain.hot_map_len() - len0.min(plain.hot_map_len());
            assert_eq!(a, b, "frame {k}");
            assert_eq!(plain.tracks(), marked.tracks(), "frame {k}");
        }
        assert!(learned > 0, "no hot pixel learned during an update");
    }

    #[test]
    fn test_paper_hotspot_rule_after_n_min_frames() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let cfg = TrackConfig::paper();
        let n_min = cfg.n_min;
        let mut tr = Tracker::new(cfg, 8, 8).unwrap();
        let s = [None, None];
        for k in 0..(n_min + 4) {
            // A static cluster, and one moving 1 px per 30 s frame (0.033 px/s > v_min).
            let c = [psf_cluster(100.0, 100.0, 5.0), psf_cluster(400.0 + k as f64, 300.0, 5.0)];
            tr.update(&track_frame(&c, &s, &q, 30.0 * k as f64, &cam));
            let t = tr.tracks();
            assert_eq!(t[0].n_linked, k);
            assert_eq!(t[0].hot, k > n_min, "frame {k}: N = {} vs N_min = {n_min}", t[0].n_linked);
            assert!(!t[1].hot);
        }
        assert!(tr.is_hot(100.0, 100.0) && tr.is_hot(101.0, 100.5));
        assert!(!tr.is_hot(102.0, 100.0));
        // The map persists: after a reset a new cluster there is hot at once.
        tr.reset();
        tr.update(&track_frame(&[psf_cluster(100.4, 99.8, 5.0)], &[None], &q, 1000.0, &cam));
        assert!(tr.tracks()[0].hot);
        assert_eq!(tr.tracks()[0].n_linked, 0);
    }

    #[test]
    fn test_user_hotspot_list_marks_clusters() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        for cfg in [TrackConfig::paper(), TrackConfig::default(), TrackConfig { hotspot_method: HotspotMethod::UserListOnly, ..TrackConfig::default() }] {
            let mut tr = Tracker::new(cfg, 8, 4).unwrap();
            tr.set_user_hotspots(&[[50.0, 60.0], [f64::NAN, 1.0], [700.0, 500.0]]);
            assert_eq!(tr.hot_map_len(), 2);
            let c = [psf_cluster(51.0, 60.5, 5.0), psf_cluster(53.0, 60.0, 5.0), psf_cluster(700.0, 500.0, 5.0)];
            tr.update(&track_frame(&c, &[None, None, None], &q, 0.0, &cam));
            let t = tr.tracks();
            assert!(t[0].hot && !t[1].hot && t[2].hot);
            // A new list replaces the old user entries.
            tr.set_user_hotspots(&[[53.0, 60.0]]);
            assert!(!tr.is_hot(50.0, 60.0) && tr.is_hot(53.0, 60.0));
        }
    }

    #[test]
    fn test_hot_map_capacity_is_reported_not_grown() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 8, 1).unwrap();
        tr.set_user_hotspots(&[[10.0, 10.0], [20.0, 20.0]]);
        assert_eq!(tr.hot_map_len(), 1);
        let mut overflow = false;
        for k in 0..14 {
            let st = tr.update(&track_frame(&[psf_cluster(300.0, 300.0, 5.0)], &[None], &q, 30.0 * k as f64, &cam));
            overflow |= st.hot_overflow;
        }
        assert!(overflow);
        assert_eq!(tr.hot_map_len(), 1);
        // Still hot through its own track even though the map is full.
        assert!(tr.tracks()[0].hot);
    }
}
