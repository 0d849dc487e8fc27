//! Feature-weight updates from a correction, plain and confidence weighted.
//!
//! The plain update of correctional IRL moves the weights against the feature
//! difference between the corrected and the planned trajectory,
//! `theta <- theta - alpha * (Phi_H - Phi_R)`. The confidence-weighted update
//! (Eq. (10)-(11) of the paper) scales that step by the posterior probability
//! that the correction is relevant to the current features, where the
//! evidence is the confidence `beta_hat` (see [`crate::confidence`]) modelled
//! by one chi-square density per hypothesis ([`RelevanceModel`]).

use crate::error::{check_finite, check_len, Error, Num, Result};
use crate::limits::check_magnitude;

/// `ln(2 pi) / 2`.
const HALF_LN_2PI: f64 = 0.918_938_533_204_672_8;

/// Euler-Mascheroni constant.
const EULER_GAMMA: f64 = 0.577_215_664_901_532_9;

/// Riemann zeta(k) for k = 2..=25, from `scipy.special.zeta(k)`.
const ZETA_2_TO_25: [f64; 24] = [
    1.644_934_066_848_226_4,
    1.202_056_903_159_594_2,
    1.082_323_233_711_138_1,
    1.036_927_755_143_37,
    1.017_343_061_984_449_2,
    1.008_349_277_381_923,
    1.004_077_356_197_944_4,
    1.002_008_392_826_082_1,
    1.000_994_575_127_818,
    1.000_494_188_604_119_4,
    1.000_246_086_553_308,
    1.000_122_713_347_578_5,
    1.000_061_248_135_058_8,
    1.000_030_588_236_307,
    1.000_015_282_259_408_6,
    1.000_007_637_197_637_9,
    1.000_003_817_293_265,
    1.000_001_908_212_716_5,
    1.000_000_953_962_033_8,
    1.000_000_476_932_986_9,
    1.000_000_238_450_502_7,
    1.000_000_119_219_926,
    1.000_000_059_608_189,
    1.000_000_029_803_503_4,
];

/// Lanczos coefficients for g = 7, n = 9.
const LANCZOS_G: f64 = 7.0;
const LANCZOS: [f64; 9] = [
    0.999_999_999_999_809_9,
    676.520_368_121_885_1,
    -1_259.139_216_722_402_8,
    771.323_428_777_653_1,
    -176.615_029_162_140_6,
    12.507_343_278_686_905,
    -0.138_571_095_265_720_12,
    9.984_369_578_019_572e-6,
    1.505_632_735_149_311_6e-7,
];

/// `ln Gamma(1 + z)` for `|z| <= 0.2` from its Taylor series
/// `-gamma z + sum_{k>=2} (-1)^k zeta(k) z^k / k`; accurate to a few ulp even
/// where the result is near zero (x near 1 and 2), which Lanczos is not.
fn ln_gamma_1p_series(z: f64) -> f64 {
    let mut acc = 0.0;
    for (i, zeta) in ZETA_2_TO_25.iter().enumerate().rev() {
        let k = (i + 2) as f64;
        let sign = if i % 2 == 0 { 1.0 } else { -1.0 };
        acc = acc * z + sign * zeta / k;
    }
    z * (-EULER_GAMMA + z * acc)
}

/// Natural log of the gamma function, `ln |Gamma(x)|`.
///
/// For `x > 0` the relative error is below about `1e-13` (tested to `1e-12`
/// against `scipy.special.gammaln`), including near the roots `x = 1` and
/// `x = 2`, which use a Taylor series; elsewhere a Lanczos approximation
/// (g = 7, n = 9) is used, with `ln Gamma(x) = ln Gamma(x + 1) - ln x` below
/// `0.5`. Negative non-integers use the reflection formula (less accurate for
/// large `|x|`); `0` and negative integers (poles) and `+inf` give `+inf`; NaN
/// gives NaN.
pub fn ln_gamma(x: f64) -> f64 {
    if x.is_nan() {
        return f64::NAN;
    }
    if x == f64::INFINITY {
        return f64::INFINITY;
    }
    if x <= 0.0 {
        if x == x.floor() {
            return f64::INFINITY;
        }
        // Gamma(x) Gamma(1 - x) = pi / sin(pi x)
        let s = (std::f64::consts::PI * x).sin().abs();
        return (std::f64::consts::PI / s).ln() - ln_gamma(1.0 - x);
    }
    if x < 0.5 {
        return ln_gamma(x + 1.0) - x.ln();
    }
    let z1 = x - 1.0;
    if z1.abs() <= 0.2 {
        return ln_gamma_1p_series(z1);
    }
    let z2 = x - 2.0;
    if z2.abs() <= 0.2 {
        // Gamma(2 + z) = (1 + z) Gamma(1 + z)
        return z2.ln_1p() + ln_gamma_1p_series(z2);
    }
    let xm1 = x - 1.0;
    let mut a = LANCZOS[0];
    for (i, c) in LANCZOS.iter().enumerate().skip(1) {
        a += c / (xm1 + i as f64);
    }
    let t = xm1 + LANCZOS_G + 0.5;
    HALF_LN_2PI + (xm1 + 0.5) * t.ln() - t + a.ln()
}

/// Chi-square density with `df` degrees of freedom, shifted by `loc` and
/// stretched by `scale`, exactly as `scipy.stats.chi2.pdf(x, df, loc, scale)`:
/// with `y = (x - loc) / scale`,
/// `pdf(x) = y^(df/2 - 1) exp(-y/2) / (2^(df/2) Gamma(df/2) scale)` for
/// `y >= 0` and `0` below the support.
///
/// As in scipy, invalid parameters (`df <= 0`, `scale <= 0`, or any of them
/// non-finite) and NaN `x` give NaN; at `y = 0` the density is `+inf` for
/// `df < 2`, `1 / (2 scale)` for `df = 2` and `0` for `df > 2`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ChiSquare {
    pub df: f64,
    pub loc: f64,
    pub scale: f64,
}

impl ChiSquare {
    /// Density at `x` (see the type documentation).
    pub fn pdf(&self, x: f64) -> f64 {
        self.ln_pdf(x).exp()
    }

    /// Natural log of the density at `x`; `-inf` outside the support and at
    /// `x = +inf`.
    pub fn ln_pdf(&self, x: f64) -> f64 {
        let valid = self.df.is_finite()
            && self.df > 0.0
            && self.loc.is_finite()
            && self.scale.is_finite()
            && self.scale > 0.0;
        if !valid || x.is_nan() {
            return f64::NAN;
        }
        let y = (x - self.loc) / self.scale;
        if y < 0.0 || y == f64::INFINITY {
            return f64::NEG_INFINITY;
        }
        let h = 0.5 * self.df;
        // xlogy: 0 * ln(0) counts as 0 when df = 2.
        let power = if h == 1.0 { 0.0 } else { (h - 1.0) * y.ln() };
        power - 0.5 * y - ln_gamma(h) - h * std::f64::consts::LN_2 - self.scale.ln()
    }
}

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
fn sigmoid(t: f64) -> f64 {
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

    fn rel_close(a: f64, b: f64, tol: f64) -> bool {
        if b == 0.0 {
            a.abs() <= tol
        } else {
            ((a - b) / b).abs() <= tol
        }
    }

    // (x, scipy.special.gammaln(x)), printed by
    // python3 -c "import scipy.special as s; print(repr(float(s.gammaln(x))))"
    const GAMMALN: [(f64, f64); 28] = [
        (0.5, 0.5723649429247),
        (1.0, 0.0),
        (5.0, 3.1780538303479458),
        (2.8, 0.5167027919877467),
        (1.837, -0.06003909805883145),
        (0.001, 6.907178885383853),
        (0.1, 2.252712651734206),
        (0.3, 1.0957979948180756),
        (0.7, 0.2608672465316665),
        (0.9, 0.06637623973474327),
        // Near the roots scipy (cephes) loses relative accuracy; these two are
        // mpmath.loggamma at 40 digits (scipy gives -5.772155830717687e-08
        // and -1.2683501030563704e-06, off by 1e-10 and 2e-11 relative).
        (1.0000001, -5.772155829918507e-8),
        (0.95, 0.03096879523797269),
        (1.2, -0.08537409000331585),
        (1.25, -0.09827183642181311),
        (1.5, -0.12078223763524526),
        (1.8, -0.07108387291437213),
        (1.999997, -1.268350103079816e-6),
        (2.0, 0.0),
        (2.19, 0.0915332326463171),
        (2.25, 0.1248717148923966),
        (3.7, 1.428072326665388),
        (10.5, 13.940625219403763),
        (33.3, 82.60372358165493),
        (100.0, 359.1342053695754),
        (171.3, 708.1149470389971),
        (100000.0, 1051287.7089736569),
        (0.9185, 0.05273575383892393),
        (1.4, -0.11961291417237133),
    ];

    #[test]
    fn ln_gamma_matches_scipy() {
        for (x, want) in GAMMALN {
            let got = ln_gamma(x);
            assert!(rel_close(got, want, 1e-12), "x={x}: got {got}, want {want}");
        }
    }

    #[test]
    fn gamma_known_values() {
        let sqrt_pi = std::f64::consts::PI.sqrt();
        assert!(rel_close(ln_gamma(0.5).exp(), sqrt_pi, 1e-14));
        assert_eq!(ln_gamma(1.0), 0.0);
        assert_eq!(ln_gamma(2.0), 0.0);
        assert!(rel_close(ln_gamma(5.0).exp(), 24.0, 1e-14));
        assert!(rel_close(ln_gamma(11.0), 3_628_800f64.ln(), 1e-14));
        // Gamma(1.5) = sqrt(pi) / 2
        assert!(rel_close(ln_gamma(1.5).exp(), sqrt_pi / 2.0, 1e-14));
        // Gamma(-0.5) = -2 sqrt(pi), so ln|Gamma(-0.5)| = ln(2 sqrt(pi))
        assert!(rel_close(ln_gamma(-0.5), (2.0 * sqrt_pi).ln(), 1e-13));
        assert_eq!(ln_gamma(0.0), f64::INFINITY);
        assert_eq!(ln_gamma(-3.0), f64::INFINITY);
        assert_eq!(ln_gamma(f64::INFINITY), f64::INFINITY);
        assert!(ln_gamma(f64::NAN).is_nan());
        // ln Gamma(x) ~ -ln x for tiny x
        assert!(rel_close(ln_gamma(1e-300), -(1e-300f64.ln()), 1e-14));
    }

    #[test]
    fn ln_gamma_recurrence_across_branches() {
        // ln Gamma(x + 1) - ln Gamma(x) = ln x on a grid crossing every branch.
        let mut x = 0.05;
        while x < 12.0 {
            let lhs = ln_gamma(x + 1.0) - ln_gamma(x);
            let scale = ln_gamma(x + 1.0).abs().max(ln_gamma(x).abs()).max(1.0);
            assert!(
                (lhs - x.ln()).abs() <= 1e-13 * scale,
                "x={x}: {lhs} vs {}",
                x.ln()
            );
            x += 0.0137;
        }
    }

    #[test]
    fn chi2_matches_scipy() {
        // (x, df, loc, scale, scipy.stats.chi2.pdf, scipy.stats.chi2.logpdf)
        let cases = [
            (0.3, 2.8, 0.0, 0.4213, 0.6198678726018316, -0.47824893236061006),
            (1.0, 2.8, 0.0, 0.4213, 0.4371749861784969, -0.8274217379979072),
            (0.05, 1.837, 0.0, 0.1506, 3.088223849475995, 1.1275961196505317),
            (0.5, 1.837, 0.0, 0.1506, 0.574595783960364, -0.5540884698109529),
            (1.5, 3.0, 0.5, 2.0, 0.1098478223669306, -2.2086593040445908),
            (0.2, 1.0, 0.0, 1.0, 0.807171129357681, -0.21421957698762245),
            (0.0, 2.0, 0.0, 1.0, 0.5, -std::f64::consts::LN_2),
        ];
        for (x, df, loc, scale, pdf, lpdf) in cases {
            let c = ChiSquare { df, loc, scale };
            assert!(rel_close(c.pdf(x), pdf, 1e-12), "pdf({x}; {c:?})");
            assert!(rel_close(c.ln_pdf(x), lpdf, 1e-12), "ln_pdf({x}; {c:?})");
        }
        // More scipy.stats.chi2.pdf literals.
        let more = [
            (0.7, 0.5, 0.1, 0.3, 0.16911151984718065),
            (2.5, 7.3, -1.0, 0.8, 0.14180596776607332),
            (0.5, 2.0, 0.5, 1.0, 0.5),
        ];
        for (x, df, loc, scale, pdf) in more {
            let c = ChiSquare { df, loc, scale };
            assert!(rel_close(c.pdf(x), pdf, 1e-12), "pdf({x}; {c:?})");
        }
        // scipy: chi2.logpdf(1e-300, 1.837, 0, 0.1506) and chi2.logpdf(1e300, 2.8, 0, 0.4213)
        let c = ChiSquare {
            df: 1.837,
            loc: 0.0,
            scale: 0.1506,
        };
        assert!(rel_close(c.ln_pdf(1e-300), 57.34765211910281, 1e-12));
        let c = ChiSquare {
            df: 2.8,
            loc: 0.0,
            scale: 0.4213,
        };
        assert!(rel_close(c.ln_pdf(1e300), -1.1868027533823879e300, 1e-12));
    }

    #[test]
    fn chi2_edges() {
        let c = ChiSquare {
            df: 2.8,
            loc: 0.5,
            scale: 0.4213,
        };
        // Below the support (scipy: chi2.pdf(0.4, 2.8, 0.5, 0.4213) = 0.0)
        assert_eq!(c.pdf(0.4), 0.0);
        assert_eq!(c.ln_pdf(0.4), f64::NEG_INFINITY);
        assert_eq!(c.pdf(0.5), 0.0);
        assert_eq!(c.pdf(f64::INFINITY), 0.0);
        // scipy: chi2.pdf(0, 1) = inf
        let c1 = ChiSquare {
            df: 1.0,
            loc: 0.0,
            scale: 1.0,
        };
        assert_eq!(c1.pdf(0.0), f64::INFINITY);
        assert!(c1.pdf(f64::NAN).is_nan());
        for bad in [
            ChiSquare { df: 0.0, ..c1 },
            ChiSquare { scale: -1.0, ..c1 },
            ChiSquare { loc: f64::NAN, ..c1 },
        ] {
            assert!(bad.pdf(1.0).is_nan());
        }
    }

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
