//! Exploration noise correlated in time, for the ε of a = tanh(μ + σε).

use rand::{Rng, RngExt};

/// ε_t = ρ ε_{t−1} + √(1 − ρ²) z_t with z_t ~ N(0, I) and ε_0 = z_0: an AR(1) process (a
/// discretised Ornstein–Uhlenbeck one) whose every ε_t is standard normal, so each action keeps
/// π's law while the noise changes slowly from step to step. ρ = 0 is SAC's independent draw.
/// A policy that samples its noise anew every 50 ms averages a steering error out within a
/// few steps; with ρ = 0.9 (a time constant of about 10 steps) a push to one side lasts long
/// enough to take the car somewhere else.
#[derive(Clone, Debug)]
pub struct CorrelatedNoise {
    correlation: f32,
    noise: Vec<f32>,
    /// The next draw starts an episode: independent of what came before.
    fresh: bool,
}

impl CorrelatedNoise {
    /// Noise for `dim` action components with step-to-step correlation `correlation` in
    /// `[0, 1)`.
    pub fn new(dim: usize, correlation: f64) -> Self {
        assert!(
            (0.0..1.0).contains(&correlation),
            "a correlation in [0, 1): {correlation}"
        );
        Self {
            correlation: correlation as f32,
            noise: vec![0.0; dim],
            fresh: true,
        }
    }

    /// Starts an episode: the next draw is independent of the last episode's noise.
    pub fn reset(&mut self) {
        self.fresh = true;
    }

    /// The next ε.
    pub fn next(&mut self, rng: &mut impl Rng) -> &[f32] {
        let (keep, add) = if self.fresh {
            (0.0, 1.0)
        } else {
            (self.correlation, (1.0 - self.correlation.powi(2)).sqrt())
        };
        self.fresh = false;
        for value in &mut self.noise {
            *value = keep * *value + add * standard_normal(rng);
        }
        &self.noise
    }
}

/// A standard-normal draw (Box–Muller): √(−2 ln u₁) · cos(2π u₂).
pub(crate) fn standard_normal(rng: &mut impl Rng) -> f32 {
    let u1: f64 = 1.0 - rng.random::<f64>();
    let u2: f64 = rng.random();
    ((-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()) as f32
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    /// Over many steps each component is standard normal and its lag-1 correlation is ρ.
    #[test]
    fn the_noise_is_standard_normal_with_the_asked_correlation() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for correlation in [0.0, 0.9] {
            let mut noise = CorrelatedNoise::new(1, correlation);
            let draws: Vec<f64> = (0..200_000)
                .map(|_| f64::from(noise.next(&mut rng)[0]))
                .collect();
            let n = draws.len() as f64;
            let mean = draws.iter().sum::<f64>() / n;
            let variance = draws.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / n;
            let lag1 = draws
                .windows(2)
                .map(|w| (w[0] - mean) * (w[1] - mean))
                .sum::<f64>()
                / (n - 1.0)
                / variance;
            assert!(mean.abs() < 0.03, "mean {mean}");
            assert!((variance - 1.0).abs() < 0.03, "variance {variance}");
            assert!(
                (lag1 - correlation).abs() < 0.01,
                "ρ {correlation}: lag-1 {lag1}"
            );
        }
    }

    #[test]
    fn a_reset_starts_the_noise_afresh() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let mut noise = CorrelatedNoise::new(2, 0.99);
        let first = noise.next(&mut rng).to_vec();
        noise.reset();
        let mut again = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        let _ = standard_normal(&mut again);
        let _ = standard_normal(&mut again);
        let expected = [standard_normal(&mut again), standard_normal(&mut again)];
        assert_eq!(noise.next(&mut rng), expected, "not {first:?} carried on");
    }
}
