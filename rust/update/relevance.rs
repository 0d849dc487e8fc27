//! P(E = 1 | beta-hat): the posterior that a correction is relevant to the
//! current features, from one chi-square density per hypothesis and a prior.

use super::*;

/// Observation model of the confidence `beta_hat` under the two hypotheses
/// "the correction is relevant to the current features" (`E = 1`) and
/// "irrelevant" (`E = 0`), plus the prior `P(E = 1)`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RelevanceModel {
    /// Density of `beta_hat` given `E = 1`.
    pub relevant: ChiSquare,
    /// Density of `beta_hat` given `E = 0`.
    pub irrelevant: ChiSquare,
    /// Prior `P(E = 1)`; values outside `[0, 1]` are clamped, NaN counts as 0.5.
    pub prior_relevant: f64,
}

impl Default for RelevanceModel {
    /// The published table fits of the prior art: relevant
    /// `chi2(df 2.8, loc 0, scale 0.4213)`, irrelevant
    /// `chi2(df 1.837, loc 0, scale 0.1506)`, prior 0.5. (In those experiments
    /// irrelevant pushes gave `beta_hat` of about 0.003-0.27, relevant ones
    /// about 0.4-3.1.)
    fn default() -> Self {
        RelevanceModel {
            relevant: ChiSquare {
                df: 2.8,
                loc: 0.0,
                scale: 0.4213,
            },
            irrelevant: ChiSquare {
                df: 1.837,
                loc: 0.0,
                scale: 0.1506,
            },
            prior_relevant: 0.5,
        }
    }
}

/// `1 / (1 + exp(-t))` without overflow; `t = +-inf` gives 1 or 0.
pub(super) fn sigmoid(t: f64) -> f64 {
    if t >= 0.0 {
        1.0 / (1.0 + (-t).exp())
    } else {
        let e = t.exp();
        e / (1.0 + e)
    }
}

/// `-1`, `0` or `1` as `a` is smaller, equal or larger than `b`.
fn sign_cmp(a: f64, b: f64) -> f64 {
    if a > b {
        1.0
    } else if a < b {
        -1.0
    } else {
        0.0
    }
}

impl RelevanceModel {
    fn prior(&self) -> f64 {
        if self.prior_relevant.is_nan() {
            0.5
        } else {
            self.prior_relevant.clamp(0.0, 1.0)
        }
    }

    fn prior_log_odds(&self) -> f64 {
        let p = self.prior();
        p.ln() - (-p).ln_1p()
    }

    /// Posterior log-odds `ln P(E=1 | beta) - ln P(E=0 | beta)`, computed from
    /// log densities. May be `+-inf`, never NaN.
    ///
    /// Where both densities are zero or both infinite the ratio is decided by
    /// the limit: as `beta -> +inf` (or where `(beta - loc) / scale`
    /// overflows) the heavier tail wins (larger `scale`,
    /// then larger `df`, then larger `loc`); at a shared support edge the
    /// density that is larger just inside it (smaller `df`) wins, with equal
    /// `df` compared exactly. Any other doubly-zero point (e.g. below both
    /// supports), a NaN `beta`, invalid density parameters, or identical
    /// limits give the prior log-odds. A prior of
    /// exactly 0 or 1 is returned as is (`-inf` / `+inf`).
    pub fn log_odds_relevant(&self, beta: f64) -> f64 {
        let p = self.prior();
        if p == 0.0 {
            return f64::NEG_INFINITY;
        }
        if p == 1.0 {
            return f64::INFINITY;
        }
        let prior = self.prior_log_odds();
        if beta.is_nan() {
            return prior;
        }
        let (r, i) = (&self.relevant, &self.irrelevant);
        let lr = r.ln_pdf(beta);
        let li = i.ln_pdf(beta);
        if lr.is_nan() || li.is_nan() {
            return prior;
        }
        let d = lr - li;
        if !d.is_nan() {
            return prior + d;
        }
        // Both densities are 0 or both are +inf.
        if beta > r.loc && beta > i.loc {
            // Inside both supports both densities can only vanish in the tail
            // (beta = +inf, or (beta - loc) / scale overflowing).
            // ln f ~ -x/(2 s) + (df/2 - 1) ln x + loc/(2 s): the heavier tail wins.
            let winner = [
                sign_cmp(r.scale, i.scale),
                sign_cmp(r.df, i.df),
                sign_cmp(r.loc, i.loc),
            ]
            .into_iter()
            .find(|w| *w != 0.0)
            .unwrap_or(0.0);
            return if winner == 0.0 {
                prior
            } else {
                winner * f64::INFINITY
            };
        }
        if beta == r.loc && beta == i.loc {
            // Shared support edge, both df < 2 (both +inf) or both df > 2
            // (both 0): ln f_j = (df_j/2 - 1) ln eps - (df_j/2) ln s_j + C_j
            // as eps -> 0+, so the smaller df wins; equal df compare exactly.
            let winner = sign_cmp(i.df, r.df);
            if winner != 0.0 {
                return winner * f64::INFINITY;
            }
            return prior + 0.5 * r.df * (i.scale.ln() - r.scale.ln());
        }
        prior
    }

    /// Posterior `P(E = 1 | beta) = p1 f1(beta) / (p1 f1(beta) + p0 f0(beta))`,
    /// computed in log space (see [`RelevanceModel::log_odds_relevant`] for the
    /// limiting cases). Always in `[0, 1]` and never NaN; with the default
    /// model it tends to 0 as `beta -> 0` and to 1 as `beta -> inf`.
    pub fn p_relevant(&self, beta: f64) -> f64 {
        sigmoid(self.log_odds_relevant(beta))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::rel_close;

    #[test]
    fn p_relevant_direct_formula() {
        let m = RelevanceModel::default();
        for beta in [0.01, 0.1, 0.3, 1.0, 2.5] {
            let f1 = m.relevant.pdf(beta);
            let f0 = m.irrelevant.pdf(beta);
            let want = 0.5 * f1 / (0.5 * f1 + 0.5 * f0);
            assert!(rel_close(m.p_relevant(beta), want, 1e-12), "beta={beta}");
        }
        let skew = RelevanceModel {
            prior_relevant: 0.2,
            ..m
        };
        let (f1, f0) = (m.relevant.pdf(0.4), m.irrelevant.pdf(0.4));
        let want = 0.2 * f1 / (0.2 * f1 + 0.8 * f0);
        assert!(rel_close(skew.p_relevant(0.4), want, 1e-12));
    }

    #[test]
    fn p_relevant_monotone_and_bounded() {
        let m = RelevanceModel::default();
        let mut prev = -1.0;
        for i in 1..=400 {
            let beta = 0.01 * i as f64;
            let p = m.p_relevant(beta);
            assert!(p > 0.0 && p < 1.0 || (beta > 3.0 && p <= 1.0), "beta={beta}: {p}");
            assert!(p >= prev, "not monotone at beta={beta}");
            prev = p;
        }
        // Published ranges: irrelevant pushes have low beta, relevant high.
        assert!(m.p_relevant(0.05) < 0.5);
        assert!(m.p_relevant(1.0) > 0.5);
    }

    #[test]
    fn p_relevant_never_nan() {
        let m = RelevanceModel::default();
        assert_eq!(m.p_relevant(0.0), 0.0);
        let tiny = m.p_relevant(1e-300);
        assert!((0.0..1e-10).contains(&tiny));
        assert_eq!(m.p_relevant(1e300), 1.0);
        assert_eq!(m.p_relevant(f64::INFINITY), 1.0);
        assert_eq!(m.p_relevant(f64::MAX), 1.0);
        assert_eq!(m.p_relevant(-1.0), 0.5);
        assert_eq!(m.p_relevant(f64::NAN), 0.5);
        // Degenerate priors.
        let sure = RelevanceModel {
            prior_relevant: 1.0,
            ..m
        };
        assert_eq!(sure.p_relevant(0.0), 1.0);
        let never = RelevanceModel {
            prior_relevant: 0.0,
            ..m
        };
        assert_eq!(never.p_relevant(1e300), 0.0);
        // Both densities infinite at 0 (df < 2): the smaller df wins.
        let both_inf = RelevanceModel {
            relevant: ChiSquare {
                df: 1.5,
                loc: 0.0,
                scale: 1.0,
            },
            irrelevant: ChiSquare {
                df: 1.0,
                loc: 0.0,
                scale: 1.0,
            },
            prior_relevant: 0.5,
        };
        assert_eq!(both_inf.p_relevant(0.0), 0.0);
        // Both vanish at 0 with equal df: the ratio (s0/s1)^(df/2) decides.
        let same_df = RelevanceModel {
            relevant: ChiSquare {
                df: 4.0,
                loc: 0.0,
                scale: 1.0,
            },
            irrelevant: ChiSquare {
                df: 4.0,
                loc: 0.0,
                scale: 2.0,
            },
            prior_relevant: 0.5,
        };
        // near 0: f1/f0 -> (2/1)^2 = 4 -> p = 0.8; check against the limit numerically too
        assert!(rel_close(same_df.p_relevant(0.0), 0.8, 1e-12));
        assert!((same_df.p_relevant(1e-9) - 0.8).abs() < 1e-6);
        // Equal scales at +inf: the larger df has the heavier tail.
        let tail = RelevanceModel {
            relevant: ChiSquare {
                df: 3.0,
                loc: 0.0,
                scale: 1.0,
            },
            irrelevant: ChiSquare {
                df: 5.0,
                loc: 0.0,
                scale: 1.0,
            },
            prior_relevant: 0.5,
        };
        assert_eq!(tail.p_relevant(f64::INFINITY), 0.0);
        // Invalid parameters fall back to the prior.
        let bad = RelevanceModel {
            relevant: ChiSquare {
                df: -1.0,
                loc: 0.0,
                scale: 1.0,
            },
            prior_relevant: 0.3,
            ..m
        };
        assert!(rel_close(bad.p_relevant(1.0), 0.3, 1e-12));
        let nan_prior = RelevanceModel {
            prior_relevant: f64::NAN,
            ..m
        };
        assert!(!nan_prior.p_relevant(0.3).is_nan());
    }
}
