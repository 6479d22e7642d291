//! Rectangular linear assignment (the paper's Hungarian method, 2.2), written for flight:
//! buffers sized once, bounded loops, no allocation per solve.
//!
//! OWNER: stages.
//!
//! Method: shortest augmenting paths with row and column potentials (Jonker-Volgenant style, in
//! the rectangular form where every row of the smaller side is augmented once, Dijkstra-like,
//! over the columns of the larger side). A problem with more rows than columns is solved on its
//! transpose, read in place from the caller's slice.
//!
//! Forbidden pairs: instead of a large finite penalty (whose size would eat the precision of the
//! real costs), every cost is a pair `(n_forbidden, finite_cost)` compared lexicographically. A
//! forbidden entry is `(1, 0)`, an allowed one `(0, c)`. The solver minimises the pair sum over
//! complete assignments of the smaller side, which first minimises the number of forbidden pairs
//! (so maximises the number of allowed pairs) and then, among those, the finite cost; forbidden
//! pairs are dropped from the answer. Integers and reals under lexicographic order form an ordered
//! group, so the potentials and reduced costs of the shortest-path method carry over unchanged.

/// Assignment solver errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// The problem is larger than the capacity given at construction.
    Capacity { rows: usize, cols: usize, max_rows: usize, max_cols: usize },
    /// The cost slice length is not rows * cols.
    Shape { len: usize, rows: usize, cols: usize },
    /// A cost is NaN or negative infinity, or a finite cost of magnitude above [`MAX_ABS_COST`].
    InvalidCost { row: usize, col: usize },
    /// The output slice `row_to_col` is shorter than the number of rows.
    Output { len: usize, rows: usize },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Capacity { rows, cols, max_rows, max_cols } => {
                write!(f, "{rows}x{cols} problem exceeds capacity {max_rows}x{max_cols}")
            }
            Error::Shape { len, rows, cols } => write!(f, "cost has {len} entries, not {rows}x{cols}"),
            Error::InvalidCost { row, col } => write!(f, "invalid cost at ({row}, {col})"),
            Error::Output { len, rows } => {
                write!(f, "row_to_col has {len} entries, {rows} rows need one each")
            }
        }
    }
}

/// Largest magnitude of a finite cost; sums of such costs over any capacity stay far from overflow.
pub const MAX_ABS_COST: f64 = 1e100;

/// A cost in the lexicographic group: number of forbidden pairs first, then the finite cost.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
struct Lex {
    n: i64,
    c: f64,
}

impl Lex {
    const ZERO: Lex = Lex { n: 0, c: 0.0 };
    /// Larger than any reachable path cost.
    const MAX: Lex = Lex { n: i64::MAX, c: f64::INFINITY };

    #[inline]
    fn add(self, o: Lex) -> Lex {
        Lex { n: self.n + o.n, c: self.c + o.c }
    }
    #[inline]
    fn sub(self, o: Lex) -> Lex {
        Lex { n: self.n - o.n, c: self.c - o.c }
    }
    #[inline]
    fn lt(self, o: Lex) -> bool {
        self.n < o.n || (self.n == o.n && self.c < o.c)
    }
}

const NONE: usize = usize::MAX;

/// Minimum-cost rectangular assignment (Jonker-Volgenant / shortest augmenting path).
///
/// Costs are row-major `rows x cols`; `f64::INFINITY` marks a forbidden (gated) pair, which is
/// never assigned. Each row gets at most one column and each column at most one row; as many
/// pairs as possible are assigned among the allowed ones, with minimum total cost among those
/// maximum matchings (the semantics of `scipy.optimize.linear_sum_assignment` restricted to the
/// finite entries).
#[derive(Debug, Clone)]
pub struct LapSolver {
    max_rows: usize,
    max_cols: usize,
    /// Row potentials (rows of the internal, short-side-first problem).
    u: Vec<Lex>,
    /// Column potentials.
    v: Vec<Lex>,
    /// Tentative shortest path cost to each column in the current augmentation.
    dist: Vec<Lex>,
    /// Predecessor row of each column on the current shortest path tree.
    path: Vec<usize>,
    col_of_row: Vec<usize>,
    row_of_col: Vec<usize>,
    row_seen: Vec<bool>,
    col_seen: Vec<bool>,
    /// Columns not yet settled in the current augmentation (swap-remove list).
    remaining: Vec<usize>,
}

/// Read access to the internal problem: `n_short x n_long`, possibly the transpose of the input.
struct View<'a> {
    cost: &'a [f64],
    cols: usize,
    transposed: bool,
    shift: f64,
}

impl View<'_> {
    /// Lexicographic cost of internal entry (i, j); the input was validated, so indices are in range.
    #[inline]
    fn at(&self, i: usize, j: usize) -> Lex {
        let k = if self.transposed { j * self.cols + i } else { i * self.cols + j };
        let c = self.cost.get(k).copied().unwrap_or(f64::INFINITY);
        if c == f64::INFINITY {
            Lex { n: 1, c: 0.0 }
        } else {
            Lex { n: 0, c: c - self.shift }
        }
    }
}

impl LapSolver {
    /// Solver for problems up to `max_rows x max_cols`.
    pub fn new(max_rows: usize, max_cols: usize) -> Self {
        let n = max_rows.max(max_cols);
        let short = max_rows.min(max_cols);
        Self {
            max_rows,
            max_cols,
            u: vec![Lex::ZERO; short],
            v: vec![Lex::ZERO; n],
            dist: vec![Lex::ZERO; n],
            path: vec![NONE; n],
            col_of_row: vec![NONE; short],
            row_of_col: vec![NONE; n],
            row_seen: vec![false; short],
            col_seen: vec![false; n],
            remaining: vec![0; n],
        }
    }

    /// Largest problem, rows x columns.
    pub fn capacity(&self) -> (usize, usize) {
        (self.max_rows, self.max_cols)
    }

    /// Solve; writes `row_to_col[r] = Some(c)` or `None`; returns the total cost of the assigned
    /// pairs. `row_to_col.len()` must be at least `rows`.
    pub fn solve(
        &mut self,
        cost: &[f64],
        rows: usize,
        cols: usize,
        row_to_col: &mut [Option<u32>],
    ) -> Result<f64, Error> {
        if rows > self.max_rows || cols > self.max_cols {
            return Err(Error::Capacity { rows, cols, max_rows: self.max_rows, max_cols: self.max_cols });
        }
        if rows.checked_mul(cols) != Some(cost.len()) {
            return Err(Error::Shape { len: cost.len(), rows, cols });
        }
        if row_to_col.len() < rows {
            return Err(Error::Output { len: row_to_col.len(), rows });
        }
        let mut min_cost = f64::INFINITY;
        for (k, &c) in cost.iter().enumerate() {
            if c.is_nan() || c == f64::NEG_INFINITY || (c.is_finite() && c.abs() > MAX_ABS_COST) {
                return Err(Error::InvalidCost { row: k / cols.max(1), col: k % cols.max(1) });
            }
            if c < min_cost {
                min_cost = c;
            }
        }
        for slot in row_to_col.iter_mut().take(rows) {
            *slot = None;
        }
        if rows == 0 || cols == 0 || min_cost == f64::INFINITY {
            return Ok(0.0);
        }
        let transposed = rows > cols;
        let (n_short, n_long) = if transposed { (cols, rows) } else { (rows, cols) };
        // A global shift makes every finite cost >= 0 (the shortest-path step needs non-negative
        // reduced costs at the start); it changes every complete assignment with the same number
        // of forbidden pairs by the same amount, so the optimum is unchanged.
        let view = View { cost, cols, transposed, shift: min_cost };
        self.solve_internal(&view, n_short, n_long);

        let mut total = 0.0;
        for i in 0..n_short {
            let j = self.col_of_row.get(i).copied().unwrap_or(NONE);
            if j == NONE {
                continue;
            }
            let (r, c) = if transposed { (j, i) } else { (i, j) };
            let value = cost.get(r * cols + c).copied().unwrap_or(f64::INFINITY);
            if value.is_finite() {
                if let Some(slot) = row_to_col.get_mut(r) {
                    *slot = Some(c as u32);
                    total += value;
                }
            }
        }
        Ok(total)
    }

    /// Shortest augmenting paths on the internal `n_short x n_long` problem (n_short <= n_long).
    fn solve_internal(&mut self, view: &View<'_>, n_short: usize, n_long: usize) {
        debug_assert!(n_short <= n_long && n_short <= self.u.len() && n_long <= self.v.len());
        self.u[..n_short].fill(Lex::ZERO);
        self.v[..n_long].fill(Lex::ZERO);
        self.col_of_row[..n_short].fill(NONE);
        self.row_of_col[..n_long].fill(NONE);

        for cur_row in 0..n_short {
            self.dist[..n_long].fill(Lex::MAX);
            self.path[..n_long].fill(NONE);
            self.row_seen[..n_short].fill(false);
            self.col_seen[..n_long].fill(false);
            for (k, slot) in self.remaining[..n_long].iter_mut().enumerate() {
                *slot = k;
            }
            let mut n_remaining = n_long;
            let mut min_val = Lex::ZERO;
            let mut i = cur_row;
            let mut sink = NONE;
            // Each pass settles one column, so at most n_long passes.
            for _ in 0..n_long {
                self.row_seen[i] = true;
                let mut lowest = Lex::MAX;
                let mut lowest_at = NONE;
                let ui = self.u[i];
                for (it, &j) in self.remaining[..n_remaining].iter().enumerate() {
                    let r = min_val.add(view.at(i, j)).sub(ui).sub(self.v[j]);
                    if r.lt(self.dist[j]) {
                        self.path[j] = i;
                        self.dist[j] = r;
                    }
                    let d = self.dist[j];
                    // Ties go to a free column: it ends the search sooner.
                    if d.lt(lowest) || (d == lowest && lowest_at != NONE && self.row_of_col[j] == NONE) {
                        lowest = d;
                        lowest_at = it;
                    }
                }
                if lowest_at == NONE {
                    break; // unreachable: every entry is finite in the lexicographic group
                }
                min_val = lowest;
                let j = self.remaining[lowest_at];
                self.col_seen[j] = true;
                n_remaining -= 1;
                self.remaining.swap(lowest_at, n_remaining);
                if self.row_of_col[j] == NONE {
                    sink = j;
                    break;
                }
                i = self.row_of_col[j];
            }
            if sink == NONE {
                // Cannot happen with n_short <= n_long; leave the row unassigned rather than panic.
                continue;
            }
            // Dual update keeps reduced costs non-negative and zero on the matching.
            self.u[cur_row] = self.u[cur_row].add(min_val);
            for r in 0..n_short {
                if self.row_seen[r] && r != cur_row {
                    let c = self.col_of_row[r];
                    if c != NONE {
                        self.u[r] = self.u[r].add(min_val.sub(self.dist[c]));
                    }
                }
            }
            for c in 0..n_long {
                if self.col_seen[c] {
                    self.v[c] = self.v[c].sub(min_val.sub(self.dist[c]));
                }
            }
            // Augment along the path back to cur_row; it has at most n_short rows.
            let mut j = sink;
            for _ in 0..n_short {
                let r = self.path[j];
                if r == NONE {
                    break;
                }
                self.row_of_col[j] = r;
                let previous = self.col_of_row[r];
                self.col_of_row[r] = j;
                if r == cur_row {
                    break;
                }
                j = previous;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const INF: f64 = f64::INFINITY;

    use crate::testutil::Rng;

    /// Exact optimum by dynamic programming over rows and the set of used columns (cols <= 12):
    /// maximum number of allowed pairs, then minimum cost. Returns (pairs, cost).
    fn brute_force(cost: &[f64], rows: usize, cols: usize) -> (usize, f64) {
        let n_masks = 1usize << cols;
        // best[mask] = (pairs, cost) over the rows processed so far with exactly `mask` used.
        let mut best = vec![None::<(usize, f64)>; n_masks];
        best[0] = Some((0, 0.0));
        let better = |a: (usize, f64), b: Option<(usize, f64)>| match b {
            None => true,
            Some(b) => a.0 > b.0 || (a.0 == b.0 && a.1 < b.1),
        };
        for r in 0..rows {
            let mut next = best.clone(); // row r left unassigned
            for (mask, b) in best.iter().enumerate().take(n_masks) {
                let Some((p, c)) = *b else { continue };
                for col in 0..cols {
                    let w = cost[r * cols + col];
                    if mask & (1 << col) != 0 || !w.is_finite() {
                        continue;
                    }
                    let cand = (p + 1, c + w);
                    let m2 = mask | (1 << col);
                    if better(cand, next[m2]) {
                        next[m2] = Some(cand);
                    }
                }
            }
            best = next;
        }
        let mut out: Option<(usize, f64)> = None;
        for b in best.into_iter().flatten() {
            if better(b, out) {
                out = Some(b);
            }
        }
        out.unwrap_or((0, 0.0))
    }

    /// Checks the assignment is a valid matching of allowed pairs and returns (pairs, cost).
    fn check_assignment(
        cost: &[f64],
        rows: usize,
        cols: usize,
        a: &[Option<u32>],
        total: f64,
    ) -> (usize, f64) {
        let mut used = vec![false; cols];
        let mut pairs = 0;
        let mut sum = 0.0;
        for (r, slot) in a.iter().take(rows).enumerate() {
            if let Some(c) = *slot {
                let c = c as usize;
                assert!(c < cols, "column {c} out of range");
                assert!(!used[c], "column {c} assigned twice");
                used[c] = true;
                let w = cost[r * cols + c];
                assert!(w.is_finite(), "forbidden pair ({r}, {c}) assigned");
                pairs += 1;
                sum += w;
            }
        }
        assert!((sum - total).abs() < 1e-9 * (1.0 + sum.abs()), "returned total {total} != {sum}");
        (pairs, sum)
    }

    fn random_problem(rng: &mut Rng, rows: usize, cols: usize, p_forbidden: f64, integer: bool) -> Vec<f64> {
        (0..rows * cols)
            .map(|_| {
                if rng.uniform() < p_forbidden {
                    INF
                } else if integer {
                    // Integer costs create many ties, a harder case for tie handling.
                    rng.below(5) as f64 - 1.0
                } else {
                    rng.uniform() * 100.0 - 20.0
                }
            })
            .collect()
    }

    #[test]
    fn test_solver_matches_brute_force_on_random_rectangular_problems() {
        let mut rng = Rng(12345);
        let mut solver = LapSolver::new(8, 8);
        let mut out = vec![None; 8];
        for trial in 0..1500 {
            let rows = rng.below(9);
            let cols = rng.below(9);
            let p_forbidden = [0.0, 0.2, 0.5, 0.8][trial % 4];
            let integer = trial % 3 == 0;
            let cost = random_problem(&mut rng, rows, cols, p_forbidden, integer);
            let total = solver.solve(&cost, rows, cols, &mut out).unwrap();
            let (pairs, sum) = check_assignment(&cost, rows, cols, &out, total);
            let (bf_pairs, bf_cost) = brute_force(&cost, rows, cols);
            assert_eq!(pairs, bf_pairs, "trial {trial}: {rows}x{cols} {cost:?}");
            assert!(
                (sum - bf_cost).abs() < 1e-9,
                "trial {trial}: cost {sum} vs {bf_cost}, {rows}x{cols} {cost:?}"
            );
        }
    }

    #[test]
    fn test_known_square_problem() {
        // scipy's documented example: optimum 5 with rows -> cols 1, 0, 2.
        let cost = [4.0, 1.0, 3.0, 2.0, 0.0, 5.0, 3.0, 2.0, 2.0];
        let mut s = LapSolver::new(3, 3);
        let mut out = [None; 3];
        assert_eq!(s.solve(&cost, 3, 3, &mut out).unwrap(), 5.0);
        assert_eq!(out, [Some(1), Some(0), Some(2)]);
    }

    #[test]
    fn test_more_rows_than_columns_leaves_the_costliest_rows_unassigned() {
        let cost = [1.0, 9.0, 9.0, 2.0, 5.0, 5.0];
        let mut s = LapSolver::new(3, 2);
        let mut out = [None; 3];
        assert_eq!(s.solve(&cost, 3, 2, &mut out).unwrap(), 3.0);
        assert_eq!(out, [Some(0), Some(1), None]);
    }

    #[test]
    fn test_forbidden_pairs_never_assigned_and_cardinality_first() {
        // Cheapest would be (0,0) alone, but two pairs (0,1) + (1,0) are possible and preferred.
        let cost = [0.0, 100.0, 50.0, INF];
        let mut s = LapSolver::new(2, 2);
        let mut out = [None; 2];
        assert_eq!(s.solve(&cost, 2, 2, &mut out).unwrap(), 150.0);
        assert_eq!(out, [Some(1), Some(0)]);
    }

    #[test]
    fn test_all_forbidden_row_and_all_forbidden_problem() {
        let cost = [INF, INF, INF, 1.0, 2.0, 3.0];
        let mut s = LapSolver::new(2, 3);
        let mut out = [Some(7); 2];
        assert_eq!(s.solve(&cost, 2, 3, &mut out).unwrap(), 1.0);
        assert_eq!(out, [None, Some(0)]);
        let cost = [INF; 6];
        assert_eq!(s.solve(&cost, 2, 3, &mut out).unwrap(), 0.0);
        assert_eq!(out, [None, None]);
    }

    #[test]
    fn test_empty_problems() {
        let mut s = LapSolver::new(4, 4);
        let mut out = [Some(1); 4];
        assert_eq!(s.solve(&[], 0, 3, &mut out).unwrap(), 0.0);
        assert_eq!(out, [Some(1); 4]); // no rows, nothing written
        assert_eq!(s.solve(&[], 3, 0, &mut out).unwrap(), 0.0);
        assert_eq!(out[..3], [None; 3]);
        let mut none: [Option<u32>; 0] = [];
        assert_eq!(s.solve(&[], 0, 0, &mut none).unwrap(), 0.0);
    }

    #[test]
    fn test_large_costs_keep_precision_next_to_forbidden_pairs() {
        // Costs far from zero next to forbidden pairs: millimetre differences on 1e9 still decide.
        let cost = [1e9, 1e9 + 1e-3, INF, 1e9 + 2e-3, 1e9, INF];
        let mut s = LapSolver::new(2, 3);
        let mut out = [None; 2];
        let total = s.solve(&cost, 2, 3, &mut out).unwrap();
        assert_eq!(out, [Some(0), Some(1)]);
        assert!((total - (2e9 + 0.0)).abs() < 1e-6);
    }

    #[test]
    fn test_errors_for_bad_input() {
        let mut s = LapSolver::new(2, 3);
        let mut out = [None; 3];
        assert_eq!(
            s.solve(&[0.0; 9], 3, 3, &mut out),
            Err(Error::Capacity { rows: 3, cols: 3, max_rows: 2, max_cols: 3 })
        );
        assert_eq!(s.solve(&[0.0; 5], 2, 3, &mut out), Err(Error::Shape { len: 5, rows: 2, cols: 3 }));
        assert_eq!(
            s.solve(&[0.0, 0.0, 0.0, 0.0, f64::NAN, 0.0], 2, 3, &mut out),
            Err(Error::InvalidCost { row: 1, col: 1 })
        );
        assert_eq!(
            s.solve(&[0.0, 0.0, f64::NEG_INFINITY, 0.0, 0.0, 0.0], 2, 3, &mut out),
            Err(Error::InvalidCost { row: 0, col: 2 })
        );
        assert_eq!(
            s.solve(&[0.0, 1e200, 0.0, 0.0, 0.0, 0.0], 2, 3, &mut out),
            Err(Error::InvalidCost { row: 0, col: 1 })
        );
        assert_eq!(s.solve(&[0.0; 6], 2, 3, &mut out[..1]), Err(Error::Output { len: 1, rows: 2 }));
    }

    #[test]
    fn test_solver_reuse_does_not_grow_buffers() {
        let mut rng = Rng(7);
        let mut s = LapSolver::new(30, 40);
        let caps = (s.u.capacity(), s.v.capacity(), s.dist.capacity(), s.remaining.capacity());
        let mut out = vec![None; 40];
        for _ in 0..20 {
            let (r, c) = (1 + rng.below(30), 1 + rng.below(40));
            let cost = random_problem(&mut rng, r, c, 0.3, false);
            s.solve(&cost, r, c, &mut out).unwrap();
            // Transposed use of the same solver too.
            let (r2, c2) = (c.min(30), r.min(40));
            let cost2 = random_problem(&mut rng, r2, c2, 0.3, false);
            s.solve(&cost2, r2, c2, &mut out).unwrap();
        }
        assert_eq!(caps, (s.u.capacity(), s.v.capacity(), s.dist.capacity(), s.remaining.capacity()));
    }
}
