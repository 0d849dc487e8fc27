//! Feature-weight updates from a correction, plain and confidence weighted.
//!
//! The plain update of correctional IRL moves the weights against the feature
//! difference between the corrected and the planned trajectory,
//! `theta <- theta - alpha * (Phi_H - Phi_R)`. The confidence-weighted update
//! (Eq. (10)-(11) of the paper) scales that step by the posterior probability
//! that the correction is relevant to the current features, where the
//! evidence is the confidence `beta_hat` (see [`crate::confidence`]) modelled
//! by one chi-square density per hypothesis ([`RelevanceModel`]).
//!
//! Stage 5 of the pipeline: this file holds the updates; `relevance` is
//! P(E = 1 | beta-hat) and `chi_square` its densities.

mod chi_square;
mod relevance;

pub use chi_square::{ln_gamma, ChiSquare};
use relevance::sigmoid;
pub use relevance::RelevanceModel;

use crate::error::{check_finite, check_len, Error, Num, Result};
use crate::limits::check_magnitude;

/// Step sizes and box for the weight updates.
#[derive(Debug, Clone, PartialEq)]
pub struct UpdateOptions {
    /// Gain `alpha_i` per feature. Either one gain per weight, or a single
    /// gain used for every weight. Finite and `>= 0`.
    pub gains: Vec<f64>,
    /// Lower bound applied to every updated weight (may be `-inf`).
    pub theta_min: f64,
    /// Upper bound applied to every updated weight (may be `+inf`).
    pub theta_max: f64,
}

impl UpdateOptions {
    /// `m` copies of the gain `alpha`, weights kept in `[0, +inf)`.
    pub fn uniform(alpha: f64, m: usize) -> Self {
        UpdateOptions {
            gains: vec![alpha; m],
            theta_min: 0.0,
            theta_max: f64::INFINITY,
        }
    }
}

/// Result of [`confidence_weighted_update`].
#[derive(Debug, Clone, PartialEq)]
pub struct WeightedUpdate {
    /// Updated (and clipped) weights.
    pub theta: Vec<f64>,
    /// The factor `Gamma1 / (Gamma1 + Gamma0)` that scaled the step, in `[0, 1]`.
    pub gamma: f64,
}

fn validate(theta: &[f64], phi_h: &[f64], phi_r: &[f64], opts: &UpdateOptions) -> Result<()> {
    if theta.is_empty() {
        return Err(Error::Shape {
            arg: "theta",
            expected: "at least 1 value".to_string(),
            got: "0".to_string(),
        });
    }
    check_len("phi_h", phi_h, theta.len())?;
    check_len("phi_r", phi_r, theta.len())?;
    if opts.gains.len() != 1 && opts.gains.len() != theta.len() {
        return Err(Error::Shape {
            arg: "gains",
            expected: format!("1 or {} values", theta.len()),
            got: format!("{}", opts.gains.len()),
        });
    }
    check_magnitude("theta", theta)?;
    check_finite("phi_h", phi_h)?;
    check_finite("phi_r", phi_r)?;
    check_magnitude("gains", &opts.gains)?;
    if let Some(g) = opts.gains.iter().find(|g| **g < 0.0) {
        return Err(Error::Value {
            arg: "gains",
            problem: format!("must be >= 0, got {}", Num(*g)),
        });
    }
    let (lo, hi) = (opts.theta_min, opts.theta_max);
    if lo.is_nan() || lo == f64::INFINITY {
        return Err(Error::Value {
            arg: "theta_min",
            problem: format!("must be a number below +inf, got {}", Num(lo)),
        });
    }
    if hi.is_nan() || hi == f64::NEG_INFINITY {
        return Err(Error::Value {
            arg: "theta_max",
            problem: format!("must be a number above -inf, got {}", Num(hi)),
        });
    }
    if lo > hi {
        return Err(Error::Value {
            arg: "theta_min",
            problem: format!("must not exceed theta_max ({}), got {}", Num(hi), Num(lo)),
        });
    }
    // Clipped into a range beyond the weights' bound, every weight would be
    // one that the next call refuses.
    let max = crate::limits::MAX_MAGNITUDE;
    for (arg, v, beyond) in [("theta_min", lo, lo > max), ("theta_max", hi, hi < -max)] {
        if beyond {
            return Err(Error::Value {
                arg,
                problem: format!("{} puts every weight beyond the bound of +-{max:e}", Num(v)),
            });
        }
    }
    Ok(())
}

/// `clip(theta - scale * gains * (phi_h - phi_r))`, inputs already validated.
fn step(theta: &[f64], phi_h: &[f64], phi_r: &[f64], scale: f64, opts: &UpdateOptions) -> Result<Vec<f64>> {
    let gain = |i: usize| {
        if opts.gains.len() == 1 {
            opts.gains[0]
        } else {
            opts.gains[i]
        }
    };
    let out: Vec<f64> = theta
        .iter()
        .zip(phi_h.iter().zip(phi_r))
        .enumerate()
        .map(|(i, (t, (h, r)))| {
            let moved = if scale == 0.0 {
                *t
            } else {
                t - scale * gain(i) * (h - r)
            };
            moved.clamp(opts.theta_min, opts.theta_max)
        })
        .collect();
    if out.iter().any(|v| !v.is_finite()) {
        return Err(Error::Value {
            arg: "theta",
            problem: "update overflows".to_string(),
        });
    }
    Ok(out)
}

/// The plain correctional-IRL update
/// `theta_i <- clip(theta_i - alpha_i (Phi_H_i - Phi_R_i), theta_min, theta_max)`.
///
/// `phi_h` and `phi_r` are the feature totals of the corrected and the planned
/// trajectory; `opts.gains` holds one `alpha_i` per weight or a single gain
/// for all.
///
/// # Errors
///
/// [`Error::Shape`] for an empty `theta`, `phi_h`/`phi_r` of another length,
/// or a gains vector whose length is neither 1 nor `theta.len()`;
/// [`Error::NonFinite`] for NaN/inf in any vector; [`Error::Value`] for a
/// negative gain, `theta_min > theta_max`, a NaN bound, `theta_min = +inf`,
/// `theta_max = -inf`, or an update that overflows.
pub fn plain_update(theta: &[f64], phi_h: &[f64], phi_r: &[f64], opts: &UpdateOptions) -> Result<Vec<f64>> {
    validate(theta, phi_h, phi_r, opts)?;
    step(theta, phi_h, phi_r, 1.0, opts)
}

/// The confidence-weighted update of Eq. (10)-(11):
/// `theta <- clip(theta - alpha * gamma * (Phi_H - Phi_R))` with
/// `gamma = Gamma1 / (Gamma1 + Gamma0)` and
/// `Gamma_i = P(E=i | beta) P(Phi_H | theta, E=i)`.
///
/// `likelihood_ratio` is `P(Phi_H | theta, E=1) / P(Phi_H | theta, E=0)`;
/// `None` means 1, so that `gamma = P(E=1 | beta)` = `model.p_relevant(beta)`.
/// `gamma` is computed as `sigmoid(log_odds(beta) + ln ratio)`; when the two
/// conflict infinitely (`P(E=1 | beta)` exactly 0 or 1 against a ratio of
/// `inf` or 0), the likelihood ratio decides. With `gamma = 0` the weights are
/// only clipped.
///
/// # Errors
///
/// Those of [`plain_update`], plus [`Error::NonFinite`] for a non-finite
/// `beta`, and [`Error::Value`] for a negative `beta` or a negative / NaN
/// likelihood ratio (`+inf` is allowed).
pub fn confidence_weighted_update(
    theta: &[f64],
    phi_h: &[f64],
    phi_r: &[f64],
    beta: f64,
    model: &RelevanceModel,
    opts: &UpdateOptions,
    likelihood_ratio: Option<f64>,
) -> Result<WeightedUpdate> {
    validate(theta, phi_h, phi_r, opts)?;
    if !beta.is_finite() {
        return Err(Error::NonFinite { arg: "beta" });
    }
    if beta < 0.0 {
        return Err(Error::Value {
            arg: "beta",
            problem: format!("must be >= 0, got {}", Num(beta)),
        });
    }
    let ratio = likelihood_ratio.unwrap_or(1.0);
    if ratio.is_nan() || ratio < 0.0 {
        return Err(Error::Value {
            arg: "likelihood_ratio",
            problem: format!("must be >= 0, got {}", Num(ratio)),
        });
    }
    let t = model.log_odds_relevant(beta) + ratio.ln();
    let gamma = if t.is_nan() {
        if ratio == 0.0 {
            0.0
        } else {
            1.0
        }
    } else {
        sigmoid(t)
    };
    let theta = step(theta, phi_h, phi_r, gamma, opts)?;
    Ok(WeightedUpdate { theta, gamma })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::rel_close;

    #[test]
    fn plain_update_hand_computed() {
        let opts = UpdateOptions {
            gains: vec![0.5, 2.0, 1.0],
            theta_min: f64::NEG_INFINITY,
            theta_max: f64::INFINITY,
        };
        // theta - alpha (phi_h - phi_r):
        // 1 - 0.5 (3 - 1) = 0; 2 - 2 (0 - 1) = 4; -1 - 1 (0.5 - 0.5) = -1
        let t = plain_update(&[1.0, 2.0, -1.0], &[3.0, 0.0, 0.5], &[1.0, 1.0, 0.5], &opts).unwrap();
        assert_eq!(t, vec![0.0, 4.0, -1.0]);
    }

    #[test]
    fn plain_update_clips_and_broadcasts() {
        let opts = UpdateOptions {
            gains: vec![1.0],
            theta_min: 0.0,
            theta_max: 3.0,
        };
        // raw: 1 - 2 = -1 -> 0; 2 + 5 = 7 -> 3; 1 - 0.5 = 0.5
        let t = plain_update(&[1.0, 2.0, 1.0], &[2.0, 0.0, 0.5], &[0.0, 5.0, 0.0], &opts).unwrap();
        assert_eq!(t, vec![0.0, 3.0, 0.5]);

        let u = UpdateOptions::uniform(0.1, 2);
        assert_eq!(u.gains, vec![0.1, 0.1]);
        assert_eq!(u.theta_min, 0.0);
        assert_eq!(u.theta_max, f64::INFINITY);
        let t = plain_update(&[1.0, 0.05], &[2.0, 1.0], &[0.0, 0.0], &u).unwrap();
        assert!((t[0] - 0.8).abs() < 1e-15);
        assert_eq!(t[1], 0.0);
    }

    #[test]
    fn weighted_update_hand_computed() {
        let m = RelevanceModel::default();
        let opts = UpdateOptions {
            gains: vec![1.0, 0.5],
            theta_min: f64::NEG_INFINITY,
            theta_max: f64::INFINITY,
        };
        let theta = [1.0, 1.0];
        let (h, r) = ([2.0, 0.0], [0.0, 2.0]);
        let beta = 0.6;
        let p = m.p_relevant(beta);

        // No likelihood ratio: gamma = P(E=1 | beta).
        let w = confidence_weighted_update(&theta, &h, &r, beta, &m, &opts, None).unwrap();
        assert!(rel_close(w.gamma, p, 1e-14));
        assert!(rel_close(w.theta[0], 1.0 - 2.0 * p, 1e-13));
        assert!(rel_close(w.theta[1], 1.0 + p, 1e-13));

        // Ratio 3: gamma = 3p / (3p + 1 - p).
        let w = confidence_weighted_update(&theta, &h, &r, beta, &m, &opts, Some(3.0)).unwrap();
        let g = 3.0 * p / (3.0 * p + 1.0 - p);
        assert!(rel_close(w.gamma, g, 1e-12));
        assert!(rel_close(w.theta[0], 1.0 - 2.0 * g, 1e-12));
        assert!(rel_close(w.theta[1], 1.0 + g, 1e-12));

        // Fixed prior-only model: equal densities, prior 0.25, ratio 1 -> gamma 0.25.
        let flat = RelevanceModel {
            relevant: m.relevant,
            irrelevant: m.relevant,
            prior_relevant: 0.25,
        };
        let w = confidence_weighted_update(&[1.0, 1.0], &[2.0, 0.0], &[0.0, 2.0], 0.6, &flat, &opts, None)
            .unwrap();
        assert!(rel_close(w.gamma, 0.25, 1e-14));
        assert!(rel_close(w.theta[0], 0.5, 1e-14));
        assert!(rel_close(w.theta[1], 1.25, 1e-14));
    }

    #[test]
    fn weighted_update_limits() {
        let m = RelevanceModel::default();
        let opts = UpdateOptions {
            gains: vec![1.0],
            theta_min: 0.0,
            theta_max: 10.0,
        };
        // beta = 0 -> P(E=1) = 0: only clipping.
        let w =
            confidence_weighted_update(&[1.0, 20.0], &[5.0, 0.0], &[0.0, 0.0], 0.0, &m, &opts, None).unwrap();
        assert_eq!(w.gamma, 0.0);
        assert_eq!(w.theta, vec![1.0, 10.0]);
        // Huge beta: full step.
        let w = confidence_weighted_update(&[1.0, 2.0], &[0.5, 0.0], &[0.0, 1.0], 1e300, &m, &opts, None)
            .unwrap();
        assert_eq!(w.gamma, 1.0);
        assert_eq!(w.theta, vec![0.5, 3.0]);
        // Conflict: P(E=1)=0 at beta 0 vs infinite ratio -> ratio decides.
        let w =
            confidence_weighted_update(&[1.0], &[1.0], &[0.0], 0.0, &m, &opts, Some(f64::INFINITY)).unwrap();
        assert_eq!(w.gamma, 1.0);
        let w = confidence_weighted_update(&[1.0], &[1.0], &[0.0], 1e300, &m, &opts, Some(0.0)).unwrap();
        assert_eq!(w.gamma, 0.0);
    }

    #[test]
    fn update_errors() {
        let m = RelevanceModel::default();
        let o = UpdateOptions::uniform(1.0, 2);
        let t = [1.0, 1.0];
        let err = |r: Result<Vec<f64>>| r.unwrap_err();
        assert!(matches!(
            err(plain_update(&[], &[], &[], &o)),
            Error::Shape { arg: "theta", .. }
        ));
        assert!(matches!(
            err(plain_update(&t, &[1.0], &t, &o)),
            Error::Shape { arg: "phi_h", .. }
        ));
        assert!(matches!(
            err(plain_update(&t, &t, &[1.0, 2.0, 3.0], &o)),
            Error::Shape { arg: "phi_r", .. }
        ));
        let o3 = UpdateOptions::uniform(1.0, 3);
        assert!(matches!(
            err(plain_update(&t, &t, &t, &o3)),
            Error::Shape { arg: "gains", .. }
        ));
        let o0 = UpdateOptions::uniform(1.0, 0);
        assert!(matches!(
            err(plain_update(&t, &t, &t, &o0)),
            Error::Shape { arg: "gains", .. }
        ));
        assert!(matches!(
            err(plain_update(&[f64::NAN, 1.0], &t, &t, &o)),
            Error::NonFinite { arg: "theta" }
        ));
        assert!(matches!(
            err(plain_update(&t, &[f64::INFINITY, 1.0], &t, &o)),
            Error::NonFinite { arg: "phi_h" }
        ));
        assert!(matches!(
            err(plain_update(&t, &t, &[1.0, f64::NAN], &o)),
            Error::NonFinite { arg: "phi_r" }
        ));
        let bad_gain = UpdateOptions {
            gains: vec![f64::NAN],
            ..o.clone()
        };
        assert!(matches!(
            err(plain_update(&t, &t, &t, &bad_gain)),
            Error::NonFinite { arg: "gains" }
        ));
        let neg_gain = UpdateOptions {
            gains: vec![1.0, -0.1],
            ..o.clone()
        };
        assert!(matches!(
            err(plain_update(&t, &t, &t, &neg_gain)),
            Error::Value { arg: "gains", .. }
        ));
        for (lo, hi, arg) in [
            (1.0, 0.0, "theta_min"),
            (f64::NAN, 1.0, "theta_min"),
            (f64::INFINITY, f64::INFINITY, "theta_min"),
            (0.0, f64::NAN, "theta_max"),
            (f64::NEG_INFINITY, f64::NEG_INFINITY, "theta_max"),
        ] {
            let b = UpdateOptions {
                gains: vec![1.0],
                theta_min: lo,
                theta_max: hi,
            };
            match plain_update(&t, &t, &t, &b) {
                Err(Error::Value { arg: a, .. }) => assert_eq!(a, arg),
                other => panic!("{lo} {hi}: {other:?}"),
            }
        }
        let overflow = UpdateOptions {
            gains: vec![1.0],
            theta_min: f64::NEG_INFINITY,
            theta_max: f64::INFINITY,
        };
        assert!(matches!(
            err(plain_update(&[1e308], &[-1e308], &[1e308], &overflow)),
            Error::Value { arg: "theta", .. }
        ));

        let wu = |beta: f64, ratio: Option<f64>| {
            confidence_weighted_update(&t, &t, &t, beta, &m, &o, ratio).map(|w| w.theta)
        };
        assert!(matches!(
            err(wu(f64::NAN, None)),
            Error::NonFinite { arg: "beta" }
        ));
        assert!(matches!(
            err(wu(f64::INFINITY, None)),
            Error::NonFinite { arg: "beta" }
        ));
        assert!(matches!(err(wu(-0.1, None)), Error::Value { arg: "beta", .. }));
        assert!(matches!(
            err(wu(1.0, Some(-1.0))),
            Error::Value {
                arg: "likelihood_ratio",
                ..
            }
        ));
        assert!(matches!(
            err(wu(1.0, Some(f64::NAN))),
            Error::Value {
                arg: "likelihood_ratio",
                ..
            }
        ));
        assert!(matches!(
            err(confidence_weighted_update(&t, &[1.0], &t, 1.0, &m, &o, None).map(|w| w.theta)),
            Error::Shape { arg: "phi_h", .. }
        ));
    }
}
