//! Bindings of stages 4-5: beta-hat (`confidence_detail`), the relevance
//! model and the weight updates.

use crate::confidence::{self, ConfidenceKind, ConfidenceOptions};
use crate::error::{Error, Num};
use crate::python::convert::{raise, vector, OrRaise};
use crate::update::{self, ChiSquare, RelevanceModel, UpdateOptions};
use numpy::PyArray1;
use pyo3::prelude::*;

/// beta-hat = k / (2 lam (||u_h||^2 - ||u_star||^2)); k defaults to len(u_h).
/// Returns (beta, kind): kind "finite", "capped" (u_star explains u_h exactly,
/// beta = beta_max) or "excess" (||u_star|| > ||u_h||; the magnitude of the gap is used).
#[pyfunction]
#[pyo3(signature = (u_h, u_star, lam=1.0, k=None, beta_max=1e6))]
pub(super) fn confidence_detail(
    py: Python<'_>,
    u_h: &Bound<'_, PyAny>,
    u_star: &Bound<'_, PyAny>,
    lam: f64,
    k: Option<f64>,
    beta_max: f64,
) -> PyResult<(f64, &'static str)> {
    let uh = vector(u_h, "u_h", None)?;
    let us = vector(u_star, "u_star", None)?;
    let opts = ConfidenceOptions {
        lambda: lam,
        k,
        beta_max,
    };
    let c = confidence::confidence(&uh, &us, &opts).or_raise(py)?;
    let kind = match c.kind {
        ConfidenceKind::Finite => "finite",
        ConfidenceKind::Capped => "capped",
        ConfidenceKind::Excess => "excess",
    };
    Ok((c.beta, kind))
}

/// P(beta | E) as two chi-square densities (df, loc, scale) and a prior P(E=1).
#[pyclass(module = "corrigible", name = "RelevanceModel", frozen)]
#[derive(Clone)]
pub struct PyRelevanceModel {
    pub inner: RelevanceModel,
}

#[pymethods]
impl PyRelevanceModel {
    #[new]
    #[pyo3(signature = (relevant=None, irrelevant=None, prior_relevant=None))]
    fn new(
        py: Python<'_>,
        relevant: Option<(f64, f64, f64)>,
        irrelevant: Option<(f64, f64, f64)>,
        prior_relevant: Option<f64>,
    ) -> PyResult<Self> {
        let mut m = RelevanceModel::default();
        let chi = |arg: &'static str, (df, loc, scale): (f64, f64, f64)| {
            ChiSquare::new(df, loc, scale).map_err(|e| {
                raise(
                    py,
                    Error::Value {
                        arg,
                        problem: format!("(df, loc, scale) = ({df}, {loc}, {scale}): {e}"),
                    },
                )
            })
        };
        if let Some(r) = relevant {
            m.relevant = chi("relevant", r)?;
        }
        if let Some(r) = irrelevant {
            m.irrelevant = chi("irrelevant", r)?;
        }
        if let Some(p) = prior_relevant {
            if !(p > 0.0 && p < 1.0) {
                return Err(raise(
                    py,
                    Error::Value {
                        arg: "prior_relevant",
                        problem: format!("must be in (0, 1), got {}", Num(p)),
                    },
                ));
            }
            m.prior_relevant = p;
        }
        Ok(Self { inner: m })
    }

    #[getter]
    fn relevant(&self) -> (f64, f64, f64) {
        let c = &self.inner.relevant;
        (c.df, c.loc, c.scale)
    }
    #[getter]
    fn irrelevant(&self) -> (f64, f64, f64) {
        let c = &self.inner.irrelevant;
        (c.df, c.loc, c.scale)
    }
    #[getter]
    fn prior_relevant(&self) -> f64 {
        self.inner.prior_relevant
    }

    /// P(E = 1 | beta): the probability that a correction with this beta is relevant.
    fn p_relevant(&self, py: Python<'_>, beta: f64) -> PyResult<f64> {
        // beta is a rationality: NaN or a negative value is a bug upstream,
        // and the formula would answer it with an indifferent 0.5.
        if beta.is_nan() || beta < 0.0 {
            return Err(raise(
                py,
                Error::Value {
                    arg: "beta",
                    problem: format!("must be a number >= 0, got {}", Num(beta)),
                },
            ));
        }
        Ok(self.inner.p_relevant(beta))
    }

    fn __repr__(&self) -> String {
        format!(
            "RelevanceModel(relevant={:?}, irrelevant={:?}, prior_relevant={})",
            self.relevant(),
            self.irrelevant(),
            self.inner.prior_relevant
        )
    }
}

fn gains(py: Python<'_>, alpha: &Bound<'_, PyAny>) -> PyResult<Vec<f64>> {
    if let Ok(a) = alpha.extract::<f64>() {
        return Ok(vec![a]);
    }
    let _ = py;
    vector(alpha, "alpha", None)
}

/// One weight update. With `beta=None`, the plain rule
/// theta - alpha (phi_h - phi_r); with a beta, the confidence-weighted rule of
/// eq. (10)-(11): the step is scaled by gamma = Gamma_1 / (Gamma_1 + Gamma_0).
/// Returns (theta_new, gamma); gamma is 1 for the plain rule.
#[pyfunction]
#[pyo3(signature = (theta, phi_h, phi_r, *, alpha=None, beta=None, model=None,
                    theta_min=0.0, theta_max=f64::INFINITY, likelihood_ratio=None))]
#[allow(clippy::too_many_arguments)]
pub(super) fn update_weights<'py>(
    py: Python<'py>,
    theta: &Bound<'py, PyAny>,
    phi_h: &Bound<'py, PyAny>,
    phi_r: &Bound<'py, PyAny>,
    alpha: Option<&Bound<'py, PyAny>>,
    beta: Option<f64>,
    model: Option<&PyRelevanceModel>,
    theta_min: f64,
    theta_max: f64,
    likelihood_ratio: Option<f64>,
) -> PyResult<(Bound<'py, PyArray1<f64>>, f64)> {
    let theta = vector(theta, "theta", None)?;
    let phi_h = vector(phi_h, "phi_h", Some(theta.len()))?;
    let phi_r = vector(phi_r, "phi_r", Some(theta.len()))?;
    let gains = match alpha {
        Some(a) => gains(py, a)?,
        None => vec![1.0],
    };
    let opts = UpdateOptions {
        gains,
        theta_min,
        theta_max,
    };
    match beta {
        None => {
            let t = update::plain_update(&theta, &phi_h, &phi_r, &opts).or_raise(py)?;
            Ok((PyArray1::from_vec(py, t), 1.0))
        }
        Some(b) => {
            let m = model.map(|m| m.inner).unwrap_or_default();
            let r =
                update::confidence_weighted_update(&theta, &phi_h, &phi_r, b, &m, &opts, likelihood_ratio)
                    .or_raise(py)?;
            Ok((PyArray1::from_vec(py, r.theta), r.gamma))
        }
    }
}

/// Chi-square density exactly as scipy.stats.chi2.pdf(x, df, loc, scale), for
/// valid parameters; where scipy returns NaN (df or scale not positive and
/// finite, a non-finite loc, a NaN x) this raises, naming the argument.
#[pyfunction]
#[pyo3(signature = (x, df, loc=0.0, scale=1.0))]
pub(super) fn chi2_pdf(py: Python<'_>, x: f64, df: f64, loc: f64, scale: f64) -> PyResult<f64> {
    let density = ChiSquare::new(df, loc, scale).or_raise(py)?;
    if x.is_nan() {
        return Err(raise(
            py,
            Error::Value {
                arg: "x",
                problem: "is NaN".into(),
            },
        ));
    }
    Ok(density.pdf(x))
}
