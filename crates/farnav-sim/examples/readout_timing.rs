//! Time one 752 x 580 readout and one batch of 400 star stamps (cargo run --release --example).
use farnav_sim::{draw_stamps, read_out, Canvas, CosmicRays, Readout, Source};
use std::time::Instant;

fn main() {
    // `readout_timing frame|canvas` runs only that case (for instruction counts with perf stat).
    let only = std::env::args().nth(1);
    let run = |case: &str| only.as_deref().is_none_or(|o| o == case);
    let (w, h) = (752, 580);
    let p = Readout {
        gain_dn_per_e: 1.0,
        read_noise_dn: 2.0,
        bias_dn: 10.0,
        sky_dn: 20.0,
        dark_dn: 5.0,
        saturation: 4095.0,
        cosmic: CosmicRays { per_frame: 1.0, dn: 1500.0, max_len_px: 6.0 },
    };
    let mut sig = vec![0.0; w * h];
    let stars: Vec<Source> = (0..400)
        .map(|i| {
            let x = 10.0 + (i * 37 % 730) as f64 + 0.3;
            let y = 10.0 + (i * 53 % 560) as f64 + 0.7;
            Source { x_start: x, y_start: y, x_end: x + 2.6, y_end: y + 0.4, total_dn: 500.0 }
        })
        .collect();
    let n = 50;
    if only.is_none() {
    let t = Instant::now();
    for _ in 0..n {
        draw_stamps(&mut sig, w, h, &stars, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
    }
    println!("stamps  {:.3} ms", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let t = Instant::now();
    for s in 0..n {
        std::hint::black_box(read_out(&sig, w, h, &p, None, None, &[], s as u64).unwrap());
    }
    println!("readout {:.3} ms (with stamps)", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let zero = vec![0.0; w * h];
    let t = Instant::now();
    for s in 0..n {
        std::hint::black_box(read_out(&zero, w, h, &p, None, None, &[], s as u64).unwrap());
    }
    println!("readout {:.3} ms (background only)", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    }
    // A frame as the simulator makes it: 400 faint stars drawn and read out, fresh image each
    // frame, against the canvas that keeps its image and reads untouched blocks from the table.
    let faint: Vec<Source> = stars.iter().map(|s| Source { total_dn: 170.0, ..*s }).collect();
    if run("frame") {
    let t = Instant::now();
    for s in 0..n {
        let mut img = vec![0.0; w * h];
        draw_stamps(&mut img, w, h, &faint, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        std::hint::black_box(read_out(&img, w, h, &p, None, None, &[], s as u64).unwrap());
    }
    println!("frame   {:.3} ms (fresh image, draw_stamps + read_out)", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    }
    if !run("canvas") {
        return;
    }
    let mut canvas = Canvas::new(w, h);
    let t = Instant::now();
    for s in 0..n {
        canvas.draw_stamps(&faint, 0.9, &[(0.0, 0.0)], 0.0, 64).unwrap();
        std::hint::black_box(canvas.read_out(&p, None, None, &[], s as u64).unwrap());
    }
    println!("frame   {:.3} ms (canvas)", t.elapsed().as_secs_f64() * 1e3 / n as f64);
    let t = Instant::now();
    for s in 0..n {
        std::hint::black_box(canvas.read_out(&p, None, None, &[], s as u64).unwrap());
    }
    println!("empty   {:.3} ms (canvas, background only)", t.elapsed().as_secs_f64() * 1e3 / n as f64);
}
