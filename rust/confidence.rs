//! Confidence in a correction: how well the current feature set explains it.
//!
//! Given the human's correction `u_H` and the smallest correction `u*` that
//! produces the same feature change, the confidence estimate of the paper is
//!
//! ```text
//! beta_hat = k / (2 * lambda * (||u_H||^2 - ||u*||^2))
//! ```
//!
//! where `k` is the action dimension (the length of `u_H` by default) and
//! `lambda > 0` is the effort weight of the human's noisy-rational model. A
//! large `beta_hat` means the features explain the push with little wasted
//! effort (the push is relevant to the features); a small one means most of
//! the effort went into something the features cannot express.

use crate::error::{check_len, Error, Num, Result};

/// Settings for [`confidence`].
#[derive(Debug, Clone, PartialEq)]
pub struct ConfidenceOptions {
    /// Effort weight `lambda` of the human model; must be finite and `> 0`.
    pub lambda: f64,
    /// Numerator `k`; `None` uses the action dimension (the length of
    /// `u_H`). When given it must be finite and `> 0`.
    pub k: Option<f64>,
    /// Upper bound on the returned confidence; must be finite and `> 0`.
    /// Used as the value of an exactly explained correction.
    pub beta_max: f64,
}

impl Default for ConfidenceOptions {
    /// `lambda = 1.0`, `k = None` (action dimension), `beta_max = 1e6`.
    fn default() -> Self {
        ConfidenceOptions {
            lambda: 1.0,
            k: None,
            beta_max: 1e6,
        }
    }
}

/// Which branch of the convention produced the confidence (see [`confidence`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ConfidenceKind {
    /// `gap > 0`: the usual case, `beta = k / (2 lambda gap)`.
    Finite,
    /// `|gap|` is within round-off of zero: `u*` explains `u_H` exactly and the
    /// confidence is `beta_max`.
    Capped,
    /// `gap < 0`: the best explanation needs more effort than the human used;
    /// `beta = k / (2 lambda |gap|)`.
    Excess,
}

/// Result of [`confidence`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Confidence {
    /// The confidence estimate `beta_hat`, in `(0, beta_max]`.
    pub beta: f64,
    /// Which branch produced `beta`.
    pub kind: ConfidenceKind,
    /// `||u_H||^2 - ||u*||^2`, as computed (before any tolerance is applied).
    pub gap: f64,
}

/// Confidence `beta_hat` that the correction `u_h` is explained by the
/// features, given the minimal explaining correction `u_star`.
///
/// Convention, with `gap = ||u_H||^2 - ||u*||^2` and
/// `tol = max(1e-12, 1e-9 * ||u_H||^2)`:
///
/// * `|gap| <= tol`: `u*` explains `u_H` exactly, the confidence would be
///   infinite; `beta = beta_max`, kind [`ConfidenceKind::Capped`].
/// * `gap < -tol`: the best explanation needs *more* effort than the human
///   spent (possible in the shifted problem of Algorithm 2);
///   `beta = k / (2 lambda |gap|)` as in the prior art, kind
///   [`ConfidenceKind::Excess`].
/// * `gap > tol`: `beta = k / (2 lambda gap)`, kind [`ConfidenceKind::Finite`].
///
/// In every branch the returned value is `min(beta, beta_max)`; the kind
/// reports the branch of `gap`, so a `Finite` or `Excess` result can still
/// equal `beta_max` when `k / (2 lambda |gap|)` exceeds it.
///
/// # Errors
///
/// * [`Error::Shape`] if `u_h` is empty or `u_star` has a different length.
/// * [`Error::NonFinite`] if either vector holds NaN or infinity.
/// * [`Error::Value`] if `lambda`, `k` or `beta_max` is not finite and
///   positive, if `u_h` is the zero vector (no correction was made), or if a
///   squared norm overflows.
pub fn confidence(u_h: &[f64], u_star: &[f64], opts: &ConfidenceOptions) -> Result<Confidence> {
    if u_h.is_empty() {
        return Err(Error::Shape {
            arg: "u_h",
            expected: "at least 1 value".to_string(),
            got: "0".to_string(),
        });
    }
    check_len("u_star", u_star, u_h.len())?;
    // Pushes are Nm; beyond 1e6 their squares overflow beta-hat's formula.
    crate::limits::check_magnitude("u_h", u_h)?;
    crate::limits::check_magnitude("u_star", u_star)?;
    if !(opts.lambda.is_finite() && opts.lambda > 0.0) {
        return Err(Error::Value {
            arg: "lambda",
            problem: format!("must be finite and > 0, got {}", Num(opts.lambda)),
        });
    }
    let k = opts.k.unwrap_or(u_h.len() as f64);
    if !(k.is_finite() && k > 0.0) {
        return Err(Error::Value {
            arg: "k",
            problem: format!("must be finite and > 0, got {}", Num(k)),
        });
    }
    if !(opts.beta_max.is_finite() && opts.beta_max > 0.0) {
        return Err(Error::Value {
            arg: "beta_max",
            problem: format!("must be finite and > 0, got {}", Num(opts.beta_max)),
        });
    }

    let h2: f64 = u_h.iter().map(|v| v * v).sum();
    let s2: f64 = u_star.iter().map(|v| v * v).sum();
    if h2 == 0.0 {
        return Err(Error::Value {
            arg: "u_h",
            problem: "is the zero vector: there is no correction to explain".to_string(),
        });
    }
    if !h2.is_finite() || !s2.is_finite() {
        return Err(Error::Value {
            arg: if h2.is_finite() { "u_star" } else { "u_h" },
            problem: "squared norm overflows".to_string(),
        });
    }

    let gap = h2 - s2;
    let tol = f64::max(1e-12, 1e-9 * h2);
    let (raw, kind) = if gap.abs() <= tol {
        (opts.beta_max, ConfidenceKind::Capped)
    } else if gap < 0.0 {
        (k / (2.0 * opts.lambda * (-gap)), ConfidenceKind::Excess)
    } else {
        (k / (2.0 * opts.lambda * gap), ConfidenceKind::Finite)
    };
    // `raw` can be +inf only if 2 lambda |gap| underflows; `min` handles it.
    let beta = raw.min(opts.beta_max);
    Ok(Confidence { beta, kind, gap })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn opts(lambda: f64, k: Option<f64>) -> ConfidenceOptions {
        ConfidenceOptions {
            lambda,
            k,
            beta_max: 1e6,
        }
    }

    #[test]
    fn default_options() {
        let o = ConfidenceOptions::default();
        assert_eq!(o.lambda, 1.0);
        assert_eq!(o.k, None);
        assert_eq!(o.beta_max, 1e6);
    }

    #[test]
    fn hand_computed_finite() {
        // ||u_H||^2 = 25, ||u*||^2 = 9, gap = 16; k = 2 (dimension), lambda = 0.5
        // beta = 2 / (2 * 0.5 * 16) = 0.125
        let c = confidence(&[3.0, 4.0], &[0.0, 3.0], &opts(0.5, None)).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Finite);
        assert_eq!(c.gap, 16.0);
        assert!((c.beta - 0.125).abs() < 1e-15);

        // Explicit k = 3, lambda = 2: beta = 3 / (2 * 2 * 16) = 0.046875
        let c = confidence(&[3.0, 4.0], &[0.0, 3.0], &opts(2.0, Some(3.0))).unwrap();
        assert!((c.beta - 0.046875).abs() < 1e-15);

        // 3-d, u* = 0: gap = 1 + 4 + 4 = 9, k = 3, lambda = 1 -> 3/18
        let c = confidence(&[1.0, -2.0, 2.0], &[0.0; 3], &opts(1.0, None)).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Finite);
        assert!((c.beta - 1.0 / 6.0).abs() < 1e-15);
    }

    #[test]
    fn exact_explanation_is_capped() {
        let o = ConfidenceOptions {
            beta_max: 50.0,
            ..opts(1.0, None)
        };
        let c = confidence(&[3.0, 4.0], &[4.0, 3.0], &o).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Capped);
        assert_eq!(c.beta, 50.0);
        assert_eq!(c.gap, 0.0);

        // Within the relative tolerance 1e-9 * 25 = 2.5e-8.
        let c = confidence(&[3.0, 4.0], &[3.0, 4.0 - 1e-9], &o).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Capped);
        assert_eq!(c.beta, 50.0);
        assert!(c.gap > 0.0);

        // Tiny correction: the absolute tolerance 1e-12 dominates.
        let c = confidence(&[1e-7], &[0.0], &o).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Capped);
    }

    #[test]
    fn just_outside_tolerance_is_finite_and_clipped() {
        // gap = 25 - 24.9999 = 1e-4 > 2.5e-8: Finite, raw beta = 2/(2e-4) = 1e4
        let o = ConfidenceOptions {
            beta_max: 100.0,
            ..opts(1.0, None)
        };
        let c = confidence(&[3.0, 4.0], &[0.0, 24.9999f64.sqrt()], &o).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Finite);
        assert_eq!(c.beta, 100.0);
        let o = ConfidenceOptions { beta_max: 1e6, ..o };
        let c = confidence(&[3.0, 4.0], &[0.0, 24.9999f64.sqrt()], &o).unwrap();
        assert!((c.beta - 1e4).abs() < 1e-4);
    }

    #[test]
    fn excess_uses_absolute_gap() {
        // ||u_H||^2 = 1, ||u*||^2 = 9, gap = -8; k = 2, lambda = 0.25
        // beta = 2 / (2 * 0.25 * 8) = 0.5
        let c = confidence(&[1.0, 0.0], &[0.0, 3.0], &opts(0.25, None)).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Excess);
        assert_eq!(c.gap, -8.0);
        assert!((c.beta - 0.5).abs() < 1e-15);

        let o = ConfidenceOptions {
            beta_max: 0.1,
            ..opts(0.25, None)
        };
        let c = confidence(&[1.0, 0.0], &[0.0, 3.0], &o).unwrap();
        assert_eq!(c.kind, ConfidenceKind::Excess);
        assert_eq!(c.beta, 0.1);
    }

    #[test]
    fn errors() {
        let o = ConfidenceOptions::default();
        assert!(matches!(
            confidence(&[], &[], &o),
            Err(Error::Shape { arg: "u_h", .. })
        ));
        assert!(matches!(
            confidence(&[1.0, 2.0], &[1.0], &o),
            Err(Error::Shape { arg: "u_star", .. })
        ));
        assert!(matches!(
            confidence(&[f64::NAN, 2.0], &[1.0, 0.0], &o),
            Err(Error::NonFinite { arg: "u_h" })
        ));
        assert!(matches!(
            confidence(&[1.0, 2.0], &[f64::INFINITY, 0.0], &o),
            Err(Error::NonFinite { arg: "u_star" })
        ));
        assert!(matches!(
            confidence(&[0.0, 0.0], &[0.0, 0.0], &o),
            Err(Error::Value { arg: "u_h", .. })
        ));
        assert!(matches!(
            confidence(&[1e200, 0.0], &[0.0, 0.0], &o),
            Err(Error::Value { arg: "u_h", .. })
        ));
        assert!(matches!(
            confidence(&[1.0, 0.0], &[1e200, 0.0], &o),
            Err(Error::Value { arg: "u_star", .. })
        ));
        for lambda in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                confidence(&[1.0], &[0.0], &opts(lambda, None)),
                Err(Error::Value { arg: "lambda", .. })
            ));
        }
        for k in [0.0, -2.0, f64::NAN, f64::INFINITY] {
            assert!(matches!(
                confidence(&[1.0], &[0.0], &opts(1.0, Some(k))),
                Err(Error::Value { arg: "k", .. })
            ));
        }
        for beta_max in [0.0, -1.0, f64::NAN, f64::INFINITY] {
            let o = ConfidenceOptions {
                beta_max,
                ..ConfidenceOptions::default()
            };
            assert!(matches!(
                confidence(&[1.0], &[0.0], &o),
                Err(Error::Value { arg: "beta_max", .. })
            ));
        }
    }
}
