//! Rectangular linear assignment (the paper's Hungarian method, 2.2), written for flight:
//! buffers sized once, bounded loops, no allocation per solve.
//!
//! OWNER: stages.

/// Assignment solver errors.
#[derive(Debug, Clone, PartialEq)]
pub enum Error {
    /// The problem is larger than the capacity given at construction.
    Capacity { rows: usize, cols: usize, max_rows: usize, max_cols: usize },
    /// The cost slice length is not rows * cols.
    Shape { len: usize, rows: usize, cols: usize },
    /// A cost is NaN or negative infinity.
    InvalidCost { row: usize, col: usize },
}

impl core::fmt::Display for Error {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        match self {
            Error::Capacity { rows, cols, max_rows, max_cols } => {
                write!(f, "{rows}x{cols} problem exceeds capacity {max_rows}x{max_cols}")
            }
            Error::Shape { len, rows, cols } => write!(f, "cost has {len} entries, not {rows}x{cols}"),
            Error::InvalidCost { row, col } => write!(f, "invalid cost at ({row}, {col})"),
        }
    }
}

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
    // work buffers, sized at construction
}

impl LapSolver {
    /// Solver for problems up to `max_rows x max_cols`.
    pub fn new(max_rows: usize, max_cols: usize) -> Self {
        todo!()
    }

    /// Solve; writes `row_to_col[r] = Some(c)` or `None`; returns the total cost of the assigned
    /// pairs. `row_to_col.len()` must be at least `rows`.
    pub fn solve(&mut self, cost: &[f64], rows: usize, cols: usize, row_to_col: &mut [Option<u32>]) -> Result<f64, Error> {
        todo!()
    }
}
