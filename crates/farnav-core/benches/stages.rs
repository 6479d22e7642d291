//! Criterion micro-benchmarks per stage (owner: performance).
fn main() {}
