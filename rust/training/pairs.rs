//! FERL's training pairs from the traces (each state ranked above the ones
//! after it) and the logistic loss pieces.

pub(super) use crate::mlp::{sigmoid, softplus};

/// One comparison: logit `f(states[b]) - f(states[a])`, label `label`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(super) struct Pair {
    pub(super) a: usize,
    pub(super) b: usize,
    pub(super) label: f64,
}

pub(super) fn build_pairs(offsets: &[std::ops::Range<usize>], equal_ends: bool) -> Vec<Pair> {
    let mut pairs = Vec::new();
    for r in offsets {
        for i in r.clone() {
            for j in i + 1..r.end {
                pairs.push(Pair {
                    a: i,
                    b: j,
                    label: 0.0,
                });
            }
        }
    }
    if equal_ends {
        for (k, rk) in offsets.iter().enumerate() {
            for rl in &offsets[k + 1..] {
                pairs.push(Pair {
                    a: rk.start,
                    b: rl.start,
                    label: 0.5,
                });
                pairs.push(Pair {
                    a: rk.end - 1,
                    b: rl.end - 1,
                    label: 0.5,
                });
            }
        }
    }
    pairs
}

/// `softplus(z) - y z` without overflow.
pub(super) fn bce_with_logits(z: f64, y: f64) -> f64 {
    softplus(z) - y * z
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pairs_follow_the_sign_convention() {
        // Traces of 3 and 2 states: states 0, 1, 2 and 3, 4.
        let pairs = build_pairs(&[0..3, 3..5], true);
        let ordered: Vec<(usize, usize)> = pairs
            .iter()
            .filter(|p| p.label == 0.0)
            .map(|p| (p.a, p.b))
            .collect();
        assert_eq!(ordered, vec![(0, 1), (0, 2), (1, 2), (3, 4)]);
        let equal: Vec<(usize, usize)> = pairs
            .iter()
            .filter(|p| p.label == 0.5)
            .map(|p| (p.a, p.b))
            .collect();
        assert_eq!(equal, vec![(0, 3), (2, 4)]);
        assert_eq!(build_pairs(&[0..3, 3..5], false).len(), 4);
        // Loss of an ordering pair is small when f(a) >> f(b) (f decreasing).
        assert!(bce_with_logits(-20.0, 0.0) < 1e-8);
        assert!(bce_with_logits(20.0, 0.0) > 19.9);
        assert!((bce_with_logits(0.0, 0.5) - std::f64::consts::LN_2).abs() < 1e-15);
        assert!((bce_with_logits(-800.0, 0.5) - 400.0).abs() < 1e-9);
        assert!(sigmoid(-800.0) == 0.0 && sigmoid(800.0) == 1.0);
    }
}
