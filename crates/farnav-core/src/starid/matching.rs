//! Matching (paper 2.1, after eq. 4): predicted stars to the nearest usable clusters within a
//! radius, one-to-one, conflicts resolved greedily by distance; the clusters indexed by x
//! (buckets of equal span) so that each star looks only at those near it. In: the predicted
//! stars and the frame's clusters; out: the (star, cluster) `pairs`. Never allocates; the plain
//! reference, the greedy pass over every proposal, is what the tests compare against.

use super::StarIdentifier;
use crate::detect::{flags as dflags, Cluster};
use crate::total_order_bits;

/// Spans of the clusters' x range in the window index of the matching.
pub(super) const X_BUCKETS: usize = 128;

/// A proposed star-cluster pair of the greedy matching.
#[derive(Debug, Clone, Copy)]
struct Proposal {
    pred: u32,
    cluster: u32,
}

impl Proposal {
    /// (squared distance in `total_cmp` order, star, cluster) as one integer whose unsigned
    /// order is that order: the distance bits above the two 32-bit indices.
    #[inline]
    fn key(d2: f64, pred: u32, cluster: u32) -> u128 {
        (total_order_bits(d2) as u128) << 64 | (pred as u128) << 32 | cluster as u128
    }

    #[inline]
    fn from_key(key: u128) -> Self {
        Self { pred: (key >> 32) as u32, cluster: key as u32 }
    }
}

impl StarIdentifier {
    /// Sort the usable clusters by x and mark the anchor-quality ones. `x_order`, when not empty
    /// and holding valid indices: the clusters with a finite centre sorted by (x, index) (see
    /// [`StarIdentifier::identify_with_dirs`]), filtered here instead of sorted again.
    pub(super) fn index_clusters(&mut self, clusters: &[Cluster], skip: &[bool], x_order: &[u32]) {
        self.xorder.clear();
        let shared = !x_order.is_empty() && x_order.len() <= clusters.len() && x_order.iter().all(|&j| (j as usize) < clusters.len());
        // Sized first and written in place (clusters are capped at the capacity): no per-item
        // capacity checks.
        self.good.clear();
        self.good.resize(clusters.len(), false);
        self.usable.clear();
        self.usable.resize(clusters.len(), false);
        let bad = dflags::SATURATED | dflags::PARTIAL | dflags::ZERO_BORDER;
        for (j, ((c, good), usable)) in clusters.iter().zip(self.good.iter_mut()).zip(self.usable.iter_mut()).enumerate() {
            *usable = !skip.get(j).copied().unwrap_or(false) && c.x.is_finite() && c.y.is_finite();
            *good = *usable && c.flags & bad == 0 && c.weighted_size.is_finite();
        }
        self.xs.clear();
        if shared {
            self.index_shared_order(clusters, x_order);
        } else {
            self.index_own_order(clusters);
        }
    }

    /// The usable clusters in the order of the shared `x_order` into `xorder` and `xs`, with the
    /// x buckets filled in the same pass.
    #[inline]
    fn index_shared_order(&mut self, clusters: &[Cluster], x_order: &[u32]) {
        // The spans from the ends of `x_order` (any monotonic span map gives the same lower
        // bounds), so that they are filled in the same pass.
        let end_x = |k: Option<&u32>| k.map_or(f64::NAN, |&j| clusters[j as usize].x);
        self.start_x_buckets(end_x(x_order.first()), end_x(x_order.last()));
        self.xorder.resize(x_order.len(), 0);
        self.xs.resize(x_order.len(), 0.0);
        let mut n = 0usize;
        for &j in x_order {
            if !self.usable[j as usize] {
                continue;
            }
            let x = clusters[j as usize].x;
            let b = self.x_bucket(x);
            while self.xbucket.len() <= b {
                self.xbucket.push(n as u32);
            }
            // n < x_order.len(): each entry is written once at most.
            self.xorder[n] = j;
            self.xs[n] = x;
            n += 1;
        }
        self.xorder.truncate(n);
        self.xs.truncate(n);
        self.finish_x_buckets();
    }

    /// The usable clusters sorted by (x, index) here into `xorder` and `xs`, then the x buckets.
    #[inline]
    fn index_own_order(&mut self, clusters: &[Cluster]) {
        for (j, &usable) in self.usable.iter().enumerate() {
            if usable {
                self.xorder.push(j as u32);
            }
        }
        // (x, index) order as integer keys: the index below the order bits of x.
        self.xkeys.clear();
        for &j in &self.xorder {
            self.xkeys.push((total_order_bits(clusters[j as usize].x) as u128) << 32 | j as u128);
        }
        self.xkeys.sort_unstable();
        self.xorder.clear();
        for &key in &self.xkeys {
            let j = (key & 0xffff_ffff) as u32;
            self.xorder.push(j);
            self.xs.push(clusters[j as usize].x);
        }
        let (x0, x1) = (self.xs.first().copied().unwrap_or(f64::NAN), self.xs.last().copied().unwrap_or(f64::NAN));
        self.start_x_buckets(x0, x1);
        for k in 0..self.xs.len() {
            let b = self.x_bucket(self.xs[k]);
            while self.xbucket.len() <= b {
                self.xbucket.push(k as u32);
            }
        }
        self.finish_x_buckets();
    }

    /// Span of x in the window index: monotonic in x, so every index before the first of
    /// `x`'s span holds a smaller x.
    #[inline]
    fn x_bucket(&self, x: f64) -> usize {
        // A saturating cast: NaN and values below the range go to 0, above it to the last.
        (((x - self.xbucket_x0) * self.xbucket_scale) as i32).clamp(0, X_BUCKETS as i32 - 1) as usize
    }

    /// Empty `xbucket`, with spans cutting `[x0, x1]` (all x in the first span unless it is a
    /// finite, non-empty range).
    fn start_x_buckets(&mut self, x0: f64, x1: f64) {
        self.xbucket.clear();
        let span = x1 - x0;
        let ok = span > 0.0 && span.is_finite();
        self.xbucket_x0 = if ok { x0 } else { 0.0 };
        self.xbucket_scale = if ok { X_BUCKETS as f64 / span } else { 0.0 };
    }

    /// Close the remaining spans at `xs.len()`.
    fn finish_x_buckets(&mut self) {
        while self.xbucket.len() <= X_BUCKETS {
            self.xbucket.push(self.xs.len() as u32);
        }
    }

    /// First index of `xs` with `xs[k] >= x` (`xs.partition_point(|&v| v < x)`).
    #[inline]
    fn x_lower_bound(&self, x: f64) -> usize {
        let mut k = self.xbucket.get(self.x_bucket(x)).map_or(0, |&k| k as usize);
        while k < self.xs.len() && self.xs[k] < x {
            k += 1;
        }
        k
    }

    /// Greedy one-to-one matching of the predicted stars (inside the image, or inside the search
    /// region when `region`) to the nearest usable clusters within `radius_px`; fills `pairs`.
    ///
    /// The greedy pass only couples stars that propose a common cluster: a star whose clusters
    /// nobody else proposes gets its nearest one whatever the order (unless `pairs` fills up,
    /// which is checked first). So only the proposals of contested stars are sorted and passed
    /// through greedily, and their pairs merged in star order with the others.
    pub(super) fn match_nearest(&mut self, clusters: &[Cluster], radius_px: f64, region: bool) -> usize {
        let n_proposing = self.propose(clusters, radius_px, region);
        self.pairs.clear();
        if n_proposing > self.pairs.capacity() {
            // Which stars get a pair depends on the global greedy order.
            self.proposals.sort_unstable();
            greedy(&self.proposals, self.pred.len(), clusters.len(), &mut self.star_taken, &mut self.cluster_taken, &mut self.pairs);
            self.pairs.sort_unstable();
            return self.pairs.len();
        }
        self.pair_uncontested();
        if self.contested.is_empty() {
            return self.pairs.len();
        }
        self.contested.sort_unstable();
        greedy(&self.contested, self.pred.len(), clusters.len(), &mut self.star_taken, &mut self.cluster_taken, &mut self.contested_pairs);
        self.contested_pairs.sort_unstable();
        self.merge_contested();
        self.pairs.len()
    }

    /// The two nearest usable clusters within `radius_px` of each predicted star considered, as
    /// proposals in star order into `proposals`, and the proposals per cluster into
    /// `cluster_props`. Returns the number of stars with a proposal.
    #[inline]
    fn propose(&mut self, clusters: &[Cluster], radius_px: f64, region: bool) -> usize {
        self.proposals.clear();
        self.cluster_props.clear();
        self.cluster_props.resize(clusters.len(), 0);
        let r2 = radius_px * radius_px;
        let mut n_proposing = 0usize;
        for (pi, p) in self.pred.iter().enumerate() {
            if !(if region { p.in_region } else { p.in_image }) {
                continue;
            }
            // The two nearest clusters within the radius.
            let mut best = [(f64::INFINITY, u32::MAX); 2];
            for k in self.x_lower_bound(p.x - radius_px)..self.xs.len() {
                if self.xs[k] > p.x + radius_px {
                    break;
                }
                let j = self.xorder[k];
                let c = &clusters[j as usize];
                let d2 = (c.x - p.x) * (c.x - p.x) + (c.y - p.y) * (c.y - p.y);
                if d2 <= r2 {
                    if d2 < best[0].0 {
                        best[1] = best[0];
                        best[0] = (d2, j);
                    } else if d2 < best[1].0 {
                        best[1] = (d2, j);
                    }
                }
            }
            let n0 = self.proposals.len();
            for &(d2, j) in &best {
                if j != u32::MAX && self.proposals.len() < self.proposals.capacity() {
                    self.proposals.push(Proposal::key(d2, pi as u32, j));
                    let count = &mut self.cluster_props[j as usize];
                    *count = count.saturating_add(1);
                }
            }
            n_proposing += usize::from(self.proposals.len() > n0);
        }
        n_proposing
    }

    /// Pair every star whose proposed clusters nobody else proposes with its nearest one, into
    /// `pairs` (star order); the proposals of the other stars into `contested`.
    #[inline]
    fn pair_uncontested(&mut self) {
        // The proposals are in star order, a star's one or two adjacent.
        self.contested.clear();
        let mut k = 0;
        while k < self.proposals.len() {
            let pred = Proposal::from_key(self.proposals[k]).pred;
            let mut end = k + 1;
            while end < self.proposals.len() && Proposal::from_key(self.proposals[end]).pred == pred {
                end += 1;
            }
            let group = &self.proposals[k..end];
            if group.iter().all(|&key| self.cluster_props[Proposal::from_key(key).cluster as usize] == 1) {
                if let Some(&key) = group.iter().min() {
                    let prop = Proposal::from_key(key);
                    self.pairs.push((prop.pred, prop.cluster));
                }
            } else {
                self.contested.extend_from_slice(group);
            }
            k = end;
        }
    }

    /// Merge the two star-ordered lists `pairs` and `contested_pairs` into `pairs`, from the
    /// back, in place.
    #[inline]
    fn merge_contested(&mut self) {
        let (na, nb) = (self.pairs.len(), self.contested_pairs.len());
        self.pairs.resize(na + nb, (0, 0));
        let (mut i, mut j) = (na, nb);
        for w in (0..na + nb).rev() {
            if j == 0 {
                break;
            }
            if i > 0 && self.pairs[i - 1] > self.contested_pairs[j - 1] {
                self.pairs[w] = self.pairs[i - 1];
                i -= 1;
            } else {
                self.pairs[w] = self.contested_pairs[j - 1];
                j -= 1;
            }
        }
    }
}

/// Greedy one-to-one pass over `proposals` sorted by key (distance first): a proposal is accepted
/// when neither its star nor its cluster is taken yet, while `pairs` (cleared first) has room.
fn greedy(
    proposals: &[u128],
    n_stars: usize,
    n_clusters: usize,
    star_taken: &mut Vec<bool>,
    cluster_taken: &mut Vec<bool>,
    pairs: &mut Vec<(u32, u32)>,
) {
    star_taken.clear();
    star_taken.resize(n_stars, false);
    cluster_taken.clear();
    cluster_taken.resize(n_clusters, false);
    pairs.clear();
    for &key in proposals {
        let prop = Proposal::from_key(key);
        let (pi, cj) = (prop.pred as usize, prop.cluster as usize);
        if pairs.len() == pairs.capacity() {
            break;
        }
        let (Some(st), Some(ct)) = (star_taken.get(pi), cluster_taken.get(cj)) else { continue };
        if *st || *ct {
            continue;
        }
        star_taken[pi] = true;
        cluster_taken[cj] = true;
        pairs.push((prop.pred, prop.cluster));
    }
}

#[cfg(test)]
mod tests {
    use super::super::fixtures::*;
    use super::super::{StarIdConfig, StarIdMethod, StarIdentifier};
    use super::*;
    use crate::camera::CameraModel;
    use crate::catalog::StarCatalog;
    use crate::{Quat, Vec2};

    #[test]
    fn test_nearest_fails_with_one_degree_prior_error() {
        let (correct, _wrong, n, _) = run(StarIdMethod::Nearest, 1.0, 0.2, 101);
        assert!((correct as f64) < 0.1 * n as f64, "{correct} of {n}");
        let (correct, wrong, n, _) = run(StarIdMethod::Nearest, 0.0, 0.0, 101);
        assert_eq!(wrong, 0);
        assert!(correct as f64 >= 0.95 * n as f64, "{correct} of {n}");
    }

    #[test]
    fn test_matching_equals_greedy_over_all_proposals() {
        // Stars whose clusters no other star proposes are paired directly and only the rest go
        // through the greedy pass; the result must be the greedy pass over every proposal, also
        // with radii wide enough for many stars to share clusters.
        let cat = random_catalog(31);
        let cam = CameraModel::vbs();
        let q = q_true();
        let frame = make_frame(&cat, &cam, &q, 9, 0.1, 300);
        let skip = vec![false; frame.clusters.len()];
        let mut id = StarIdentifier::new(StarIdConfig::default(), 1024, 1024).unwrap();
        let mut out = Vec::with_capacity(1024);
        id.identify(&frame.clusters, &skip, &cat, &cam, &q, &mut out);
        let mut shared = 0;
        for (radius, region) in [(1.5, true), (6.0, false), (25.0, true), (40.0, false)] {
            let n = id.match_nearest(&frame.clusters, radius, region);
            let mut props = Vec::new();
            let mut proposers = vec![0u32; frame.clusters.len()];
            for (pi, p) in id.pred.iter().enumerate() {
                if !(if region { p.in_region } else { p.in_image }) {
                    continue;
                }
                let mut near: Vec<(f64, u32)> = id
                    .xorder
                    .iter()
                    .map(|&j| {
                        let c = &frame.clusters[j as usize];
                        ((c.x - p.x) * (c.x - p.x) + (c.y - p.y) * (c.y - p.y), j)
                    })
                    .filter(|&(d2, _)| d2 <= radius * radius)
                    .collect();
                near.sort_by(|a, b| a.0.total_cmp(&b.0));
                for &(d2, j) in near.iter().take(2) {
                    props.push(Proposal::key(d2, pi as u32, j));
                    proposers[j as usize] += 1;
                }
            }
            shared += proposers.iter().filter(|&&k| k > 1).count();
            props.sort_unstable();
            let (mut st, mut ct, mut want) = (Vec::new(), Vec::new(), Vec::with_capacity(1024));
            greedy(&props, id.pred.len(), frame.clusters.len(), &mut st, &mut ct, &mut want);
            want.sort_unstable();
            assert_eq!(&id.pairs[..n], &want[..], "radius {radius} region {region}");
        }
        assert!(shared > 20, "the wide radii make stars share clusters ({shared})");
    }

    #[test]
    fn test_shared_x_order_gives_the_same_identification() {
        let cat = random_catalog(29);
        let cam = CameraModel::vbs();
        let q = q_true();
        let mut frame = make_frame(&cat, &cam, &q, 8, 0.1, 25);
        frame.clusters[3].x = f64::NAN;
        let skip: Vec<bool> = (0..frame.clusters.len()).map(|j| j % 11 == 4).collect();
        let (mut keys, mut tmp, mut order) = (Vec::with_capacity(1024), Vec::with_capacity(1024), Vec::with_capacity(1024));
        crate::track::clusters_by_x(&frame.clusters, &mut keys, &mut tmp, &mut order);
        assert_eq!(order.len(), frame.clusters.len() - 1);
        let config = StarIdConfig::default();
        let mut a_id = StarIdentifier::new(config.clone(), 1024, 1024).unwrap();
        let mut b_id = StarIdentifier::new(config, 1024, 1024).unwrap();
        let (mut a, mut b) = (Vec::with_capacity(1024), Vec::with_capacity(1024));
        let qp = prior(&q, 0.4, 0.2);
        let sa = a_id.identify(&frame.clusters, &skip, &cat, &cam, &qp, &mut a);
        let sb = b_id.identify_with_dirs(&frame.clusters, &skip, &cat, &cam, &qp, &[], &order, &mut b);
        assert_eq!(sa, sb);
        assert_eq!(a, b);
        assert!(a.len() > 10);
        // An order with a bad index is ignored.
        let sc = b_id.identify_with_dirs(&frame.clusters, &skip, &cat, &cam, &qp, &[], &[1, 100_000], &mut b);
        assert_eq!(sa, sc);
        assert_eq!(a, b);
    }

    #[test]
    fn test_nearest_is_one_to_one_closest_first() {
        // Two stars 2 px apart and one cluster between them, closer to the second.
        let cam = CameraModel::vbs();
        let q = Quat::identity();
        let dirs = [cam.unproject(&Vec2::new(300.0, 200.0)), cam.unproject(&Vec2::new(302.0, 200.0))];
        let ra: Vec<f64> = dirs.iter().map(|d| d.y.atan2(d.x)).collect();
        let dec: Vec<f64> = dirs.iter().map(|d| d.z.asin()).collect();
        let cat = StarCatalog::new(&ra, &dec, &[5.0, 5.5], &[1, 2]).unwrap();
        let clusters = [
            Cluster { x: 301.3, y: 200.0, weighted_size: 1.0, ..Default::default() },
            Cluster { x: 298.0, y: 200.0, weighted_size: 1.0, ..Default::default() },
        ];
        let cfg = StarIdConfig { method: StarIdMethod::Nearest, ..Default::default() };
        let mut id = StarIdentifier::new(cfg, 16, 16).unwrap();
        let mut out = Vec::with_capacity(16);
        id.identify(&clusters, &[], &cat, &cam, &q, &mut out);
        assert_eq!(out.len(), 2);
        let m0 = out.iter().find(|m| m.cluster == 0).unwrap();
        let m1 = out.iter().find(|m| m.cluster == 1).unwrap();
        assert_eq!(cat.id(m0.star), 2, "the closer star takes the shared cluster");
        assert_eq!(cat.id(m1.star), 1, "the other star falls back to its second choice");
        assert!((m0.x_pred - 302.0).abs() < 1e-6 && (m0.y_pred - 200.0).abs() < 1e-6);
    }
}
