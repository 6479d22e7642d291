//! Linking (paper 2.2, eq. 5-9): the previous clusters propagated with the attitude change
//! (eq. 5-6) and predicted (eq. 7, or the robust motion model), the gated eq. 9 costs, and the
//! optimal assignment of previous to current clusters. In: the previous states and this frame's
//! clusters; out: `row_to_col` / `col_to_row` and the common star offset. Never allocates: the
//! pair list, the union-find and the cost matrix are sized by [`Tracker::new`].
//!
//! The fast path gates the pairs by a column index (`columns`), and solves each connected
//! component of the allowed pairs on its own; the plain reference is the dense cost matrix and
//! one solve ([`Tracker::fill_costs`], [`Tracker::solve`]), also the fallback when the pair list
//! overflows. The tests compare the two.

use super::columns::col_bucket_of;
use super::{dist, finite2, median, norm2, LinkMethod, TrackConfig, TrackStats, Tracker};
use crate::camera::CameraModel;
use crate::detect::Cluster;
use crate::{Quat, Vec2};

/// Residual offset of star predictions that triggers the second assignment, pixels.
const OFFSET_MIN_PX: f64 = 0.25;
/// Fewest star-to-star links to measure an offset.
const OFFSET_MIN_STARS: usize = 3;
/// Capacity of the gated pair list per cluster of capacity; a frame with more allowed pairs
/// falls back to the dense cost matrix (same result, slower).
pub(super) const EDGES_PER_CLUSTER: usize = 32;
/// No component yet.
pub(super) const NO_COMP: u32 = u32::MAX;

/// Eq. 9 with the gates: `(w_p dp + w_s ds) / (w_p + w_s)`, or infinity when
/// `dp > dp_gate` or `ds > ds_gate` (the pair can never be linked). Non-finite inputs are gated.
pub fn similarity(dp: f64, ds: f64, w_p: f64, w_s: f64, dp_gate: f64, ds_gate: f64) -> f64 {
    if !(dp.is_finite() && ds.is_finite()) || dp > dp_gate || ds > ds_gate {
        return f64::INFINITY;
    }
    let mu = (w_p * dp + w_s * ds) / (w_p + w_s);
    if mu.is_finite() {
        mu
    } else {
        f64::INFINITY
    }
}

/// Eq. 7-9 cost of linking a previous cluster of weighted size `s`, predicted at the first `nh`
/// of `h`, to the current cluster `c`: the nearer prediction, the absolute or relative size gate.
#[inline]
fn pair_cost(cfg: &TrackConfig, s: f64, h: &[[f64; 2]; 2], nh: usize, c: &Cluster) -> f64 {
    let cj = [c.x, c.y];
    let mut dp = f64::INFINITY;
    for hk in h.iter().take(nh) {
        dp = dp.min(dist(cj, *hk));
    }
    let ds = (c.weighted_size - s).abs();
    let ds_gate = cfg.ds_max.max(cfg.ds_rel_max * c.weighted_size.abs().max(s.abs()));
    similarity(dp, ds, cfg.w_p, cfg.w_s, cfg.dp_max_px, ds_gate)
}


impl Tracker {
    /// Eq. 5-6: the first `m` previous centres as fixed inertial directions, seen with this
    /// frame's attitude `q`, into `prop` (NaN when not projectable).
    #[inline]
    pub(super) fn propagate(&mut self, cam: &CameraModel, q: &Quat, m: usize) {
        let q_rel = if m > 0 { q * self.prev_q.inverse() } else { Quat::identity() };
        // The previous frame unprojected its centres already; only another camera redoes it.
        let same_camera = self.prev_camera.as_ref() == Some(cam);
        self.prop.clear();
        for p in self.prev.iter().take(m) {
            let r = if same_camera {
                p.u_ok.then_some(p.u)
            } else {
                cam.unproject_checked(&Vec2::new(p.x, p.y))
            };
            let pr = r.and_then(|r| cam.project(&(q_rel * r))).map(|v| [v.x, v.y]).unwrap_or([f64::NAN; 2]);
            self.prop.push(pr);
        }
    }

    /// The assignment of the first `m` previous clusters (rows) to the `n` current ones
    /// (columns) into `row_to_col` and `col_to_row`: one pass, and in robust mode a second one
    /// after removing a measured star offset (into `star_offset`), then the fast-mover pass.
    /// A solver error or a cut problem sets `stats.overflow`.
    #[allow(clippy::too_many_arguments)]
    #[inline]
    pub(super) fn associate(&mut self, clusters: &[Cluster], star: &[Option<u32>], x_order: &[u32], m: usize, n: usize, dt: f64, stats: &mut TrackStats) {
        let robust = self.config.link == LinkMethod::MotionModel;
        // Only the first m rows and n columns are read: clearing the whole capacity costs cache
        // lines every frame.
        for r in self.row_to_col.iter_mut().take(m) {
            *r = None;
        }
        self.star_offset = [0.0, 0.0];
        if m > 0 && n > 0 {
            self.sort_columns(clusters, n, x_order);
            self.build_hypotheses(dt);
            if !self.link(clusters, m, n) {
                stats.overflow = true;
            }
            if robust {
                let star_pairs = self.measure_star_offset(clusters, star, m);
                if star_pairs >= OFFSET_MIN_STARS && norm2(self.star_offset[0], self.star_offset[1]) > OFFSET_MIN_PX {
                    self.build_hypotheses(dt);
                    if !self.link(clusters, m, n) {
                        stats.overflow = true;
                    }
                } else if star_pairs < OFFSET_MIN_STARS {
                    self.star_offset = [0.0, 0.0];
                }
                if self.config.dp_fast_px > self.config.dp_max_px {
                    self.fast_pass(clusters, star, m, n);
                }
            }
        }
        self.fill_col_to_row(m, n);
    }

    /// `col_to_row` of the first `n` columns as the inverse of `row_to_col` of the first `m` rows.
    #[inline]
    fn fill_col_to_row(&mut self, m: usize, n: usize) {
        for c in self.col_to_row.iter_mut().take(n) {
            *c = None;
        }
        for i in 0..m {
            if let Some(j) = self.row_to_col[i] {
                if let Some(slot) = self.col_to_row.get_mut(j as usize) {
                    *slot = Some(i as u32);
                }
            }
        }
    }

    /// Predictions of every previous cluster for linking, with the star offset applied.
    fn build_hypotheses(&mut self, dt: f64) {
        self.hyp.clear();
        self.n_hyp.clear();
        let off = self.star_offset;
        for (i, p) in self.prev.iter().enumerate() {
            let prop = self.prop.get(i).copied().unwrap_or([f64::NAN; 2]);
            let prop_o = [prop[0] + off[0], prop[1] + off[1]];
            let mut h = [[f64::NAN; 2]; 2];
            let mut n = 0u8;
            match self.config.link {
                LinkMethod::Paper => {
                    // Eq. 7: c_prop for stars, c_prev otherwise.
                    let c = if p.star { prop } else { [p.x, p.y] };
                    if finite2(c) {
                        h[0] = c;
                        n = 1;
                    }
                }
                LinkMethod::MotionModel => {
                    if p.star && (!p.has_vel || p.inertial_static) {
                        if finite2(prop_o) {
                            h[0] = prop_o;
                            n = 1;
                        }
                    } else {
                        let (vi, vn) = if p.has_vel { (p.v_img, p.v_in) } else { ([0.0; 2], [0.0; 2]) };
                        let a = [p.x + vi[0] * dt, p.y + vi[1] * dt];
                        let b = [prop_o[0] + vn[0] * dt, prop_o[1] + vn[1] * dt];
                        if finite2(a) {
                            h[n as usize] = a;
                            n += 1;
                        }
                        if finite2(b) {
                            h[n as usize] = b;
                            n += 1;
                        }
                    }
                }
            }
            self.hyp.push(h);
            self.n_hyp.push(n);
        }
    }

    /// Eq. 7-9 costs of all (previous, current) pairs into `cost` (row-major m x n): the dense
    /// form, used when the gated pairs overflow their list.
    fn fill_costs(&mut self, clusters: &[Cluster], n: usize) {
        let m = self.prev.len();
        let cfg = &self.config;
        for i in 0..m {
            let (s, h, nh) = (self.prev[i].s, self.hyp[i], self.n_hyp[i] as usize);
            let row = &mut self.cost[i * n..(i + 1) * n];
            for (slot, c) in row.iter_mut().zip(clusters.iter()) {
                *slot = pair_cost(cfg, s, &h, nh, c);
            }
        }
    }

    /// The pairs of finite eq. 9 cost, row by row, into `edge_*`: for each hypothesis only the
    /// current clusters within `dp_max_px` in x (from the bucket of its lower bound, then a
    /// short scan to the first column at or beyond it, as a binary search in the x-sorted list
    /// would find) and in y are examined, every pair outside can only be gated. The cost of a
    /// pair examined is [`pair_cost`], as in the dense matrix. False when the list is full.
    ///
    /// Needs the columns of [`Tracker::sort_columns`] for these clusters.
    fn fill_sparse(&mut self, clusters: &[Cluster], n: usize) -> bool {
        let m = self.prev.len();
        self.col_stamp[..n].fill(u32::MAX);
        self.edge_start.clear();
        self.edge_col.clear();
        self.edge_cost.clear();
        self.edge_start.push(0);
        let cfg = &self.config;
        let gate = cfg.dp_max_px;
        // Any pair with |dx| or |dy| beyond the gate has hypot > gate; the margin covers rounding.
        let w = gate + 1e-6 * gate.max(1.0);
        let (xy, by_x) = (&self.col_xy[..], &self.col_by_x[..]);
        let len = xy.len().min(by_x.len());
        let (x0, inv, nb) = (self.col_x0, self.col_inv_bw, self.col_nb);
        for i in 0..m {
            let (s, h, nh) = (self.prev[i].s, self.hyp[i], (self.n_hyp[i] as usize).min(2));
            for hk in h.iter().take(nh) {
                let (lo_x, hi_x) = (hk[0] - w, hk[0] + w);
                let b = col_bucket_of(lo_x, x0, inv, nb);
                let mut k = self.col_bucket.get(b).map_or(0, |&v| v as usize);
                while k < len && xy[k][0] < lo_x {
                    k += 1;
                }
                while k < len {
                    let p = xy[k];
                    if p[0] > hi_x {
                        break;
                    }
                    k += 1;
                    if (p[1] - hk[1]).abs() > w {
                        continue;
                    }
                    let j = by_x[k - 1];
                    let stamp = &mut self.col_stamp[j as usize];
                    if *stamp == i as u32 {
                        continue;
                    }
                    *stamp = i as u32;
                    let cost = pair_cost(cfg, s, &h, nh, &clusters[j as usize]);
                    if cost.is_finite() {
                        if self.edge_col.len() >= self.edge_col.capacity() {
                            return false;
                        }
                        self.edge_col.push(j);
                        self.edge_cost.push(cost);
                    }
                }
            }
            self.edge_start.push(self.edge_col.len() as u32);
        }
        true
    }

    /// Root of a node of the union-find, with path halving; bounded by the number of nodes.
    fn uf_find(&mut self, mut a: usize, n_nodes: usize) -> usize {
        for _ in 0..n_nodes {
            let p = self.uf_parent[a] as usize;
            if p == a {
                break;
            }
            let gp = self.uf_parent[p];
            self.uf_parent[a] = gp;
            a = gp as usize;
        }
        a
    }

    /// Optimal assignment of the gated pairs in `edge_*`, one connected component of the
    /// bipartite graph of allowed pairs at a time, into `row_to_col`; false on a solver error
    /// (every row left unlinked, as the dense solve does).
    ///
    /// Exactly the dense solve: the solver maximises the number of allowed pairs, then
    /// minimises their total cost. A matching of allowed pairs is the disjoint union of one
    /// matching per component (every allowed pair joins two nodes of the same component, and
    /// components share no node), its count and cost are the sums of theirs, and the choice in
    /// one component constrains no other. So a matching is optimal for the whole graph exactly
    /// when each of its parts is optimal for its component, and solving each component (its
    /// dense sub-matrix, gated entries infinite) gives the optimum of the dense problem (the
    /// same one when it is unique). A 1 x 1 component is its single pair.
    fn solve_sparse(&mut self, m: usize, n: usize) -> bool {
        self.link_single_pairs(m, n);
        if self.act_rows.is_empty() {
            return true;
        }
        self.join_components(m, n);
        self.number_components(m, n);
        let n_comp = self.place_components(m);
        self.solve_components(m, n_comp)
    }

    /// Clear `row_to_col`, link every row with a single pair to a column no other row reaches (a
    /// 1 x 1 component: most of them in a star field), and list the other rows with pairs in
    /// `act_rows`. Only those rows and their columns, whole components of their own, go through
    /// the union-find and the numbering.
    #[inline]
    fn link_single_pairs(&mut self, m: usize, n: usize) {
        for r in self.row_to_col.iter_mut().take(m) {
            *r = None;
        }
        self.col_deg[..n].fill(0);
        for &j in &self.edge_col {
            self.col_deg[j as usize] += 1;
        }
        self.act_rows.clear();
        for i in 0..m {
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            if b == a {
                continue;
            }
            if b == a + 1 && self.col_deg[self.edge_col[a] as usize] == 1 {
                self.row_to_col[i] = Some(self.edge_col[a]);
                continue;
            }
            self.act_rows.push(i as u32);
        }
    }

    /// Union-find of the rows of `act_rows` (nodes `0..m`) and their columns (nodes `m..m + n`)
    /// over their pairs.
    #[inline]
    fn join_components(&mut self, m: usize, n: usize) {
        let n_nodes = m + n;
        // Only the nodes of these rows are set up, and only they are read below.
        for &i in &self.act_rows {
            let i = i as usize;
            self.uf_parent[i] = i as u32;
            self.comp_of[i] = NO_COMP;
            for e in self.edge_start[i] as usize..self.edge_start[i + 1] as usize {
                let node = m + self.edge_col[e] as usize;
                self.uf_parent[node] = node as u32;
                self.comp_of[node] = NO_COMP;
            }
        }
        for r in 0..self.act_rows.len() {
            let i = self.act_rows[r] as usize;
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            for e in a..b {
                let j = self.edge_col[e] as usize;
                let ra = self.uf_find(i, n_nodes);
                let rb = self.uf_find(m + j, n_nodes);
                if ra != rb {
                    self.uf_parent[rb] = ra as u32;
                }
            }
        }
    }

    /// Number the components by their roots, then each row and column within its component
    /// (rows in index order, columns in the order their pairs come, listed in `act_cols`):
    /// `comp_of`, `local_of`, and the counts `comp_n_rows`, `comp_n_cols`.
    #[inline]
    fn number_components(&mut self, m: usize, n: usize) {
        let n_nodes = m + n;
        self.comp_n_rows.clear();
        self.comp_n_cols.clear();
        for r in 0..self.act_rows.len() {
            let i = self.act_rows[r] as usize;
            // Every union hangs a column's root under a row's root, so the root of a component
            // is one of its rows; it holds the component's number (its own, too).
            let r = self.uf_find(i, n_nodes);
            if self.comp_of[r] == NO_COMP {
                self.comp_of[r] = self.comp_n_rows.len() as u32;
                self.comp_n_rows.push(0);
                self.comp_n_cols.push(0);
            }
            let c = self.comp_of[r];
            self.comp_of[i] = c;
            self.local_of[i] = self.comp_n_rows[c as usize];
            self.comp_n_rows[c as usize] += 1;
        }
        self.act_cols.clear();
        for &i in &self.act_rows {
            let i = i as usize;
            let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
            let c = self.comp_of[i];
            for e in a..b {
                let node = m + self.edge_col[e] as usize;
                if self.comp_of[node] == NO_COMP {
                    self.comp_of[node] = c;
                    self.local_of[node] = self.comp_n_cols[c as usize];
                    self.comp_n_cols[c as usize] += 1;
                    self.act_cols.push(self.edge_col[e]);
                }
            }
        }
    }

    /// Counts to start offsets (`comp_n_rows`, `comp_n_cols` then hold `n_comp + 1` offsets),
    /// then the rows and columns of each component in place in `comp_rows`, `comp_cols`.
    /// Returns the number of components.
    #[inline]
    fn place_components(&mut self, m: usize) -> usize {
        let n_comp = self.comp_n_rows.len();
        let (mut acc_r, mut acc_c) = (0u32, 0u32);
        for k in 0..n_comp {
            let (nr, nc) = (self.comp_n_rows[k], self.comp_n_cols[k]);
            self.comp_n_rows[k] = acc_r;
            self.comp_n_cols[k] = acc_c;
            acc_r += nr;
            acc_c += nc;
        }
        self.comp_n_rows.push(acc_r);
        self.comp_n_cols.push(acc_c);
        for &i in &self.act_rows {
            let i = i as usize;
            let c = self.comp_of[i] as usize;
            let slot = (self.comp_n_rows[c] + self.local_of[i]) as usize;
            self.comp_rows[slot] = i as u32;
        }
        for &j in &self.act_cols {
            let node = m + j as usize;
            let c = self.comp_of[node] as usize;
            let slot = (self.comp_n_cols[c] + self.local_of[node]) as usize;
            self.comp_cols[slot] = j;
        }
        n_comp
    }

    /// Solve each of the `n_comp` placed components (its dense sub-matrix, gated entries
    /// infinite; a 1 x 1 one is its single pair) into `row_to_col`; false on a solver error
    /// (every row left unlinked).
    #[inline]
    fn solve_components(&mut self, m: usize, n_comp: usize) -> bool {
        for k in 0..n_comp {
            let (r0, r1) = (self.comp_n_rows[k] as usize, self.comp_n_rows[k + 1] as usize);
            let (c0, c1) = (self.comp_n_cols[k] as usize, self.comp_n_cols[k + 1] as usize);
            let (rc, cc) = (r1 - r0, c1 - c0);
            if rc == 1 && cc == 1 {
                let i = self.comp_rows[r0] as usize;
                self.row_to_col[i] = Some(self.comp_cols[c0]);
                continue;
            }
            let sub = &mut self.cost[..rc * cc];
            sub.fill(f64::INFINITY);
            for &i in &self.comp_rows[r0..r1] {
                let i = i as usize;
                let lr = self.local_of[i] as usize;
                let (a, b) = (self.edge_start[i] as usize, self.edge_start[i + 1] as usize);
                for e in a..b {
                    let lc = self.local_of[m + self.edge_col[e] as usize] as usize;
                    sub[lr * cc + lc] = self.edge_cost[e];
                }
            }
            if self.lap.solve(&self.cost[..rc * cc], rc, cc, &mut self.sub_out[..rc]).is_err() {
                for r in self.row_to_col.iter_mut().take(m) {
                    *r = None;
                }
                return false;
            }
            for a in 0..rc {
                if let Some(b) = self.sub_out[a] {
                    let i = self.comp_rows[r0 + a] as usize;
                    self.row_to_col[i] = Some(self.comp_cols[c0 + b as usize]);
                }
            }
        }
        true
    }

    /// Eq. 7-9 costs and the optimal assignment of the previous frame's `m` clusters to the `n`
    /// current ones into `row_to_col`: gated pairs and per-component solves, or the dense
    /// matrix when the pair list overflows; false on a solver error.
    fn link(&mut self, clusters: &[Cluster], m: usize, n: usize) -> bool {
        if self.fill_sparse(clusters, n) {
            self.solve_sparse(m, n)
        } else {
            self.fill_costs(clusters, n);
            self.solve(m, n)
        }
    }

    /// Solve the assignment of `m x n` costs into `row_to_col`; false on a solver error.
    fn solve(&mut self, m: usize, n: usize) -> bool {
        let ok = self
            .lap
            .solve(&self.cost[..m * n], m, n, &mut self.row_to_col[..m])
            .is_ok();
        if !ok {
            for r in self.row_to_col.iter_mut().take(m) {
                *r = None;
            }
        }
        ok
    }

    /// Median offset of linked stars from their predictions (no offset); count of pairs.
    fn measure_star_offset(&mut self, clusters: &[Cluster], star: &[Option<u32>], m: usize) -> usize {
        self.scratch_x.clear();
        self.scratch_y.clear();
        for i in 0..m {
            let Some(j) = self.row_to_col[i] else { continue };
            let j = j as usize;
            let (Some(p), Some(c)) = (self.prev.get(i), clusters.get(j)) else { continue };
            if !p.star || star.get(j).copied().flatten().is_none() {
                continue;
            }
            let pr = self.prop[i];
            if !finite2(pr) || self.scratch_x.len() >= self.scratch_x.capacity() {
                continue;
            }
            self.scratch_x.push(c.x - pr[0]);
            self.scratch_y.push(c.y - pr[1]);
        }
        let k = self.scratch_x.len();
        if k >= OFFSET_MIN_STARS {
            self.star_offset = [median(&mut self.scratch_x), median(&mut self.scratch_y)];
        }
        k
    }

    /// Second chance for unlinked non-star clusters: previous centre, wide gate `dp_fast_px`.
    fn fast_pass(&mut self, clusters: &[Cluster], star: &[Option<u32>], m: usize, n: usize) {
        self.fill_col_to_row(m, n);
        self.fast_rows.clear();
        self.fast_cols.clear();
        for i in 0..m {
            let p = &self.prev[i];
            if self.row_to_col[i].is_none() && !p.star && !(p.hot || p.inertial_static) {
                self.fast_rows.push(i as u32);
            }
        }
        for j in 0..n {
            if self.col_to_row[j].is_none() && star.get(j).copied().flatten().is_none() {
                self.fast_cols.push(j as u32);
            }
        }
        let (fm, fn_) = (self.fast_rows.len(), self.fast_cols.len());
        if fm == 0 || fn_ == 0 {
            return;
        }
        let cfg = &self.config;
        for (a, &i) in self.fast_rows.iter().enumerate() {
            let p = self.prev[i as usize];
            for (b, &j) in self.fast_cols.iter().enumerate() {
                let c = &clusters[j as usize];
                let dp = dist([c.x, c.y], [p.x, p.y]);
                let ds = (c.weighted_size - p.s).abs();
                let ds_gate = cfg.ds_max.max(cfg.ds_rel_max * c.weighted_size.abs().max(p.s.abs()));
                self.cost[a * fn_ + b] = similarity(dp, ds, cfg.w_p, cfg.w_s, cfg.dp_fast_px, ds_gate);
            }
        }
        if self.lap.solve(&self.cost[..fm * fn_], fm, fn_, &mut self.fast_out[..fm]).is_err() {
            return;
        }
        for a in 0..fm {
            if let Some(b) = self.fast_out[a] {
                let i = self.fast_rows[a] as usize;
                if let Some(&j) = self.fast_cols.get(b as usize) {
                    self.row_to_col[i] = Some(j);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::sim::*;
    use super::super::State;
    use super::*;
    use crate::Vec3;

    /// Independent pinhole-plus-distortion projection of a camera-frame direction (spec model).
    fn project_ref(cam: &CameraModel, r: &Vec3) -> [f64; 2] {
        let (xu, yu) = (cam.fx * r.x / r.z, cam.fy * r.y / r.z);
        let r2 = xu * xu + yu * yu;
        let k = 1.0 + cam.radial[0] * r2;
        [cam.cx + xu * k, cam.cy + yu * k]
    }

    #[test]
    fn test_similarity_eq9_values_and_gates() {
        // (1 * 3 + 0.5 * 2) / 1.5
        assert!((similarity(3.0, 2.0, 1.0, 0.5, 8.0, 5.0) - 4.0 / 1.5).abs() < 1e-12);
        assert!((similarity(0.0, 0.0, 1.0, 0.5, 8.0, 5.0)).abs() < 1e-12);
        assert!((similarity(2.0, 4.0, 2.0, 1.0, 8.0, 5.0) - 8.0 / 3.0).abs() < 1e-12);
        assert_eq!(similarity(8.01, 0.0, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        assert_eq!(similarity(1.0, 5.01, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        assert_eq!(similarity(f64::NAN, 0.0, 1.0, 0.5, 8.0, 5.0), f64::INFINITY);
        // On the gate is still allowed (the paper: infinity only when above).
        assert!(similarity(8.0, 5.0, 1.0, 0.5, 8.0, 5.0).is_finite());
    }

    #[test]
    fn test_track_links_star_after_attitude_change() {
        let cam = CameraModel::vbs();
        // Eq. 5-7: stars propagated with a ~50 px attitude change; a decoy non-star cluster sits
        // where each star was before, so linking at the previous centre would pick the decoy.
        let dirs = [Vec3::new(0.02, 0.01, 1.0), Vec3::new(-0.05, 0.03, 1.0), Vec3::new(0.07, -0.04, 1.0), Vec3::new(-0.01, -0.06, 1.0)];
        let q1 = rot_y(0.1) * Quat::from_axis_angle(&Vec3::x_axis(), 0.2);
        let angle = (50.0 / cam.fx).atan();
        let q2 = rot_y(-angle) * q1;
        let mut tr = Tracker::new(TrackConfig::paper(), 64, 16).unwrap();
        let r_j2000: Vec<Vec3> = dirs.iter().map(|d| q1.inverse() * d.normalize()).collect();
        let px = |q: &Quat| -> Vec<[f64; 2]> { r_j2000.iter().map(|r| project_ref(&cam, &(q * r))).collect() };
        let p1 = px(&q1);
        let p2 = px(&q2);
        let c1: Vec<Cluster> = p1.iter().map(|p| psf_cluster(p[0], p[1], 10.0)).collect();
        let s1: Vec<Option<u32>> = (0..4).map(|k| Some(k as u32)).collect();
        tr.update(&track_frame(&c1, &s1, &q1, 0.0, &cam));
        // Current frame: stars in reverse order, then decoys at the old positions.
        let mut c2: Vec<Cluster> = p2.iter().rev().map(|p| psf_cluster(p[0], p[1], 10.0)).collect();
        c2.extend(p1.iter().map(|p| psf_cluster(p[0] + 0.3, p[1], 10.0)));
        let s2: Vec<Option<u32>> = (0..8).map(|k| if k < 4 { Some(3 - k as u32) } else { None }).collect();
        let st = tr.update(&track_frame(&c2, &s2, &q2, 30.0, &cam));
        let t = tr.tracks();
        assert_eq!(t.len(), 8);
        for (j, tj) in t.iter().enumerate().take(4) {
            assert_eq!(tj.prev, Some(3 - j as u32), "star {j} linked to its own previous cluster");
            assert!(tj.dp_inertial_px < 1e-3, "propagation error {}", tj.dp_inertial_px);
            assert!((tj.dp_px - 50.0).abs() < 3.0, "image displacement {}", tj.dp_px);
            assert_eq!(tj.n_linked, 1);
        }
        for (j, tj) in t.iter().enumerate().skip(4) {
            assert_eq!(tj.prev, None, "decoy {j} must stay unlinked");
        }
        assert_eq!(st.n_linked, 4);
        // Track ids carry over.
        assert!(t[0].track_id >= 1 && t[0].track_id <= 4);
    }

    /// Random previous states (crowded, some stars, some with a velocity), their predictions and
    /// current clusters; sparse per-component linking against the dense matrix and solve.
    fn sparse_vs_dense(cfg: TrackConfig, cap: usize, m: usize, n: usize, span: f64, rng: &mut Lcg) -> (Vec<Option<u32>>, Vec<Option<u32>>, bool) {
        let mut tr = Tracker::new(cfg, cap, 4).unwrap();
        tr.prev.clear();
        tr.prop.clear();
        for _ in 0..m {
            let (x, y) = (300.0 + span * rng.uniform(), 200.0 + span * rng.uniform());
            let has_vel = rng.uniform() < 0.5;
            tr.prev.push(State {
                x,
                y,
                s: 2.0 + 10.0 * rng.uniform(),
                star: rng.uniform() < 0.5,
                has_vel,
                v_img: [0.05 * (rng.uniform() - 0.5), 0.05 * (rng.uniform() - 0.5)],
                v_in: [0.05 * (rng.uniform() - 0.5), 0.05 * (rng.uniform() - 0.5)],
                ..State::default()
            });
            tr.prop.push([x + 6.0 * (rng.uniform() - 0.5), y + 6.0 * (rng.uniform() - 0.5)]);
            let inertial_static = rng.uniform() < 0.2;
            if let Some(p) = tr.prev.last_mut() {
                p.inertial_static = inertial_static;
            }
        }
        tr.star_offset = [0.3, -0.2];
        let cur: Vec<Cluster> = (0..n)
            .map(|_| psf_cluster(300.0 + span * rng.uniform(), 200.0 + span * rng.uniform(), 2.0 + 10.0 * rng.uniform()))
            .collect();
        tr.build_hypotheses(30.0);
        tr.sort_columns(&cur, n, &[]);
        let sparse_ok = tr.fill_sparse(&cur, n);
        let mut sparse = vec![None; m];
        if sparse_ok {
            assert!(tr.solve_sparse(m, n));
            sparse.copy_from_slice(&tr.row_to_col[..m]);
        }
        // `link` (sparse or its dense fallback) must equal the dense solve in every case.
        assert!(tr.link(&cur, m, n));
        let linked: Vec<Option<u32>> = tr.row_to_col[..m].to_vec();
        tr.fill_costs(&cur, n);
        assert!(tr.solve(m, n));
        let dense: Vec<Option<u32>> = tr.row_to_col[..m].to_vec();
        assert_eq!(linked, dense);
        (sparse, dense, sparse_ok)
    }

    #[test]
    fn test_track_sparse_component_linking_equals_dense_solve() {
        let mut rng = Lcg(11);
        let mut n_links = 0;
        for trial in 0..300 {
            let cfg = if trial % 2 == 0 { TrackConfig::paper() } else { TrackConfig::default() };
            let m = 1 + (rng.uniform() * 40.0) as usize;
            let n = 1 + (rng.uniform() * 40.0) as usize;
            // From sparse (mostly 1 x 1 components) to crowded (a few large ones).
            let span = 10.0 + 190.0 * rng.uniform();
            let (sparse, dense, ok) = sparse_vs_dense(cfg, 48, m, n, span, &mut rng);
            assert!(ok, "trial {trial}: the pair list cannot overflow at 48 x 48");
            assert_eq!(sparse, dense, "trial {trial}: m {m} n {n} span {span}");
            n_links += dense.iter().filter(|r| r.is_some()).count();
        }
        assert!(n_links > 1000, "only {n_links} links checked");
    }

    #[test]
    fn test_track_pair_list_overflow_falls_back_to_dense() {
        // 64 x 64 clusters within 6 px: 4096 allowed pairs against a list of 32 x 64.
        let mut rng = Lcg(5);
        let (_, dense, ok) = sparse_vs_dense(TrackConfig::paper(), 64, 64, 64, 6.0, &mut rng);
        assert!(!ok);
        assert!(dense.iter().filter(|r| r.is_some()).count() > 30);
    }

    #[test]
    fn test_track_gates_make_pairs_unlinkable() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
        let c1 = [psf_cluster(100.0, 100.0, 3.0), psf_cluster(300.0, 300.0, 3.0), psf_cluster(500.0, 200.0, 3.0)];
        let s = [None, None, None];
        tr.update(&track_frame(&c1, &s, &q, 0.0, &cam));
        // Just beyond dp_max (8 px); same position but Delta s beyond ds_max (5); within both.
        let c2 = [psf_cluster(108.1, 100.0, 3.0), psf_cluster(300.0, 300.0, 8.2), psf_cluster(507.0, 200.0, 7.9)];
        tr.update(&track_frame(&c2, &s, &q, 30.0, &cam));
        let t = tr.tracks();
        assert_eq!(t[0].prev, None);
        assert_eq!(t[1].prev, None);
        assert_eq!(t[2].prev, Some(2));
    }

    /// Eq. 7-9 cost computed here from scratch (paper mode, identity attitude: c_prop = c_prev).
    fn paper_cost(a: &Cluster, b: &Cluster) -> f64 {
        let dp = ((a.x - b.x).powi(2) + (a.y - b.y).powi(2)).sqrt();
        let ds = (a.weighted_size - b.weighted_size).abs();
        if dp > 8.0 || ds > 5.0 {
            f64::INFINITY
        } else {
            (dp + 0.5 * ds) / 1.5
        }
    }

    #[test]
    fn test_track_assignment_is_optimal_against_brute_force() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut rng = Lcg(7);
        for trial in 0..20 {
            let mut tr = Tracker::new(TrackConfig::paper(), 16, 16).unwrap();
            // Crowded: 5 previous and 6 current clusters within a few pixels of each other.
            let prev: Vec<Cluster> = (0..5)
                .map(|_| psf_cluster(200.0 + 12.0 * rng.uniform(), 200.0 + 12.0 * rng.uniform(), 2.0 + 6.0 * rng.uniform()))
                .collect();
            let cur: Vec<Cluster> = (0..6)
                .map(|_| psf_cluster(200.0 + 12.0 * rng.uniform(), 200.0 + 12.0 * rng.uniform(), 2.0 + 6.0 * rng.uniform()))
                .collect();
            let sp = vec![None; 5];
            let sc = vec![None; 6];
            tr.update(&track_frame(&prev, &sp, &q, 0.0, &cam));
            tr.update(&track_frame(&cur, &sc, &q, 30.0, &cam));
            // Brute force: every injective map prev -> cur or unassigned; most links first, then
            // the least total cost.
            let mut best = (0usize, f64::INFINITY);
            let mut assign = [usize::MAX; 5];
        #[allow(clippy::too_many_arguments)]
        fn rec(i: usize, used: u32, n_links: usize, cost: f64, prev: &[Cluster], cur: &[Cluster], assign: &mut [usize; 5], best: &mut (usize, f64), best_assign: &mut [usize; 5]) {
                if i == prev.len() {
                    if n_links > best.0 || (n_links == best.0 && cost < best.1 - 1e-12) {
                        *best = (n_links, cost);
                        *best_assign = *assign;
                    }
                    return;
                }
                assign[i] = usize::MAX;
                rec(i + 1, used, n_links, cost, prev, cur, assign, best, best_assign);
                for j in 0..cur.len() {
                    let c = paper_cost(&prev[i], &cur[j]);
                    if used & (1 << j) == 0 && c.is_finite() {
                        assign[i] = j;
                        rec(i + 1, used | (1 << j), n_links + 1, cost + c, prev, cur, assign, best, best_assign);
                    }
                }
                assign[i] = usize::MAX;
            }
            let mut best_assign = [usize::MAX; 5];
            rec(0, 0, 0, 0.0, &prev, &cur, &mut assign, &mut best, &mut best_assign);
            let t = tr.tracks();
            let mut n_links = 0;
            let mut total = 0.0;
            for (j, tj) in t.iter().enumerate() {
                if let Some(i) = tj.prev {
                    n_links += 1;
                    total += paper_cost(&prev[i as usize], &cur[j]);
                }
            }
            assert_eq!(n_links, best.0, "trial {trial}: number of links");
            assert!((total - best.1).abs() < 1e-9, "trial {trial}: cost {total} vs brute force {}", best.1);
        }
    }

    #[test]
    fn test_robust_link_measures_common_star_offset() {
        // The attitude given for the second frame is off by ~6 px (e.g. a mount update): the
        // stars are still linked, the offset is measured and removed from dp_inertial.
        let cam = CameraModel::vbs();
        let mut rng = Lcg(3);
        let q1 = rot_y(0.3);
        let q2_true = rot_y(-1.8f64.to_radians()) * q1;
        let q2_told = Quat::from_axis_angle(&Vec3::x_axis(), 6.0 / cam.fx) * q2_true;
        let dirs: Vec<Vec3> = (0..12)
            .map(|_| q1.inverse() * Vec3::new(0.12 * (rng.uniform() - 0.5), 0.1 * (rng.uniform() - 0.5), 1.0).normalize())
            .collect();
        let mk = |q: &Quat| -> Vec<Cluster> {
            dirs.iter().filter_map(|r| cam.project(&(q * r))).map(|p| psf_cluster(p.x, p.y, 8.0)).collect()
        };
        let c1 = mk(&q1);
        let c2 = mk(&q2_true);
        let s: Vec<Option<u32>> = (0..c1.len() as u32).map(Some).collect();
        assert_eq!(c1.len(), c2.len());
        let mut tr = Tracker::new(TrackConfig::default(), 32, 8).unwrap();
        tr.update(&track_frame(&c1, &s, &q1, 0.0, &cam));
        let st = tr.update(&track_frame(&c2, &s, &q2_told, 30.0, &cam));
        assert_eq!(st.n_linked as usize, c2.len());
        let off = st.star_offset_px[0].hypot(st.star_offset_px[1]);
        assert!((off - 6.0).abs() < 0.3, "offset {off}");
        for (j, t) in tr.tracks().iter().enumerate() {
            assert_eq!(t.prev, Some(j as u32));
            assert!(t.dp_inertial_px < 0.3, "dp_inertial {}", t.dp_inertial_px);
        }
    }

    #[test]
    fn test_robust_fast_pass_links_fast_mover_paper_does_not() {
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let mut robust = Tracker::new(TrackConfig { dp_fast_px: 24.0, ..TrackConfig::default() }, 8, 8).unwrap();
        let mut paper = Tracker::new(TrackConfig::paper(), 8, 8).unwrap();
        let mut linked = [0, 0];
        for k in 0..6 {
            let c = [psf_cluster(100.0 + 15.0 * k as f64, 200.0 + 5.0 * k as f64, 10.0)];
            robust.update(&track_frame(&c, &[None], &q, 30.0 * k as f64, &cam));
            paper.update(&track_frame(&c, &[None], &q, 30.0 * k as f64, &cam));
            linked[0] += robust.tracks()[0].prev.is_some() as u32;
            linked[1] += paper.tracks()[0].prev.is_some() as u32;
        }
        assert_eq!(linked, [5, 0]);
        let t = robust.tracks()[0];
        // The motion model has the velocity (15, 5) px per 30 s.
        assert!((t.motion_px_s[0] - 0.5).abs() < 1e-9 && (t.motion_px_s[1] - 5.0 / 30.0).abs() < 1e-9);
        assert!(t.resid_px < 1e-9);
    }
}
