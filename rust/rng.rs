//! The crate's one random-number generator: SplitMix64 (Steele, Lea & Flood
//! 2014), used for the IK restarts, the MLP's initial weights and the
//! training shuffle. Tiny and deterministic, so results are reproducible and
//! the crate needs no `rand` at run time.

/// SplitMix64: a 64-bit state advanced by the golden-ratio increment, then mixed.
#[derive(Debug, Clone)]
pub(crate) struct SplitMix64(pub(crate) u64);

impl SplitMix64 {
    pub(crate) fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }

    /// Uniform in `[0, 1)` with 53 random bits (the scaling by 2^-53 is exact).
    pub(crate) fn next_f64(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }

    /// Standard normal by Box-Muller.
    pub(crate) fn next_normal(&mut self) -> f64 {
        let u1 = 1.0 - self.next_f64(); // (0, 1]
        let u2 = self.next_f64();
        (-2.0 * u1.ln()).sqrt() * (std::f64::consts::TAU * u2).cos()
    }

    /// Uniform in `0..n` (n >= 1) by Lemire's multiply-shift (bias < n / 2^64).
    pub(crate) fn below(&mut self, n: usize) -> usize {
        ((self.next_u64() as u128 * n as u128) >> 64) as usize
    }

    /// Fisher-Yates.
    pub(crate) fn shuffle<T>(&mut self, v: &mut [T]) {
        for i in (1..v.len()).rev() {
            let j = self.below(i + 1);
            v.swap(i, j);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The reference stream of SplitMix64 seeded with 1234567 (from the
    /// authors' C code), and the float scalings the copies this replaced used.
    #[test]
    fn the_stream_is_the_reference_one() {
        let mut r = SplitMix64(1234567);
        let first = [
            6457827717110365317u64,
            3203168211198807973,
            9817491932198370423,
            4593380528125082431,
            16408922859458223821,
        ];
        for &want in &first {
            assert_eq!(r.next_u64(), want);
        }
        for seed in [0u64, 1, 0x5eed_0f1c_2024, u64::MAX] {
            let (mut a, mut b) = (SplitMix64(seed), SplitMix64(seed));
            for _ in 0..1000 {
                let z = b.next_u64();
                // The IK restarts' former `(z >> 11) as f64 / 2^53`.
                let old = (z >> 11) as f64 / (1u64 << 53) as f64;
                assert_eq!(a.next_f64().to_bits(), old.to_bits());
            }
        }
    }

    #[test]
    fn below_and_shuffle_stay_in_range() {
        let mut r = SplitMix64(7);
        for n in 1..50 {
            assert!(r.below(n) < n);
        }
        let mut v: Vec<usize> = (0..20).collect();
        r.shuffle(&mut v);
        let mut s = v.clone();
        s.sort();
        assert_eq!(s, (0..20).collect::<Vec<_>>());
    }
}
