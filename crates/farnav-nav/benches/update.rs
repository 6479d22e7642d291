//! Criterion benchmark of one filter update (propagation + gated iterated-EKF line-of-sight
//! update + the estimate's RTN state and sigmas) at the ARGON cadence of 30 s, the quantity the
//! navigation goal bounds (<= 50 us). Only the update is timed (`iter_custom`), not the truth's
//! propagation. Run: `cargo bench -p farnav-nav --bench update`.

use std::hint::black_box;
use std::time::{Duration, Instant};

use criterion::{criterion_group, criterion_main, Criterion};
use farnav_nav::roe::{roe_to_position, roe_to_rtn, stm_numerical, MU_EARTH};
use farnav_nav::{ChaserGeometry, NavConfig, NavFilter, Vec3, Vec6};

fn geometry_at(t: f64) -> (Vec3, Vec3) {
    let a = 7128137.0f64;
    let n = (MU_EARTH / a.powi(3)).sqrt();
    let inc = 98.4f64.to_radians();
    let u = 0.3 + n * t;
    let v = (MU_EARTH / a).sqrt();
    let (su, cu) = u.sin_cos();
    let (si, ci) = inc.sin_cos();
    (a * Vec3::new(cu, su * ci, su * si), v * Vec3::new(-su, cu * ci, cu * si))
}

fn bench_update(c: &mut Criterion) {
    let a = 7128137.0;
    let mut truth = Vec6::new(0.0, 30000.0, 0.0, 300.0, 0.0, 400.0);
    let (r0, v0) = geometry_at(0.0);
    let g0 = ChaserGeometry::new(&r0, &v0, a).unwrap();
    let (pr, pv) = roe_to_rtn(&truth, &g0);
    // The EKF update alone (the batch re-anchoring, once per iod_prior_interval_s, is measured
    // by benchmarks/navigation.py as rows per second of whole sequences).
    let cfg = NavConfig { iod_max_rel_sigma_range: 1.0, batch_until_accepted: true, ..NavConfig::default() };
    let mut f = NavFilter::new(cfg).unwrap();
    f.set_prior(0.0, &g0, &(pr * 1.01), &pv, &Vec3::new(50.0, 300.0, 50.0), &Vec3::repeat(0.01))
        .unwrap();
    // The target moves by the filter's own dynamics, so that every line of sight passes the
    // gate and the update is the full one (a target fixed in ROE drifted out of it: two thirds
    // of the updates measured were rejections, which skip the iterated update).
    let step = |t: &mut f64, truth: &mut Vec6, g_prev: &mut ChaserGeometry| {
        *t += 30.0;
        let (r, v) = geometry_at(*t);
        let g = ChaserGeometry::new(&r, &v, a).unwrap();
        *truth = stm_numerical(g_prev, &g, 30.0).unwrap() * *truth;
        *g_prev = g;
        let los = g.dcm_rtn_from_j2000.transpose() * roe_to_position(truth, &g).0.normalize();
        (g, los)
    };
    // Past the batch phase, into the steady-state filter.
    let (mut t, mut g_prev) = (0.0, g0);
    for _ in 0..400 {
        let (g, los) = step(&mut t, &mut truth, &mut g_prev);
        f.update(t, &g, Some(&los)).unwrap();
    }
    // Every 2000 rows (17 hours) the run starts again from there (outside the timing): a
    // circular Keplerian chaser under a J2 relative model drifts apart over months.
    let start_state = (f.clone(), t, truth, g_prev);
    let mut k = 0u64;
    let mut used = 0u64;
    let mut total = 0u64;
    c.bench_function("nav_update", |b| {
        b.iter_custom(|iters| {
            let mut spent = Duration::ZERO;
            for _ in 0..iters {
                if k % 2000 == 0 {
                    (f, t, truth, g_prev) = start_state.clone();
                }
                k += 1;
                let (g, los) = step(&mut t, &mut truth, &mut g_prev);
                let start = Instant::now();
                let e = black_box(f.update(black_box(t), &g, Some(&los)).unwrap());
                spent += start.elapsed();
                used += e.measurement_used as u64;
                total += 1;
            }
            spent
        })
    });
    eprintln!("lines of sight used: {used} of {total}");
    assert!(used * 100 >= total * 99, "the benchmark measured rejections: {used} of {total} used");
}

criterion_group!(benches, bench_update);
criterion_main!(benches);
