//! The batch homography kernel without Python: `cargo run --release -p tagsight --example bench_homographies`.
//! 200,000 four-point problems (unit square → random 1080p quads), best of 5, on 1 and on all threads.
use std::time::Instant;
use tagsight::homography::{estimate_homographies, HomographyParams};

fn main() {
    let n: usize = std::env::var("N").ok().and_then(|v| v.parse().ok()).unwrap_or(200_000);
    let (mut src, mut dst) = (Vec::with_capacity(n * 8), Vec::with_capacity(n * 8));
    let mut state: u64 = 1;
    let mut r = || {
        state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    for _ in 0..n {
        src.extend_from_slice(&[0.0, 0.0, 1.0, 0.0, 1.0, 1.0, 0.0, 1.0]);
        let (cx, cy, size) = (200.0 + 1500.0 * r(), 200.0 + 700.0 * r(), 30.0 + 270.0 * r());
        for (x, y) in [(-0.5, -0.5), (0.5, -0.5), (0.5, 0.5), (-0.5, 0.5)] {
            dst.push(cx + size * (x + 0.1 * (r() - 0.5)));
            dst.push(cy + size * (y + 0.1 * (r() - 0.5)));
        }
    }
    let mut out = vec![0.0; n * 9];
    let one = rayon::ThreadPoolBuilder::new().num_threads(1).build().expect("a thread pool");
    for normalize in [true, false] {
        let p = HomographyParams { normalize, ..Default::default() };
        let mut per = Vec::new();
        for threads in [1, rayon::current_num_threads()] {
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t0 = Instant::now();
                if threads == 1 {
                    one.install(|| estimate_homographies(&src, &dst, 4, &p, &mut out)).expect("shapes");
                } else {
                    estimate_homographies(&src, &dst, 4, &p, &mut out).expect("shapes");
                }
                best = best.min(t0.elapsed().as_secs_f64());
            }
            per.push(best);
            println!(
                "normalize={normalize} threads={threads}: {:.1} ns/item, {:.2} M/s",
                best / n as f64 * 1e9,
                n as f64 / best / 1e6
            );
        }
        println!("  scaling {:.2}x", per[0] / per[1]);
    }
}
