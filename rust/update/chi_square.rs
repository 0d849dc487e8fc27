//! ln Gamma and the chi-square density, the observation model of beta-hat
//! under each hypothesis of the confidence-weighted update.

use crate::error::{Error, Num, Result};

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
    /// A density with checked parameters: [`Error::Value`] naming `df`,
    /// `loc` or `scale` where scipy would answer NaN.
    pub fn new(df: f64, loc: f64, scale: f64) -> Result<Self> {
        let bad = |arg, v| Error::Value {
            arg,
            problem: format!(
                "must be finite{}, got {}",
                if arg == "loc" { "" } else { " and > 0" },
                Num(v)
            ),
        };
        for (arg, v) in [("df", df), ("scale", scale)] {
            if !(v.is_finite() && v > 0.0) {
                return Err(bad(arg, v));
            }
        }
        if !loc.is_finite() {
            return Err(bad("loc", loc));
        }
        Ok(Self { df, loc, scale })
    }

    /// Whether the parameters define a density (what [`ChiSquare::new`] checks).
    fn is_valid(&self) -> bool {
        self.df.is_finite()
            && self.df > 0.0
            && self.loc.is_finite()
            && self.scale.is_finite()
            && self.scale > 0.0
    }

    /// Density at `x` (see the type documentation).
    pub fn pdf(&self, x: f64) -> f64 {
        self.ln_pdf(x).exp()
    }

    /// Natural log of the density at `x`; `-inf` outside the support and at
    /// `x = +inf`.
    pub fn ln_pdf(&self, x: f64) -> f64 {
        if !self.is_valid() || x.is_nan() {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_support::rel_close;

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
}
