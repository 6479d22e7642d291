//! The 3x3 median filter over the background mesh (paper 2.1; as SEP/SExtractor filter theirs):
//! a cell dominated by a bright extended source takes its neighbours' level. In: the cells' B
//! and sigma; out: the same, filtered, with a linear extension beyond the mesh edges. Branch-free
//! median of nine by a fixed network; never allocates, never panics.

use crate::detect::Detector;

/// Median of nine values by a fixed network of 19 compare-exchanges: branch-free, where a sort
/// by insertion mispredicts on every mesh cell; written out so that the values stay in registers.
// Only p4 is read at the end: the other outputs of the last exchanges are unused.
#[allow(unused_assignments)]
#[inline]
fn median9(p: [f64; 9]) -> f64 {
    let [mut p0, mut p1, mut p2, mut p3, mut p4, mut p5, mut p6, mut p7, mut p8] = p;
    macro_rules! ce {
        ($($a:ident $b:ident),*) => {$(
            let (x, y) = ($a, $b);
            $a = x.min(y);
            $b = x.max(y);
        )*};
    }
    ce!(p1 p2, p4 p5, p7 p8, p0 p1, p3 p4, p6 p7, p1 p2, p4 p5, p7 p8, p0 p3);
    ce!(p5 p8, p4 p7, p3 p6, p1 p4, p2 p5, p4 p7, p4 p2, p6 p4, p4 p2);
    p4
}

impl Detector {
    /// 3x3 median filter over the mesh, for B and sigma: a cell dominated by a bright extended
    /// source takes its neighbours' level. Beyond the mesh edges the neighbours are extrapolated
    /// linearly (`2 v[0] - v[1]`), so that a gradient passes unchanged up to the border (plain
    /// reflection or truncation would pull the edge cells towards their inner neighbours).
    pub(super) fn median_filter_mesh(&mut self) {
        let (nx, ny) = (self.n_mx, self.n_my);
        let ex = nx + 2;
        let Self { cell_bg, cell_sigma, mesh_ext, mesh_tmp, .. } = self;
        if nx == 0 || ny == 0 || mesh_ext.len() != ex * (ny + 2) || cell_bg.len() != nx * ny {
            return;
        }
        // Neighbours used by the extrapolation at each end of an axis (the cell itself when the
        // axis has one cell).
        let (x1, xm) = (1.min(nx - 1), nx.saturating_sub(2));
        let (y1, ym) = (1.min(ny - 1), ny.saturating_sub(2));
        for pass in 0..2 {
            let src: &[f64] = if pass == 0 { cell_bg } else { cell_sigma };
            // The mesh with its one-cell linear extension, built once so that the 3x3 windows
            // read it directly: rows extended along x, then the first and last rows along y
            // from the extended rows (corners included).
            for (e, s) in mesh_ext.chunks_exact_mut(ex).skip(1).zip(src.chunks_exact(nx)) {
                e[1..=nx].copy_from_slice(s);
                e[0] = 2.0 * s[0] - s[x1];
                e[nx + 1] = 2.0 * s[nx - 1] - s[xm];
            }
            let (top, rest) = mesh_ext.split_at_mut(ex);
            let (inner, bottom) = rest.split_at_mut(ny * ex);
            let row = |k: usize| &inner[k * ex..(k + 1) * ex];
            for ((t, &a), &b) in top.iter_mut().zip(row(0)).zip(row(y1)) {
                *t = 2.0 * a - b;
            }
            for ((t, &a), &b) in bottom.iter_mut().zip(row(ny - 1)).zip(row(ym)) {
                *t = 2.0 * a - b;
            }
            let ext: &[f64] = mesh_ext;
            for (out_row, rows) in mesh_tmp.chunks_exact_mut(nx).zip(ext.windows(3 * ex).step_by(ex)) {
                let (r0, r12) = rows.split_at(ex);
                let (r1, r2) = r12.split_at(ex);
                let windows = r0.windows(3).zip(r1.windows(3)).zip(r2.windows(3));
                for (o, ((a, b), c)) in out_row.iter_mut().zip(windows) {
                    *o = median9([a[0], a[1], a[2], b[0], b[1], b[2], c[0], c[1], c[2]]);
                }
            }
            if pass == 0 {
                cell_bg.copy_from_slice(mesh_tmp);
            } else {
                cell_sigma.copy_from_slice(mesh_tmp);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testutil::Rng;

    #[test]
    fn test_median9_network_matches_a_sort() {
        let mut rng = Rng(17);
        for trial in 0..5000 {
            let mut v = [0.0f64; 9];
            for x in v.iter_mut() {
                // Few distinct values on every other trial, for ties.
                *x = if trial % 2 == 0 { (rng.uniform() * 4.0).floor() } else { rng.normal() };
            }
            let mut sorted = v;
            sorted.sort_by(|a, b| a.total_cmp(b));
            assert_eq!(median9(v), sorted[4], "{v:?}");
        }
    }
}
