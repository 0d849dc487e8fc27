//! The network during FERL training: its parameters, the batch loss and
//! its gradient by backpropagation, and Adam.

use super::pairs::{bce_with_logits, sigmoid, softplus, Pair};
use crate::error::Result;
use crate::mlp::Mlp;
use nalgebra::{DMatrix, DVector};

/// Slope of the hidden LeakyReLUs (as `torch.nn.LeakyReLU` and [`Mlp::random`]).
pub(super) const LEAKY_SLOPE: f64 = 0.01;
pub(super) const ADAM_BETA1: f64 = 0.9;
pub(super) const ADAM_BETA2: f64 = 0.999;
pub(super) const ADAM_EPS: f64 = 1e-8;

/// The trainable weights, `w[l]` being `out x in`.
#[derive(Debug, Clone, PartialEq)]
pub(super) struct Params {
    pub(super) w: Vec<DMatrix<f64>>,
    pub(super) b: Vec<DVector<f64>>,
    /// A softplus output unit (FERL's head) instead of a linear one.
    pub(super) softplus: bool,
}

impl Params {
    pub(super) fn from_mlp(mlp: &Mlp) -> Self {
        let (w, b) = mlp.layers().map(|(w, b)| (w.clone(), b.clone())).unzip();
        Self {
            w,
            b,
            softplus: mlp.softplus,
        }
    }

    pub(super) fn zeros_like(&self) -> Self {
        Self {
            w: self
                .w
                .iter()
                .map(|w| DMatrix::zeros(w.nrows(), w.ncols()))
                .collect(),
            b: self.b.iter().map(|b| DVector::zeros(b.len())).collect(),
            softplus: self.softplus,
        }
    }

    /// The network on raw inputs: trained on `(x - mean) / scale`, so the
    /// first layer becomes `W diag(1/scale)`, `b - W (mean / scale)`.
    pub(super) fn into_mlp(self, mean: &[f64], scale: &[f64]) -> Result<Mlp> {
        let mut layers: Vec<(DMatrix<f64>, DVector<f64>)> = self.w.into_iter().zip(self.b).collect();
        let (w0, b0) = &mut layers[0];
        for c in 0..w0.ncols() {
            for r in 0..w0.nrows() {
                w0[(r, c)] /= scale[c];
                b0[r] -= w0[(r, c)] * mean[c];
            }
        }
        let mut mlp = Mlp::new(layers, LEAKY_SLOPE)?;
        mlp.softplus = self.softplus;
        Ok(mlp)
    }
}

/// Buffers of one batch: the batch's distinct states and each layer's
/// pre-activations and inputs, one column per state.
pub(super) struct Scratch {
    /// For each training state, its column in the batch (usize::MAX if absent).
    pub(super) column_of: Vec<usize>,
    /// Training-state index of each batch column.
    pub(super) states: Vec<usize>,
    /// `inputs[l]` is the input of layer `l` (`inputs[0]` the states).
    pub(super) inputs: Vec<DMatrix<f64>>,
    pub(super) pre: Vec<DMatrix<f64>>,
}

impl Scratch {
    pub(super) fn new(n_states: usize) -> Self {
        Self {
            column_of: vec![usize::MAX; n_states],
            states: Vec::new(),
            inputs: Vec::new(),
            pre: Vec::new(),
        }
    }
}

/// Mean pair loss of `pairs` (`x`: standardised states, one per column) and
/// its gradient with respect to every weight and bias, into `grad`
/// (overwritten). Each distinct state of the batch is propagated once: the
/// weight gradient is linear in `dL/df(s)`, which sums `+-(sigmoid(z) - y)`
/// over the pairs the state is in.
pub(super) fn batch_loss_and_grad(
    params: &Params,
    x: &DMatrix<f64>,
    pairs: &[Pair],
    grad: &mut Params,
    sc: &mut Scratch,
) -> f64 {
    sc.states.clear();
    for p in pairs {
        for s in [p.a, p.b] {
            if sc.column_of[s] == usize::MAX {
                sc.column_of[s] = sc.states.len();
                sc.states.push(s);
            }
        }
    }
    let n = sc.states.len();
    let n_layers = params.w.len();
    sc.inputs.clear();
    sc.pre.clear();
    sc.inputs
        .push(DMatrix::from_fn(x.nrows(), n, |r, c| x[(r, sc.states[c])]));
    for l in 0..n_layers {
        let (w, b) = (&params.w[l], &params.b[l]);
        let mut z = DMatrix::from_fn(w.nrows(), n, |r, _| b[r]);
        z.gemm(1.0, w, &sc.inputs[l], 1.0);
        if l + 1 < n_layers {
            sc.inputs
                .push(z.map(|v| if v > 0.0 { v } else { LEAKY_SLOPE * v }));
        }
        sc.pre.push(z);
    }

    // dL/df per batch column; f is the head's output (softplus or linear).
    let pre_out = &sc.pre[n_layers - 1];
    let out = if params.softplus {
        pre_out.map(softplus)
    } else {
        pre_out.clone()
    };
    let mut delta = DMatrix::zeros(1, n);
    let mut loss = 0.0;
    let inv = 1.0 / pairs.len() as f64;
    for p in pairs {
        let (ca, cb) = (sc.column_of[p.a], sc.column_of[p.b]);
        let z = out[(0, cb)] - out[(0, ca)];
        loss += bce_with_logits(z, p.label);
        let dz = (sigmoid(z) - p.label) * inv;
        delta[(0, cb)] += dz;
        delta[(0, ca)] -= dz;
    }
    for &s in &sc.states {
        sc.column_of[s] = usize::MAX;
    }
    if params.softplus {
        for (d, z) in delta.iter_mut().zip(pre_out.iter()) {
            *d *= sigmoid(*z);
        }
    }

    // delta is dL/d(pre-activation of layer l), one column per state.
    for l in (0..n_layers).rev() {
        grad.w[l].gemm(1.0, &delta, &sc.inputs[l].transpose(), 0.0);
        for (r, g) in grad.b[l].iter_mut().enumerate() {
            *g = delta.row(r).sum();
        }
        if l > 0 {
            let mut below = params.w[l].transpose() * &delta;
            for (d, z) in below.iter_mut().zip(sc.pre[l - 1].iter()) {
                if *z <= 0.0 {
                    *d *= LEAKY_SLOPE;
                }
            }
            delta = below;
        }
    }
    loss * inv
}

/// Adam moments and step count.
pub(super) struct Adam {
    pub(super) m: Params,
    pub(super) v: Params,
    pub(super) t: i32,
}

impl Adam {
    pub(super) fn new(params: &Params) -> Self {
        Self {
            m: params.zeros_like(),
            v: params.zeros_like(),
            t: 0,
        }
    }

    /// One step with coupled L2: g <- g + weight_decay * parameter.
    pub(super) fn step(&mut self, params: &mut Params, grad: &Params, lr: f64, weight_decay: f64) {
        self.t = self.t.saturating_add(1);
        let c1 = 1.0 - ADAM_BETA1.powi(self.t);
        let c2 = 1.0 - ADAM_BETA2.powi(self.t);
        let update = |p: &mut [f64], g: &[f64], m: &mut [f64], v: &mut [f64]| {
            for (((p, g), m), v) in p.iter_mut().zip(g).zip(m.iter_mut()).zip(v.iter_mut()) {
                let g = g + weight_decay * *p;
                *m = ADAM_BETA1 * *m + (1.0 - ADAM_BETA1) * g;
                *v = ADAM_BETA2 * *v + (1.0 - ADAM_BETA2) * g * g;
                *p -= lr * (*m / c1) / ((*v / c2).sqrt() + ADAM_EPS);
            }
        };
        for l in 0..params.w.len() {
            update(
                params.w[l].as_mut_slice(),
                grad.w[l].as_slice(),
                self.m.w[l].as_mut_slice(),
                self.v.w[l].as_mut_slice(),
            );
            update(
                params.b[l].as_mut_slice(),
                grad.b[l].as_slice(),
                self.m.b[l].as_mut_slice(),
                self.v.b[l].as_mut_slice(),
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Random (non-zero-bias) parameters, so the kinks sit at random places.
    fn random_params(sizes: &[usize], seed: u64) -> Params {
        let mut rng = StdRng::seed_from_u64(seed);
        let mut p = Params::from_mlp(&Mlp::random(sizes, seed));
        for b in &mut p.b {
            b.iter_mut().for_each(|v| *v = rng.random_range(-0.5..0.5));
        }
        p
    }

    #[test]
    fn pair_loss_gradient_matches_finite_differences() {
        let mut rng = StdRng::seed_from_u64(5);
        let sizes = [4, 6, 5, 1];
        let params = random_params(&sizes, 3);
        let x = DMatrix::from_fn(4, 7, |_, _| rng.random_range(-1.5..1.5));
        // Repeated states and both labels, as in a real batch.
        let pairs = [
            Pair {
                a: 0,
                b: 1,
                label: 0.0,
            },
            Pair {
                a: 0,
                b: 2,
                label: 0.0,
            },
            Pair {
                a: 3,
                b: 1,
                label: 0.0,
            },
            Pair {
                a: 4,
                b: 5,
                label: 0.5,
            },
            Pair {
                a: 6,
                b: 0,
                label: 0.5,
            },
            Pair {
                a: 2,
                b: 6,
                label: 0.0,
            },
        ];
        let mut grad = params.zeros_like();
        let mut sc = Scratch::new(7);
        let loss = batch_loss_and_grad(&params, &x, &pairs, &mut grad, &mut sc);

        // The loss by hand, through Mlp::raw.
        let mlp = params.clone().into_mlp(&[0.0; 4], &[1.0; 4]).unwrap();
        let f = |c: usize| mlp.raw(x.column(c).as_slice());
        let by_hand: f64 = pairs
            .iter()
            .map(|p| bce_with_logits(f(p.b) - f(p.a), p.label))
            .sum::<f64>()
            / pairs.len() as f64;
        assert!((loss - by_hand).abs() < 1e-13, "{loss} vs {by_hand}");

        let mut scratch_grad = params.zeros_like();
        let mut loss_at = |p: &Params| batch_loss_and_grad(p, &x, &pairs, &mut scratch_grad, &mut sc);
        let h = 1e-6;
        let mut checked = 0;
        for l in 0..sizes.len() - 1 {
            let (rows, cols) = params.w[l].shape();
            for (r, c) in [(0, 0), (rows - 1, cols - 1), (rows / 2, cols / 2)] {
                let (mut pp, mut pm) = (params.clone(), params.clone());
                pp.w[l][(r, c)] += h;
                pm.w[l][(r, c)] -= h;
                let fd = (loss_at(&pp) - loss_at(&pm)) / (2.0 * h);
                let an = grad.w[l][(r, c)];
                assert!(
                    (fd - an).abs() < 1e-7 * (1.0 + an.abs()),
                    "W{l}[{r},{c}]: {an} vs {fd}"
                );
                checked += 1;
            }
            for r in [0, rows - 1] {
                let (mut pp, mut pm) = (params.clone(), params.clone());
                pp.b[l][r] += h;
                pm.b[l][r] -= h;
                let fd = (loss_at(&pp) - loss_at(&pm)) / (2.0 * h);
                let an = grad.b[l][r];
                assert!(
                    (fd - an).abs() < 1e-7 * (1.0 + an.abs()),
                    "b{l}[{r}]: {an} vs {fd}"
                );
                checked += 1;
            }
        }
        assert_eq!(checked, 15);
        assert!(grad.w.iter().all(|w| w.iter().any(|v| *v != 0.0)));
    }

    #[test]
    fn standardisation_folds_into_the_first_layer() {
        let params = random_params(&[3, 4, 1], 8);
        let mean = [0.5, -2.0, 10.0];
        let scale = [2.0, 0.1, 1.0];
        let mlp = params.clone().into_mlp(&mean, &scale).unwrap();
        let plain = params.into_mlp(&[0.0; 3], &[1.0; 3]).unwrap();
        let x = [1.3, -1.7, 9.0];
        let xs: Vec<f64> = (0..3).map(|k| (x[k] - mean[k]) / scale[k]).collect();
        assert!((mlp.raw(&x) - plain.raw(&xs)).abs() < 1e-12);
    }
}
