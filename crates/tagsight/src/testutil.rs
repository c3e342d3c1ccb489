//! Helpers shared by the unit tests.

/// A `w` x `h` gray image whose pixel is the mean of `level(x, y)` over `ss` x `ss` subsamples spread
/// evenly over it (pixel centres at integers), rounded: the test scenes' supersampling renderer.
pub(crate) fn supersample(w: usize, h: usize, ss: usize, level: impl Fn(f64, f64) -> f64) -> Vec<u8> {
    let mut out = vec![0u8; w * h];
    for y in 0..h {
        for x in 0..w {
            let mut acc = 0.0;
            for j in 0..ss {
                for i in 0..ss {
                    let sx = x as f64 - 0.5 + (i as f64 + 0.5) / ss as f64;
                    let sy = y as f64 - 0.5 + (j as f64 + 0.5) / ss as f64;
                    acc += level(sx, sy);
                }
            }
            out[y * w + x] = (acc / (ss * ss) as f64).round() as u8;
        }
    }
    out
}

/// Tiny deterministic RNG (xorshift64 + Box–Muller).
pub(crate) struct Rng(pub u64);

impl Rng {
    pub fn uniform(&mut self) -> f64 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        (self.0 >> 11) as f64 / (1u64 << 53) as f64
    }

    pub fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-300);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}
