//! Criterion benchmark of one filter update (propagation + gated iterated-EKF line-of-sight
//! update + the estimate's RTN state and sigmas), the quantity the navigation goal bounds
//! (<= 50 us). Run: `cargo bench -p farnav-nav --bench update`.

use std::hint::black_box;

use criterion::{criterion_group, criterion_main, Criterion};
use farnav_nav::roe::{roe_to_position, roe_to_rtn, MU_EARTH};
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
    let truth = Vec6::new(0.0, 30000.0, 0.0, 300.0, 0.0, 400.0);
    let (r0, v0) = geometry_at(0.0);
    let g0 = ChaserGeometry::new(&r0, &v0, a).unwrap();
    let (pr, pv) = roe_to_rtn(&truth, &g0);
    // The EKF update alone (the batch re-anchoring, once per iod_prior_interval_s, is measured
    // by benchmarks/navigation.py as rows per second of whole sequences).
    let cfg = NavConfig { iod_max_rel_sigma_range: 1.0, batch_until_accepted: true, ..NavConfig::default() };
    let mut f = NavFilter::new(cfg).unwrap();
    f.set_prior(0.0, &g0, &(pr * 1.01), &pv, &Vec3::new(50.0, 300.0, 50.0), &Vec3::repeat(0.01))
        .unwrap();
    // Past the batch phase, into the steady-state filter.
    let mut t = 0.0;
    for _ in 0..400 {
        t += 30.0;
        let (r, v) = geometry_at(t);
        let g = ChaserGeometry::new(&r, &v, a).unwrap();
        let los = g.dcm_rtn_from_j2000.transpose() * roe_to_position(&truth, &g).0.normalize();
        f.update(t, &g, Some(&los)).unwrap();
    }
    c.bench_function("nav_update", |b| {
        b.iter(|| {
            t += 1.0;
            let (r, v) = geometry_at(t);
            let g = ChaserGeometry::new(&r, &v, a).unwrap();
            let los = g.dcm_rtn_from_j2000.transpose() * roe_to_position(&truth, &g).0.normalize();
            black_box(f.update(black_box(t), &g, Some(&los)).unwrap())
        })
    });
}

criterion_group!(benches, bench_update);
criterion_main!(benches);
