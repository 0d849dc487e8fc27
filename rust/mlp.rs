//! A small multilayer perceptron used as a learned feature: evaluation and
//! the gradient of the (normalised) output with respect to the input.
//!
//! Hidden layers apply LeakyReLU with slope `leaky_slope`; the output layer
//! has a single unit. With a linear head the raw output is mapped to `[0, 1]`
//! by `clamp((raw - out_lo) / (out_hi - out_lo), 0, 1)`. With FERL's softplus
//! head the value is `(softplus(raw) - out_lo) / (out_hi - out_lo)`, not
//! clamped: smooth everywhere, it fades towards `-out_lo / span` (0 when
//! `out_lo` is 0) away from where it was trained, with the gradient's
//! direction still that of the network, where a clamp would give none.

use nalgebra::{DMatrix, DVector};

use crate::error::{check_finite, Error, Num, Result};
use crate::limits::check_magnitude;
use crate::rng::SplitMix64;

#[derive(Debug, Clone, PartialEq)]
struct Layer {
    /// `out x in`.
    w: DMatrix<f64>,
    /// `out`.
    b: DVector<f64>,
}

/// A fully connected network `R^n -> R` with LeakyReLU hidden layers.
///
/// `out_lo` / `out_hi` are public for inspection; change them through
/// [`Mlp::set_normalization`], which checks `out_lo < out_hi`. With
/// `out_hi <= out_lo` set directly the normalised output is meaningless.
#[derive(Debug, Clone, PartialEq)]
pub struct Mlp {
    layers: Vec<Layer>,
    /// Slope of LeakyReLU for negative pre-activations.
    pub leaky_slope: f64,
    /// Raw output mapped to 0.
    pub out_lo: f64,
    /// Raw output mapped to 1.
    pub out_hi: f64,
    /// Whether the output unit is softplus (FERL's head) rather than linear
    /// and clamped; the normalisation then applies to softplus(raw).
    pub softplus: bool,
}

/// Preallocated buffers for [`Mlp::value_and_grad`], from [`Mlp::new_workspace`].
#[derive(Debug, Clone, PartialEq)]
pub struct MlpWorkspace {
    /// Input of each layer (`inputs[0]` is `x`).
    inputs: Vec<DVector<f64>>,
    /// Pre-activation of each layer.
    pre: Vec<DVector<f64>>,
    /// Derivative of the raw output with respect to each layer's input.
    delta: Vec<DVector<f64>>,
}

fn shape_err(expected: String, got: String) -> Error {
    Error::Shape {
        arg: "weights",
        expected,
        got,
    }
}

impl Mlp {
    /// A network from `(W, b)` per layer, first layer first, `W` being
    /// `out x in`. Consecutive layers must chain (`W[i+1].ncols() ==
    /// W[i].nrows()`), `b` must have `W.nrows()` entries, and the final layer
    /// must have one output. Normalisation starts as `lo = 0`, `hi = 1`.
    ///
    /// # Errors
    ///
    /// [`Error::Shape`] (arg `weights`, the message names the layer) for no
    /// layers, an empty matrix, mismatched shapes, or a final layer with more
    /// than one output; [`Error::NonFinite`] for NaN/inf weights;
    /// [`Error::Value`] for a non-finite `leaky_slope`.
    pub fn new(weights: Vec<(DMatrix<f64>, DVector<f64>)>, leaky_slope: f64) -> Result<Mlp> {
        if weights.is_empty() {
            return Err(shape_err("at least 1 layer".to_string(), "0 layers".to_string()));
        }
        if !leaky_slope.is_finite() {
            return Err(Error::Value {
                arg: "leaky_slope",
                problem: format!("must be finite, got {}", Num(leaky_slope)),
            });
        }
        let n = weights.len();
        let mut prev_out: Option<usize> = None;
        for (i, (w, b)) in weights.iter().enumerate() {
            if w.nrows() == 0 || w.ncols() == 0 {
                return Err(shape_err(
                    format!("layer {i}: a non-empty matrix"),
                    format!("{}x{}", w.nrows(), w.ncols()),
                ));
            }
            if let Some(p) = prev_out {
                if w.ncols() != p {
                    return Err(shape_err(
                        format!("layer {i}: {p} columns (outputs of layer {})", i - 1),
                        format!("{}", w.ncols()),
                    ));
                }
            }
            if b.len() != w.nrows() {
                return Err(shape_err(
                    format!("layer {i}: bias of {} values", w.nrows()),
                    format!("{}", b.len()),
                ));
            }
            if i + 1 == n && w.nrows() != 1 {
                return Err(shape_err(
                    format!("layer {i} (final): 1 output"),
                    format!("{}", w.nrows()),
                ));
            }
            check_magnitude("weights", w.as_slice())?;
            check_magnitude("weights", b.as_slice())?;
            prev_out = Some(w.nrows());
        }
        Ok(Mlp {
            layers: weights.into_iter().map(|(w, b)| Layer { w, b }).collect(),
            leaky_slope,
            out_lo: 0.0,
            out_hi: 1.0,
            softplus: false,
        })
    }

    /// A randomly initialised network with layer widths `sizes = [input,
    /// hidden..., 1]` (so `sizes.len() - 1` layers). Weights are He-normal,
    /// `N(0, 2 / fan_in)`, drawn from a self-contained SplitMix64 stream
    /// seeded with `seed` (deterministic across platforms); biases are 0;
    /// `leaky_slope = 0.01`; normalisation `lo = 0`, `hi = 1`.
    ///
    /// # Panics
    ///
    /// If `sizes` has fewer than 2 entries, contains a 0, or does not end
    /// in 1.
    pub fn random(sizes: &[usize], seed: u64) -> Mlp {
        assert!(
            sizes.len() >= 2,
            "Mlp::random: sizes needs [input, ..., 1], got {sizes:?}"
        );
        assert!(
            sizes.iter().all(|s| *s > 0),
            "Mlp::random: zero width in {sizes:?}"
        );
        assert_eq!(
            sizes[sizes.len() - 1],
            1,
            "Mlp::random: the last width must be 1, got {sizes:?}"
        );
        let mut rng = SplitMix64(seed);
        let layers = sizes
            .windows(2)
            .map(|pair| {
                let (fan_in, fan_out) = (pair[0], pair[1]);
                let std = (2.0 / fan_in as f64).sqrt();
                // Filled row by row so the stream order does not depend on storage.
                let mut w = DMatrix::zeros(fan_out, fan_in);
                for r in 0..fan_out {
                    for c in 0..fan_in {
                        w[(r, c)] = std * rng.next_normal();
                    }
                }
                Layer {
                    w,
                    b: DVector::zeros(fan_out),
                }
            })
            .collect();
        Mlp {
            layers,
            leaky_slope: 0.01,
            out_lo: 0.0,
            out_hi: 1.0,
            softplus: false,
        }
    }

    /// Length of the input vector.
    pub fn input_dim(&self) -> usize {
        self.layers[0].w.ncols()
    }

    /// Map raw outputs to `(raw - lo) / (hi - lo)` before clamping to `[0, 1]`.
    ///
    /// # Errors
    ///
    /// [`Error::NonFinite`] if `lo` or `hi` is NaN/inf; [`Error::Value`]
    /// (arg `hi`) unless `hi > lo`.
    pub fn set_normalization(&mut self, lo: f64, hi: f64) -> Result<()> {
        /// The smallest output span, relative to the bounds (or 1).
        const MIN_SPAN: f64 = 1e-12;
        check_finite("lo", &[lo])?;
        check_finite("hi", &[hi])?;
        if hi <= lo || !(hi - lo).is_finite() {
            return Err(Error::Value {
                arg: "hi",
                problem: format!("must exceed lo ({}) by a finite amount, got {}", Num(lo), Num(hi)),
            });
        }
        // Outputs are divided by the span: one of 5e-324 turned every value
        // into inf. A span under 1e-12 of the bounds' size (or of 1) is a
        // network that was constant where it was trained.
        if hi - lo < MIN_SPAN * lo.abs().max(hi.abs()).max(1.0) {
            return Err(Error::Value {
                arg: "hi",
                problem: format!(
                    "the output range [{}, {}] spans less than {MIN_SPAN:e} of its size: the network \
                     was constant where it was trained",
                    Num(lo),
                    Num(hi)
                ),
            });
        }
        self.out_lo = lo;
        self.out_hi = hi;
        Ok(())
    }

    /// Buffers sized for this network, so [`Mlp::value_and_grad`] does not
    /// allocate.
    pub fn new_workspace(&self) -> MlpWorkspace {
        let inputs = self.layers.iter().map(|l| DVector::zeros(l.w.ncols())).collect();
        let pre = self.layers.iter().map(|l| DVector::zeros(l.w.nrows())).collect();
        let delta = self.layers.iter().map(|l| DVector::zeros(l.w.ncols())).collect();
        MlpWorkspace { inputs, pre, delta }
    }

    fn workspace_fits(&self, ws: &MlpWorkspace) -> bool {
        ws.inputs.len() == self.layers.len()
            && ws.pre.len() == self.layers.len()
            && ws.delta.len() == self.layers.len()
            && self.layers.iter().enumerate().all(|(i, l)| {
                ws.inputs[i].len() == l.w.ncols()
                    && ws.pre[i].len() == l.w.nrows()
                    && ws.delta[i].len() == l.w.ncols()
            })
    }

    fn check_input(&self, x: &[f64]) {
        assert_eq!(
            x.len(),
            self.input_dim(),
            "Mlp: input has {} values, the network takes {}",
            x.len(),
            self.input_dim()
        );
    }

    /// Forward pass into `ws`; returns the raw output.
    fn forward(&self, x: &[f64], ws: &mut MlpWorkspace) -> f64 {
        if !self.workspace_fits(ws) {
            *ws = self.new_workspace();
        }
        ws.inputs[0].as_mut_slice().copy_from_slice(x);
        let last = self.layers.len() - 1;
        for (l, layer) in self.layers.iter().enumerate() {
            let pre = &mut ws.pre[l];
            pre.copy_from(&layer.b);
            pre.gemv(1.0, &layer.w, &ws.inputs[l], 1.0);
            if l < last {
                let slope = self.leaky_slope;
                for (a, z) in ws.inputs[l + 1].iter_mut().zip(ws.pre[l].iter()) {
                    *a = if *z > 0.0 { *z } else { slope * z };
                }
            }
        }
        ws.pre[last][0]
    }

    /// Raw (unnormalised) output for input `x`. Allocates a temporary
    /// workspace; use [`Mlp::value_and_grad`] in loops.
    ///
    /// # Panics
    ///
    /// If `x.len() != self.input_dim()`.
    pub fn raw(&self, x: &[f64]) -> f64 {
        self.check_input(x);
        let mut ws = self.new_workspace();
        self.forward(x, &mut ws)
    }

    /// Normalised output `clamp((raw - lo)/(hi - lo), 0, 1)` and its gradient
    /// with respect to `x`, written into `grad` (length `input_dim`).
    ///
    /// The gradient is 0 where the output is clamped (`t < 0` or `t > 1`
    /// strictly; at exactly 0 or 1 the unclamped gradient is returned). At a
    /// hidden pre-activation of exactly 0 the LeakyReLU derivative is taken as
    /// `leaky_slope`. Inputs are not validated: NaN in gives NaN out. A
    /// workspace that does not fit this network is rebuilt (allocating once).
    ///
    /// # Panics
    ///
    /// If `x` or `grad` does not have `input_dim` entries.
    pub fn value_and_grad(&self, x: &[f64], grad: &mut [f64], ws: &mut MlpWorkspace) -> f64 {
        self.check_input(x);
        assert_eq!(
            grad.len(),
            self.input_dim(),
            "Mlp: grad has {} values, the network takes {}",
            grad.len(),
            self.input_dim()
        );
        let raw = self.forward(x, ws);
        let span = self.out_hi - self.out_lo;
        let (t, g) = if self.softplus {
            ((softplus(raw) - self.out_lo) / span, sigmoid(raw) / span)
        } else {
            let t = (raw - self.out_lo) / span;
            if !t.is_nan() && !(0.0..=1.0).contains(&t) {
                grad.fill(0.0);
                return t.clamp(0.0, 1.0);
            }
            (t, 1.0 / span)
        };
        let last = self.layers.len() - 1;
        // d t / d (input of the last layer) = g * W_last[0, :]
        let w_last = &self.layers[last].w;
        for (j, d) in ws.delta[last].iter_mut().enumerate() {
            *d = g * w_last[(0, j)];
        }
        for l in (0..last).rev() {
            // delta[l + 1] is d t / d (output of layer l after activation).
            let (lower, upper) = ws.delta.split_at_mut(l + 1);
            let next = &mut upper[0];
            for (d, z) in next.iter_mut().zip(ws.pre[l].iter()) {
                if *z <= 0.0 {
                    *d *= self.leaky_slope;
                }
            }
            lower[l].gemv_tr(1.0, &self.layers[l].w, next, 0.0);
        }
        grad.copy_from_slice(ws.delta[0].as_slice());
        t
    }

    /// The output unit's activation applied to a raw output: softplus(raw)
    /// with a softplus head, raw itself with a linear one (what the
    /// normalisation maps to [0, 1]).
    pub fn activate(&self, raw: f64) -> f64 {
        if self.softplus {
            softplus(raw)
        } else {
            raw
        }
    }

    /// `(W, b)` of each layer, first layer first.
    pub fn layers(&self) -> impl Iterator<Item = (&DMatrix<f64>, &DVector<f64>)> + '_ {
        self.layers.iter().map(|l| (&l.w, &l.b))
    }
}

/// `ln(1 + e^z)` without overflow.
pub fn softplus(z: f64) -> f64 {
    if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z.exp().ln_1p()
    }
}

/// `1 / (1 + e^-z)` without overflow: the derivative of [`softplus`].
pub fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    fn hand_net() -> Mlp {
        let w1 = DMatrix::from_row_slice(2, 2, &[1.0, -1.0, 2.0, 0.5]);
        let b1 = DVector::from_vec(vec![0.0, -1.0]);
        let w2 = DMatrix::from_row_slice(1, 2, &[1.0, 3.0]);
        let b2 = DVector::from_vec(vec![0.5]);
        Mlp::new(vec![(w1, b1), (w2, b2)], 0.1).unwrap()
    }

    #[test]
    fn hand_computed_value_and_grad() {
        // x = [1, 2]: z1 = [1 - 2, 2 + 1 - 1] = [-1, 2], a1 = [-0.1, 2],
        // raw = -0.1 + 6 + 0.5 = 6.4.
        // d raw / d a1 = [1, 3], times leaky' [0.1, 1] = [0.1, 3],
        // W1^T [0.1, 3] = [0.1 + 6, -0.1 + 1.5] = [6.1, 1.4].
        let mut net = hand_net();
        assert_eq!(net.input_dim(), 2);
        assert!((net.raw(&[1.0, 2.0]) - 6.4).abs() < 1e-14);
        net.set_normalization(0.0, 10.0).unwrap();
        let mut ws = net.new_workspace();
        let mut g = [0.0; 2];
        let v = net.value_and_grad(&[1.0, 2.0], &mut g, &mut ws);
        assert!((v - 0.64).abs() < 1e-14);
        assert!((g[0] - 0.61).abs() < 1e-14 && (g[1] - 0.14).abs() < 1e-14);

        // Default normalisation [0, 1]: raw 6.4 clamps to 1 with zero gradient.
        let net = hand_net();
        let v = net.value_and_grad(&[1.0, 2.0], &mut g, &mut ws);
        assert_eq!(v, 1.0);
        assert_eq!(g, [0.0, 0.0]);
    }

    #[test]
    fn normalization_and_clamping() {
        let mut net = hand_net();
        let mut ws = net.new_workspace();
        let mut g = [9.0; 2];
        net.set_normalization(7.0, 8.0).unwrap();
        assert_eq!(net.value_and_grad(&[1.0, 2.0], &mut g, &mut ws), 0.0);
        assert_eq!(g, [0.0, 0.0]);
        // lo = 6, hi = 8: t = 0.2, gradient scaled by 1/2.
        net.set_normalization(6.0, 8.0).unwrap();
        let v = net.value_and_grad(&[1.0, 2.0], &mut g, &mut ws);
        assert!((v - 0.2).abs() < 1e-14);
        assert!((g[0] - 3.05).abs() < 1e-14 && (g[1] - 0.7).abs() < 1e-14);
        // Raw output unaffected by normalisation.
        assert!((net.raw(&[1.0, 2.0]) - 6.4).abs() < 1e-14);

        assert!(matches!(
            net.set_normalization(1.0, 1.0),
            Err(Error::Value { arg: "hi", .. })
        ));
        assert!(matches!(
            net.set_normalization(2.0, 1.0),
            Err(Error::Value { arg: "hi", .. })
        ));
        assert!(matches!(
            net.set_normalization(f64::NAN, 1.0),
            Err(Error::NonFinite { arg: "lo" })
        ));
        assert!(matches!(
            net.set_normalization(0.0, f64::INFINITY),
            Err(Error::NonFinite { arg: "hi" })
        ));
        assert!(matches!(
            net.set_normalization(-1e308, 1e308),
            Err(Error::Value { arg: "hi", .. })
        ));
        // Failed calls leave the previous normalisation in place.
        assert_eq!((net.out_lo, net.out_hi), (6.0, 8.0));
    }

    /// A network with random weights and biases from `rand` (independent of
    /// the module's own generator).
    fn rand_net(sizes: &[usize], slope: f64, seed: u64) -> Mlp {
        let mut rng = StdRng::seed_from_u64(seed);
        let layers = sizes
            .windows(2)
            .map(|p| {
                let w = DMatrix::from_fn(p[1], p[0], |_, _| rng.random_range(-1.0..1.0));
                let b = DVector::from_fn(p[1], |_, _| rng.random_range(-0.5..0.5));
                (w, b)
            })
            .collect();
        Mlp::new(layers, slope).unwrap()
    }

    /// Smallest |pre-activation| over hidden units at x.
    fn min_hidden_margin(net: &Mlp, x: &[f64]) -> f64 {
        let mut ws = net.new_workspace();
        net.forward(x, &mut ws);
        let last = ws.pre.len() - 1;
        ws.pre[..last]
            .iter()
            .flat_map(|v| v.iter().copied())
            .fold(f64::INFINITY, |m, z| m.min(z.abs()))
    }

    #[test]
    fn gradient_matches_central_differences() {
        let mut rng = StdRng::seed_from_u64(7);
        let configs: [(&[usize], f64); 4] = [
            (&[3, 1], 0.01),
            (&[4, 8, 1], 0.01),
            (&[5, 7, 6, 1], 0.2),
            (&[2, 16, 16, 3, 1], 0.0),
        ];
        let mut checked = 0;
        for (k, (sizes, slope)) in configs.iter().enumerate() {
            let mut net = rand_net(sizes, *slope, 100 + k as u64);
            // Normalisation wide enough that nothing is clamped.
            net.set_normalization(-1e3, 1e3).unwrap();
            let n = net.input_dim();
            let mut ws = net.new_workspace();
            let mut g = vec![0.0; n];
            for _ in 0..20 {
                let x: Vec<f64> = (0..n).map(|_| rng.random_range(-2.0..2.0)).collect();
                let h = 1e-5;
                // Skip the (unlikely) inputs within reach of a LeakyReLU kink.
                if min_hidden_margin(&net, &x) < 1e-3 {
                    continue;
                }
                let v = net.value_and_grad(&x, &mut g, &mut ws);
                let raw = net.raw(&x);
                assert!((v - (raw + 1e3) / 2e3).abs() < 1e-15);
                for i in 0..n {
                    let mut xp = x.clone();
                    let mut xm = x.clone();
                    xp[i] += h;
                    xm[i] -= h;
                    let fd = (net.raw(&xp) - net.raw(&xm)) / (2.0 * h) / 2e3;
                    let tol = 1e-8 * fd.abs().max(1e-3);
                    assert!((g[i] - fd).abs() <= tol, "{sizes:?} i={i}: {} vs {fd}", g[i]);
                }
                checked += 1;
            }
        }
        assert!(checked >= 60);
    }

    #[test]
    fn softplus_head_is_smooth_unclamped_and_matches_differences() {
        // hand_net at x = [1, 2]: raw 6.4 (hand_computed_value_and_grad), d raw
        // / dx = [6.1, 1.4]. The softplus head: value (softplus(raw) - lo) /
        // span, gradient sigmoid(raw) / span times d raw / dx.
        let mut net = hand_net();
        net.softplus = true;
        net.set_normalization(0.0, 2.0).unwrap();
        let mut ws = net.new_workspace();
        let mut g = [0.0; 2];
        let v = net.value_and_grad(&[1.0, 2.0], &mut g, &mut ws);
        let (sp, sg) = ((1.0 + 6.4f64.exp()).ln(), 1.0 / (1.0 + (-6.4f64).exp()));
        assert!((v - sp / 2.0).abs() < 1e-14, "{v}");
        assert!(v > 1.0, "not clamped at 1: {v}");
        assert!((g[0] - 6.1 * sg / 2.0).abs() < 1e-13 && (g[1] - 1.4 * sg / 2.0).abs() < 1e-13);
        // Far below every training value a linear head is clamped to 0 with no
        // gradient; the softplus head still points the way up.
        let mut rng = StdRng::seed_from_u64(3);
        let mut checked = 0;
        for k in 0..4 {
            let mut net = rand_net(&[3, 8, 8, 1], 0.01, 200 + k);
            net.softplus = true;
            let mut ws = net.new_workspace();
            let mut g = [0.0; 3];
            for _ in 0..20 {
                let x: Vec<f64> = (0..3).map(|_| rng.random_range(-3.0..3.0)).collect();
                if min_hidden_margin(&net, &x) < 1e-3 {
                    continue;
                }
                let v = net.value_and_grad(&x, &mut g, &mut ws);
                assert!(v > 0.0 && (v - softplus(net.raw(&x))).abs() < 1e-15);
                for i in 0..3 {
                    let (mut xp, mut xm) = (x.clone(), x.clone());
                    xp[i] += 1e-6;
                    xm[i] -= 1e-6;
                    let fd = (softplus(net.raw(&xp)) - softplus(net.raw(&xm))) / 2e-6;
                    assert!((g[i] - fd).abs() <= 1e-7 * fd.abs().max(1e-3), "{} vs {fd}", g[i]);
                }
                checked += 1;
            }
        }
        assert!(checked >= 40);
        assert!((softplus(-800.0)).abs() < 1e-300 && softplus(800.0) == 800.0);
        assert!(sigmoid(-800.0) == 0.0 && sigmoid(800.0) == 1.0);
    }

    #[test]
    fn random_is_deterministic_and_he_scaled() {
        let a = Mlp::random(&[200, 100, 1], 42);
        let b = Mlp::random(&[200, 100, 1], 42);
        let c = Mlp::random(&[200, 100, 1], 43);
        assert_eq!(a, b);
        assert_ne!(a, c);
        assert_eq!(a.input_dim(), 200);
        assert_eq!(a.leaky_slope, 0.01);
        let shapes: Vec<(usize, usize, usize)> = a
            .layers()
            .map(|(w, bias)| (w.nrows(), w.ncols(), bias.len()))
            .collect();
        assert_eq!(shapes, vec![(100, 200, 100), (1, 100, 1)]);
        let (w, bias) = a.layers().next().unwrap();
        assert!(bias.iter().all(|v| *v == 0.0));
        let n = w.len() as f64;
        let mean = w.iter().sum::<f64>() / n;
        let var = w.iter().map(|v| (v - mean) * (v - mean)).sum::<f64>() / n;
        // He: variance 2 / fan_in = 0.01; 20000 samples -> ~1% standard error.
        assert!(mean.abs() < 0.003, "mean {mean}");
        assert!((var / 0.01 - 1.0).abs() < 0.05, "var {var}");
        // A random net's gradient also matches finite differences.
        let mut net = Mlp::random(&[3, 5, 1], 9);
        net.set_normalization(-100.0, 100.0).unwrap();
        let x = [0.3, -0.7, 1.1];
        let mut g = [0.0; 3];
        let mut ws = net.new_workspace();
        net.value_and_grad(&x, &mut g, &mut ws);
        if min_hidden_margin(&net, &x) > 1e-3 {
            for i in 0..3 {
                let (mut xp, mut xm) = (x, x);
                xp[i] += 1e-5;
                xm[i] -= 1e-5;
                let fd = (net.raw(&xp) - net.raw(&xm)) / 2e-5 / 200.0;
                assert!((g[i] - fd).abs() < 1e-9);
            }
        }
    }

    #[test]
    fn foreign_workspace_is_rebuilt() {
        let net = rand_net(&[4, 6, 1], 0.1, 1);
        let other = rand_net(&[2, 3, 3, 1], 0.1, 2);
        let mut ws = other.new_workspace();
        let mut g1 = [0.0; 4];
        let mut g2 = [0.0; 4];
        let x = [0.1, 0.2, -0.3, 0.4];
        let mut wide = net.clone();
        wide.set_normalization(-50.0, 50.0).unwrap();
        let v1 = wide.value_and_grad(&x, &mut g1, &mut ws);
        let v2 = wide.value_and_grad(&x, &mut g2, &mut wide.new_workspace());
        assert_eq!(v1, v2);
        assert_eq!(g1, g2);
    }

    #[test]
    #[should_panic(expected = "input has 3 values")]
    fn wrong_input_length_panics() {
        hand_net().raw(&[1.0, 2.0, 3.0]);
    }

    #[test]
    #[should_panic(expected = "last width must be 1")]
    fn random_requires_single_output() {
        Mlp::random(&[3, 2], 0);
    }

    #[test]
    fn new_shape_errors() {
        let m = |r: usize, c: usize| DMatrix::from_element(r, c, 0.5);
        let v = |n: usize| DVector::from_element(n, 0.1);
        let shape = |r: Result<Mlp>| matches!(r, Err(Error::Shape { arg: "weights", .. }));
        assert!(shape(Mlp::new(vec![], 0.01)));
        assert!(shape(Mlp::new(vec![(m(0, 3), v(0))], 0.01)));
        assert!(shape(Mlp::new(vec![(m(1, 0), v(1))], 0.01)));
        // Bias length.
        assert!(shape(Mlp::new(vec![(m(4, 3), v(3)), (m(1, 4), v(1))], 0.01)));
        // Chaining: layer 1 expects 4 inputs.
        assert!(shape(Mlp::new(vec![(m(4, 3), v(4)), (m(1, 5), v(1))], 0.01)));
        // Final layer must have one output.
        assert!(shape(Mlp::new(vec![(m(4, 3), v(4)), (m(2, 4), v(2))], 0.01)));
        let mut bad = m(4, 3);
        bad[(1, 2)] = f64::NAN;
        assert!(matches!(
            Mlp::new(vec![(bad, v(4)), (m(1, 4), v(1))], 0.01),
            Err(Error::NonFinite { arg: "weights" })
        ));
        let mut badb = v(1);
        badb[0] = f64::INFINITY;
        assert!(matches!(
            Mlp::new(vec![(m(1, 4), badb)], 0.01),
            Err(Error::NonFinite { arg: "weights" })
        ));
        assert!(matches!(
            Mlp::new(vec![(m(1, 4), v(1))], f64::NAN),
            Err(Error::Value {
                arg: "leaky_slope",
                ..
            })
        ));
        // A valid single linear layer.
        let lin = Mlp::new(vec![(m(1, 4), v(1))], 0.01).unwrap();
        assert_eq!(lin.input_dim(), 4);
        assert!((lin.raw(&[1.0, 1.0, 1.0, 1.0]) - 2.1).abs() < 1e-15);
        assert_eq!((lin.out_lo, lin.out_hi), (0.0, 1.0));
    }
}
