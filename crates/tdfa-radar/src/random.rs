//! Seeded randomness: every draw in the tdfa crates goes through a [`ChaCha8Rng`]
//! that the caller passes in, so the same seed gives the same result
//! whatever the thread count.

use rand_chacha::ChaCha8Rng;
use rand_chacha::rand_core::{Rng, SeedableRng};

/// The generator for scan `index` of a batch run with `seed`.
///
/// [`crate::EgoVelocityEstimator::estimate_batch`] gives scan `i` exactly
/// this generator, so a sequential loop that calls
/// [`crate::EgoVelocityEstimator::estimate`] with `scan_rng(seed, i)` gets the
/// same results as the batch, on any number of threads.
pub fn scan_rng(seed: u64, index: usize) -> ChaCha8Rng {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(index as u64);
    rng
}

/// A uniform index in `0..n` (`n > 0`), by Lemire's multiply-shift. Its bias
/// is at most `n / 2^64`, far below anything a RANSAC can notice.
#[inline]
pub fn uniform_index(rng: &mut ChaCha8Rng, n: usize) -> usize {
    ((u128::from(rng.next_u64()) * n as u128) >> 64) as usize
}

/// A uniform draw in `[0, 1)` with 53 random bits.
#[inline]
pub fn uniform01(rng: &mut ChaCha8Rng) -> f64 {
    (rng.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
}

/// A uniform draw in `[lo, hi)`.
#[inline]
pub fn uniform(rng: &mut ChaCha8Rng, lo: f64, hi: f64) -> f64 {
    lo + (hi - lo) * uniform01(rng)
}

/// A standard normal draw (Box-Muller; one of the pair is discarded to keep
/// the generator stateless).
pub fn gaussian(rng: &mut ChaCha8Rng) -> f64 {
    // 1 - u is in (0, 1], so the log is finite.
    let u1 = 1.0 - uniform01(rng);
    let u2 = uniform01(rng);
    (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn uniform_index_stays_in_range_and_covers_it() {
        let mut rng = scan_rng(7, 0);
        let mut seen = [0usize; 5];
        for _ in 0..5000 {
            seen[uniform_index(&mut rng, 5)] += 1;
        }
        assert!(seen.iter().all(|&c| c > 800), "{seen:?}");
    }

    #[test]
    fn gaussian_has_unit_variance() {
        let mut rng = scan_rng(1, 2);
        let n = 20_000;
        let xs: Vec<f64> = (0..n).map(|_| gaussian(&mut rng)).collect();
        let mean = xs.iter().sum::<f64>() / n as f64;
        let var = xs.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n as f64;
        assert!(mean.abs() < 0.03, "{mean}");
        assert!((var - 1.0).abs() < 0.05, "{var}");
    }

    #[test]
    fn streams_differ_and_repeat() {
        let a: Vec<u64> = (0..4).map(|_| scan_rng(3, 0).next_u64()).collect();
        assert!(a.windows(2).all(|w| w[0] == w[1]));
        assert_ne!(scan_rng(3, 0).next_u64(), scan_rng(3, 1).next_u64());
    }
}
