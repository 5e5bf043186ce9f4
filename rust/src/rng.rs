//! The loader's random numbers: SplitMix64 streams keyed by what they draw for (seed, epoch,
//! clip, negative), never by thread order, so that an epoch is the same whatever the thread
//! count. Sampling (`sample.rs`) shuffles with it, assembly (`pipeline/assemble.rs`) draws each
//! clip's augmentation with it.

/// A small, fast, well-mixed generator (SplitMix64). Streams are keyed by what they draw for
/// (seed, epoch, clip), never by thread order.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(key: u64) -> Rng {
        Rng(key)
    }

    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        mix(self.0)
    }

    /// Uniform in `[0, n)`; `n > 0`.
    pub fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Uniform in `[0, 1)`.
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Uniform in `[lo, hi)`.
    pub fn uniform(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

fn mix(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// A key for an RNG stream from a list of integers.
pub fn key(parts: &[u64]) -> u64 {
    parts.iter().fold(0x5EED_C0DE_u64, |acc, &p| {
        mix(acc ^ mix(p.wrapping_add(0x632B_E59B_D9B4_E019)))
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn streams_are_pure_functions_of_their_key() {
        let draw = |k: u64| {
            let mut r = Rng::new(k);
            (0..4).map(|_| r.next_u64()).collect::<Vec<_>>()
        };
        assert_eq!(draw(key(&[1, 2])), draw(key(&[1, 2])));
        assert_ne!(draw(key(&[1, 2])), draw(key(&[2, 1])));
    }

    #[test]
    fn draws_stay_in_their_ranges() {
        let mut r = Rng::new(7);
        for _ in 0..10_000 {
            assert!(r.below(3) < 3);
            let u = r.uniform(-2.0, 5.0);
            assert!((-2.0..5.0).contains(&u));
        }
        // `below` is unbiased enough to hit every value of a small range about equally.
        let mut counts = [0usize; 4];
        for _ in 0..40_000 {
            counts[r.below(4)] += 1;
        }
        assert!(
            counts.iter().all(|&c| (9_000..11_000).contains(&c)),
            "{counts:?}"
        );
    }
}
