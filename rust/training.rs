//! Learning a missing feature from traces (FERL: Bobu, Wiggert, Tomlin &
//! Dragan, "Inducing Structure in Reward Learning by Learning Features",
//! IJRR 2022 / arXiv 2021).
//!
//! A person shows `traces`: sequences of raw states along which the feature
//! they have in mind goes from HIGH to LOW. A small [`Mlp`] `f` on the raw
//! state is fit so that it decreases along every trace.
//!
//! # Loss and sign convention
//!
//! States are compared in pairs `(a, b)` with a logit `z = f(s_b) - f(s_a)`
//! and a label `y`; the loss of a pair is binary cross-entropy with logits,
//! `softplus(z) - y z`, whose derivative is `dL/dz = sigmoid(z) - y`.
//!
//! * Ordering pairs: for every trace and every `i < j`, `a = s_i`, `b = s_j`,
//!   `y = 0`. `sigmoid(z)` is the modelled probability that the later state
//!   `s_j` has the higher feature value, so the loss pushes
//!   `f(s_i) > f(s_j)`: `f` DECREASES along a trace. (Equivalently, logit
//!   `f(s_i) - f(s_j)` with label 1, FERL's form.)
//! * Equivalence pairs (`equal_ends`): for every two traces `k < l`, the starts
//!   `(a, b) = (s^k_0, s^l_0)` and the ends `(s^k_last, s^l_last)` with
//!   `y = 1/2`, minimised at `f(a) = f(b)` (loss `ln 2` there, so the mean loss
//!   never reaches 0 with these pairs).
//!
//! Training is minibatch Adam (beta 0.9 / 0.999, eps 1e-8) with COUPLED L2
//! weight decay, as `torch.optim.Adam(weight_decay=...)`: the gradient of
//! every weight and bias gets `weight_decay * parameter` added before the
//! moment updates. Pairs are reshuffled every epoch by a self-contained
//! SplitMix64 stream (the initial weights come from [`Mlp::random`] with the
//! same seed), so a run is deterministic given the seed.
//!
//! Inputs are standardised internally (centred per coordinate, scaled by one
//! standard deviation per physical group: EE position, EE rotation, each
//! object; constant groups, like fixed objects, only centred) and the
//! standardisation is folded into the first layer afterwards, so the returned
//! network takes the task state as is. Coordinates that are constant over all
//! training states get zero first-layer weights: the network cannot have
//! learned anything about them, so it does not read them (a feature learned in
//! one layout stays tied to that layout, which is what eq. 14 repairs).
//! Finally the raw output is mapped to [0, 1] by min-max over all training
//! states ([`Mlp::set_normalization`]): the highest training state gets 1, the
//! lowest 0, so, like every feature of the crate, larger means "more of it".

use crate::error::{check_finite, check_len, Error, Num, Result};
use crate::features::raw_state_dim;
use crate::interrupt;
use crate::kinematics::Robot;
use crate::limits::{
    at_most, product_at_most, MAX_ARRAY_VALUES, MAX_EPOCHS, MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH,
    MAX_NETWORK_WEIGHTS, MAX_TRAINING_BATCH, MAX_TRAINING_PAIRS,
};
use crate::mlp::Mlp;
use crate::rng::SplitMix64;
use nalgebra::{DMatrix, DVector};

/// Slope of the hidden LeakyReLUs (as `torch.nn.LeakyReLU` and [`Mlp::random`]).
const LEAKY_SLOPE: f64 = 0.01;
const ADAM_BETA1: f64 = 0.9;
const ADAM_BETA2: f64 = 0.999;
const ADAM_EPS: f64 = 1e-8;

/// Hyperparameters of [`train_feature`]. The defaults follow FERL (Adam, lr
/// 1e-3, weight decay 1e-3, batch 32, 100 epochs, equivalence pairs on) with
/// two hidden layers of 64 instead of FERL's three of 128.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainOptions {
    /// Widths of the hidden layers (may be empty: a linear feature).
    pub hidden: Vec<usize>,
    pub epochs: usize,
    pub learning_rate: f64,
    /// Coupled L2 coefficient (added to the gradient), 0 to turn it off.
    pub weight_decay: f64,
    /// Pairs per Adam step; the last batch of an epoch may be smaller.
    pub batch_size: usize,
    /// Seeds the initial weights and the shuffling.
    pub seed: u64,
    /// Add the label-1/2 pairs equating trace starts with each other and trace
    /// ends with each other. FERL's assumption: every trace starts equally high
    /// and ends equally low. When the traces do not (e.g. starts of different
    /// heights) these pairs teach something false; turn them off.
    pub equal_ends: bool,
    /// Which parts of the task state `[p_ee, R_ee, objects]` the network
    /// reads; the others get zero first-layer weights. The prior art learned
    /// on the full raw state or on a subspace of it; a feature that depends on
    /// position only learns faster without the rotation, which otherwise
    /// picks up whatever drift the traces happen to share.
    pub inputs: StateParts,
}

/// A choice of parts of the task state (see [`TrainOptions::inputs`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StateParts {
    pub position: bool,
    pub rotation: bool,
    pub objects: bool,
}

impl StateParts {
    pub const ALL: Self = Self {
        position: true,
        rotation: true,
        objects: true,
    };

    /// Whether coordinate `k` of a task state is read.
    fn reads(&self, k: usize) -> bool {
        match k {
            0..3 => self.position,
            3..12 => self.rotation,
            _ => self.objects,
        }
    }
}

impl Default for TrainOptions {
    fn default() -> Self {
        Self {
            hidden: vec![64, 64],
            epochs: 100,
            learning_rate: 1e-3,
            weight_decay: 1e-3,
            batch_size: 32,
            seed: 0,
            equal_ends: true,
            inputs: StateParts::ALL,
        }
    }
}

/// What happened during training.
#[derive(Debug, Clone, PartialEq)]
pub struct TrainReport {
    /// Mean pair loss of each epoch (the L2 term excluded), each batch's
    /// loss taken before its step, weighted by the batch's size.
    pub losses: Vec<f64>,
    /// Training pairs per epoch (ordering plus equivalence pairs).
    pub pairs: usize,
    /// Epochs run: `opts.epochs` unless a progress callback stopped early.
    pub epochs: usize,
}

/// Fit a learned feature to `traces` (module doc: loss, signs, optimiser).
///
/// `traces`: each a list of raw-state vectors, all of the same dimension,
/// ordered from HIGH to LOW feature value. `progress(epoch, mean_loss)` is
/// called after every epoch, `epoch` counting from 1. Returns the network
/// (normalised to [0, 1] over the training states) and a report.
///
/// # Errors
///
/// [`Error::Value`] (arg `traces`) for no traces, an empty trace, no trace
/// with at least 2 states, or a network that comes out constant on the
/// training states; [`Error::Shape`] (arg `traces`) for states of different or
/// zero length; [`Error::NonFinite`] (arg `traces`) for NaN/inf;
/// [`Error::Value`] for an option out of range (arg `hidden`, `epochs`,
/// `learning_rate`, `weight_decay` or `batch_size`).
pub fn train_feature(
    traces: &[Vec<Vec<f64>>],
    opts: &TrainOptions,
    progress: Option<&mut dyn FnMut(usize, f64)>,
) -> Result<(Mlp, TrainReport)> {
    match progress {
        Some(p) => train_feature_until(traces, opts, &mut |e, l| {
            p(e, l);
            true
        }),
        None => train_feature_until(traces, opts, &mut |_, _| true),
    }
}

/// [`train_feature`] with a callback that can stop training: after each epoch
/// `progress(epoch, mean_loss)` returns whether to go on. When it returns
/// false the network trained so far is finished (folded, normalised) and
/// returned, with `report.epochs` the number of epochs run.
///
/// # Errors
///
/// As [`train_feature`].
pub fn train_feature_until(
    traces: &[Vec<Vec<f64>>],
    opts: &TrainOptions,
    progress: &mut dyn FnMut(usize, f64) -> bool,
) -> Result<(Mlp, TrainReport)> {
    validate_options(opts)?;
    let (dim, offsets) = validate_traces(traces)?;
    check_problem_size(dim, &opts.hidden, &offsets, opts.equal_ends)?;
    let states: Vec<&[f64]> = traces.iter().flatten().map(Vec::as_slice).collect();
    let (mean, scale, mut constant) = standardisation(&states, dim);
    if constant.iter().all(|&c| c) {
        return Err(Error::Value {
            arg: "traces",
            problem: "no coordinate of the state changes along the traces: nothing to learn".into(),
        });
    }
    // Parts not read are treated like constant coordinates: never seen.
    for (k, c) in constant.iter_mut().enumerate() {
        *c |= !opts.inputs.reads(k);
    }
    let x = DMatrix::from_fn(dim, states.len(), |r, c| {
        // Exactly 0, not a rounding residue: Adam would blow a 1e-17 gradient up to a full step.
        if constant[r] {
            0.0
        } else {
            (states[c][r] - mean[r]) / scale[r]
        }
    });
    let pairs = build_pairs(&offsets, opts.equal_ends);

    let mut sizes = Vec::with_capacity(opts.hidden.len() + 2);
    sizes.push(dim);
    sizes.extend_from_slice(&opts.hidden);
    sizes.push(1);
    let mut params = Params::from_mlp(&Mlp::random(&sizes, opts.seed));
    // An input that never varied in the traces (an object that stood still,
    // as every object does in one layout) carries no information: its
    // centred value is 0 on every training state, so its first-layer weights
    // would keep their random start and make the feature respond arbitrarily
    // once that object moves. Blind the network to it instead; the gradient
    // of those weights is then exactly 0, so they stay 0.
    for (c, _) in constant.iter().enumerate().filter(|(_, &k)| k) {
        params.w[0].column_mut(c).fill(0.0);
    }
    if constant.iter().all(|&c| c) {
        return Err(Error::Value {
            arg: "inputs",
            problem: "the network would read nothing: every chosen part of the state is constant \
                      over the traces (choose other inputs)"
                .into(),
        });
    }
    let mut grad = params.zeros_like();
    let mut adam = Adam::new(&params);
    let mut scratch = Scratch::new(states.len());
    let mut rng = SplitMix64(opts.seed ^ 0x5DEE_CE66_D1CE_5EED);
    let mut order: Vec<usize> = (0..pairs.len()).collect();
    let mut batch: Vec<Pair> = Vec::with_capacity(opts.batch_size);
    let mut losses = Vec::with_capacity(opts.epochs);

    for epoch in 1..=opts.epochs {
        rng.shuffle(&mut order);
        let mut total = 0.0;
        for chunk in order.chunks(opts.batch_size) {
            interrupt::check()?;
            batch.clear();
            batch.extend(chunk.iter().map(|&k| pairs[k]));
            let loss = batch_loss_and_grad(&params, &x, &batch, &mut grad, &mut scratch);
            total += loss * batch.len() as f64;
            adam.step(&mut params, &grad, opts.learning_rate, opts.weight_decay);
        }
        let mean_loss = total / pairs.len() as f64;
        losses.push(mean_loss);
        if !progress(epoch, mean_loss) {
            break;
        }
    }

    let mut mlp = params.into_mlp(&mean, &scale)?;
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for s in &states {
        let r = mlp.raw(s);
        lo = lo.min(r);
        hi = hi.max(r);
    }
    mlp.set_normalization(lo, hi).map_err(|_| Error::Value {
        arg: "traces",
        problem: format!(
            "the trained network is constant on the training states (raw output in [{lo}, {hi}]); \
             check that the traces change the state"
        ),
    })?;
    let epochs = losses.len();
    Ok((
        mlp,
        TrainReport {
            losses,
            pairs: pairs.len(),
            epochs,
        },
    ))
}

/// The raw states a learned feature of a [`crate::features::FeatureSet`] on
/// `robot` with objects `objects` (in the set's order) reads at each
/// configuration of `qs`: the task state `[p_ee, R_ee row-major, object
/// positions]`, of length [`raw_state_dim`]`(objects.len())`.
///
/// # Errors
///
/// [`Error::Shape`] (arg `qs`) for a configuration without one value per
/// joint; [`Error::NonFinite`] (arg `qs` or `objects`); [`Error::Value`] (arg
/// `objects`) for a position beyond 1 km, as `FeatureSet` refuses.
pub fn raw_states(robot: &Robot, qs: &[Vec<f64>], objects: &[[f64; 3]]) -> Result<Vec<Vec<f64>>> {
    for o in objects {
        check_finite("objects", o)?;
        if let Some(v) = o.iter().find(|v| v.abs() > 1e3) {
            return Err(Error::Value {
                arg: "objects",
                problem: format!("position {v:e} m is beyond 1 km from the robot"),
            });
        }
    }
    let dof = robot.dof();
    let mut frames = robot.new_frames();
    qs.iter()
        .map(|q| {
            check_len("qs", q, dof)?;
            check_finite("qs", q)?;
            robot.forward(q, &mut frames);
            let ee = frames.ee();
            let rot = ee.rotation.to_rotation_matrix();
            let mut s = Vec::with_capacity(raw_state_dim(objects.len()));
            s.extend_from_slice(ee.translation.vector.as_slice());
            for a in 0..3 {
                for b in 0..3 {
                    s.push(rot[(a, b)]);
                }
            }
            for o in objects {
                s.extend_from_slice(o);
            }
            Ok(s)
        })
        .collect()
}

// ---------------------------------------------------------------- validation

fn validate_options(opts: &TrainOptions) -> Result<()> {
    let value = |arg: &'static str, problem: String| Err(Error::Value { arg, problem });
    if let Some(w) = opts.hidden.iter().find(|w| **w == 0) {
        return value(
            "hidden",
            format!("layer widths must be >= 1, got {w} in {:?}", opts.hidden),
        );
    }
    if opts.epochs == 0 {
        return value("epochs", "must be >= 1, got 0".into());
    }
    if opts.batch_size == 0 {
        return value("batch_size", "must be >= 1, got 0".into());
    }
    at_most("hidden (number of layers)", opts.hidden.len(), MAX_HIDDEN_LAYERS)?;
    if let Some(w) = opts.hidden.iter().find(|w| **w > MAX_HIDDEN_WIDTH) {
        return value(
            "hidden",
            format!("layer widths must be at most {MAX_HIDDEN_WIDTH}, got {w}"),
        );
    }
    at_most("epochs", opts.epochs, MAX_EPOCHS)?;
    at_most("batch_size", opts.batch_size, MAX_TRAINING_BATCH)?;
    if !(opts.learning_rate.is_finite() && opts.learning_rate > 0.0) {
        return value(
            "learning_rate",
            format!("must be positive and finite, got {}", Num(opts.learning_rate)),
        );
    }
    if !(opts.weight_decay.is_finite() && opts.weight_decay >= 0.0) {
        return value(
            "weight_decay",
            format!("must be >= 0 and finite, got {}", Num(opts.weight_decay)),
        );
    }
    Ok(())
}

/// The state dimension and, per trace, the range of its states in the
/// flattened list.
fn validate_traces(traces: &[Vec<Vec<f64>>]) -> Result<(usize, Vec<std::ops::Range<usize>>)> {
    if traces.is_empty() {
        return Err(Error::Value {
            arg: "traces",
            problem: "need at least one trace, got none".into(),
        });
    }
    let dim = traces.iter().find_map(|t| t.first()).map(Vec::len).unwrap_or(0);
    let mut offsets = Vec::with_capacity(traces.len());
    let mut start = 0;
    for (k, trace) in traces.iter().enumerate() {
        if trace.is_empty() {
            return Err(Error::Value {
                arg: "traces",
                problem: format!("trace {k} has no states"),
            });
        }
        for (t, s) in trace.iter().enumerate() {
            if s.len() != dim || dim == 0 {
                return Err(Error::Shape {
                    arg: "traces",
                    expected: format!("every state of the same length >= 1 ({dim}, as the first)"),
                    got: format!("{} values in state {t} of trace {k}", s.len()),
                });
            }
            check_finite("traces", s)?;
        }
        offsets.push(start..start + trace.len());
        start += trace.len();
    }
    if traces.iter().all(|t| t.len() < 2) {
        return Err(Error::Value {
            arg: "traces",
            problem: "need at least one trace with 2 or more states".into(),
        });
    }
    product_at_most("traces", &[start, dim], MAX_ARRAY_VALUES)?;
    Ok((dim, offsets))
}

/// Fail unless the network [dim, hidden.., 1] and the training pairs of
/// `offsets` stay within the documented bounds (checked before allocating).
fn check_problem_size(
    dim: usize,
    hidden: &[usize],
    offsets: &[std::ops::Range<usize>],
    equal_ends: bool,
) -> Result<()> {
    let mut widths = vec![dim];
    widths.extend_from_slice(hidden);
    widths.push(1);
    let mut weights = 0usize;
    for pair in widths.windows(2) {
        let layer = product_at_most("hidden", &[pair[0] + 1, pair[1]], MAX_NETWORK_WEIGHTS)?;
        weights = weights.saturating_add(layer);
    }
    at_most("hidden (network weights)", weights, MAX_NETWORK_WEIGHTS)?;
    // Every ordered pair of states within a trace, and the ends across traces.
    let mut pairs = 0usize;
    for r in offsets {
        pairs = pairs.saturating_add(r.len().saturating_mul(r.len().saturating_sub(1)) / 2);
    }
    if equal_ends {
        pairs = pairs.saturating_add(offsets.len().saturating_mul(offsets.len().saturating_sub(1)));
    }
    at_most("traces (training pairs)", pairs, MAX_TRAINING_PAIRS)
}

/// Per-coordinate mean and scale (standard deviation, 1 where it is
/// negligible) of the states, and which coordinates are constant.
fn standardisation(states: &[&[f64]], dim: usize) -> (Vec<f64>, Vec<f64>, Vec<bool>) {
    let n = states.len() as f64;
    let mut mean = vec![0.0; dim];
    for s in states {
        for (m, v) in mean.iter_mut().zip(s.iter()) {
            *m += v / n;
        }
    }
    let mut scale = vec![0.0; dim];
    for s in states {
        for ((q, v), m) in scale.iter_mut().zip(s.iter()).zip(&mean) {
            *q += (v - m) * (v - m) / n;
        }
    }
    let constant: Vec<bool> = scale
        .iter()
        .zip(&mean)
        .map(|(var, m)| var.sqrt() <= 1e-9 * (1.0 + m.abs()))
        .collect();
    // One scale per physical group (EE position, EE rotation, each object):
    // within a group, coordinates keep their relative sizes, so a direction
    // that barely varies in the traces is not blown up into a strong input.
    let mut groups = vec![0..3.min(dim), 3.min(dim)..12.min(dim)];
    groups.extend((12..dim).step_by(3).map(|a| a..(a + 3).min(dim)));
    for g in groups {
        let var = g.clone().map(|k| scale[k]).sum::<f64>() / g.len().max(1) as f64;
        let sd = var.sqrt();
        let m = g.clone().map(|k| mean[k].abs()).fold(0.0, f64::max);
        for k in g {
            scale[k] = if sd > 1e-9 * (1.0 + m) { sd } else { 1.0 };
        }
    }
    (mean, scale, constant)
}

// ---------------------------------------------------------------- pairs

/// One comparison: logit `f(states[b]) - f(states[a])`, label `label`.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Pair {
    a: usize,
    b: usize,
    label: f64,
}

fn build_pairs(offsets: &[std::ops::Range<usize>], equal_ends: bool) -> Vec<Pair> {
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
fn bce_with_logits(z: f64, y: f64) -> f64 {
    let softplus = if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z.exp().ln_1p()
    };
    softplus - y * z
}

fn sigmoid(z: f64) -> f64 {
    if z >= 0.0 {
        1.0 / (1.0 + (-z).exp())
    } else {
        let e = z.exp();
        e / (1.0 + e)
    }
}

// ---------------------------------------------------------------- network

/// The trainable weights, `w[l]` being `out x in`.
#[derive(Debug, Clone, PartialEq)]
struct Params {
    w: Vec<DMatrix<f64>>,
    b: Vec<DVector<f64>>,
}

impl Params {
    fn from_mlp(mlp: &Mlp) -> Self {
        let (w, b) = mlp.layers().map(|(w, b)| (w.clone(), b.clone())).unzip();
        Self { w, b }
    }

    fn zeros_like(&self) -> Self {
        Self {
            w: self
                .w
                .iter()
                .map(|w| DMatrix::zeros(w.nrows(), w.ncols()))
                .collect(),
            b: self.b.iter().map(|b| DVector::zeros(b.len())).collect(),
        }
    }

    /// The network on raw inputs: trained on `(x - mean) / scale`, so the
    /// first layer becomes `W diag(1/scale)`, `b - W (mean / scale)`.
    fn into_mlp(self, mean: &[f64], scale: &[f64]) -> Result<Mlp> {
        let mut layers: Vec<(DMatrix<f64>, DVector<f64>)> = self.w.into_iter().zip(self.b).collect();
        let (w0, b0) = &mut layers[0];
        for c in 0..w0.ncols() {
            for r in 0..w0.nrows() {
                w0[(r, c)] /= scale[c];
                b0[r] -= w0[(r, c)] * mean[c];
            }
        }
        Mlp::new(layers, LEAKY_SLOPE)
    }
}

/// Buffers of one batch: the batch's distinct states and each layer's
/// pre-activations and inputs, one column per state.
struct Scratch {
    /// For each training state, its column in the batch (usize::MAX if absent).
    column_of: Vec<usize>,
    /// Training-state index of each batch column.
    states: Vec<usize>,
    /// `inputs[l]` is the input of layer `l` (`inputs[0]` the states).
    inputs: Vec<DMatrix<f64>>,
    pre: Vec<DMatrix<f64>>,
}

impl Scratch {
    fn new(n_states: usize) -> Self {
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
fn batch_loss_and_grad(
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

    // dL/df per batch column.
    let out = &sc.pre[n_layers - 1];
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
struct Adam {
    m: Params,
    v: Params,
    t: i32,
}

impl Adam {
    fn new(params: &Params) -> Self {
        Self {
            m: params.zeros_like(),
            v: params.zeros_like(),
            t: 0,
        }
    }

    /// One step with coupled L2: g <- g + weight_decay * parameter.
    fn step(&mut self, params: &mut Params, grad: &Params, lr: f64, weight_decay: f64) {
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
    use crate::features::{Feature, FeatureSet};
    use crate::test_support::{panda, PANDA_HOME};
    use crate::trajectory::Trajectory;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Spearman's rho: Pearson correlation of the ranks (ties get their mean rank).
    fn spearman(a: &[f64], b: &[f64]) -> f64 {
        fn ranks(v: &[f64]) -> Vec<f64> {
            let mut idx: Vec<usize> = (0..v.len()).collect();
            idx.sort_by(|&i, &j| v[i].total_cmp(&v[j]));
            let mut r = vec![0.0; v.len()];
            let mut k = 0;
            while k < idx.len() {
                let mut e = k;
                while e + 1 < idx.len() && v[idx[e + 1]] == v[idx[k]] {
                    e += 1;
                }
                let mean_rank = (k + e) as f64 / 2.0;
                for &i in &idx[k..=e] {
                    r[i] = mean_rank;
                }
                k = e + 1;
            }
            r
        }
        let (ra, rb) = (ranks(a), ranks(b));
        let n = a.len() as f64;
        let (ma, mb) = (ra.iter().sum::<f64>() / n, rb.iter().sum::<f64>() / n);
        let mut cov = 0.0;
        let (mut va, mut vb) = (0.0, 0.0);
        for (x, y) in ra.iter().zip(&rb) {
            cov += (x - ma) * (y - mb);
            va += (x - ma) * (x - ma);
            vb += (y - mb) * (y - mb);
        }
        cov / (va * vb).sqrt()
    }

    #[test]
    fn spearman_of_known_cases() {
        let a = [1.0, 2.0, 3.0, 4.0, 5.0];
        assert!((spearman(&a, &[10.0, 20.0, 30.0, 40.0, 50.0]) - 1.0).abs() < 1e-15);
        assert!((spearman(&a, &[5.0, 4.0, 3.0, 2.0, 1.0]) + 1.0).abs() < 1e-15);
        // Monotone but not linear: still 1.
        assert!((spearman(&a, &[1.0, 8.0, 27.0, 64.0, 125.0]) - 1.0).abs() < 1e-15);
        // scipy.stats.spearmanr([1, 2, 3, 4, 5], [2, 1, 4, 3, 5]) = 0.8;
        // with a tie, spearmanr([1, 2, 3, 4], [1, 1, 2, 3]) = 0.9486832980505138.
        assert!((spearman(&a, &[2.0, 1.0, 4.0, 3.0, 5.0]) - 0.8).abs() < 1e-12);
        let tie = spearman(&[1.0, 2.0, 3.0, 4.0], &[1.0, 1.0, 2.0, 3.0]);
        assert!((tie - 0.948_683_298_050_513_8).abs() < 1e-12);
    }

    /// The planted problem: a point p in R^3 plus `noise_dims` distractor
    /// coordinates; g(s) = ||p - CENTRE||. Each trace walks from a point at
    /// distance ~1 toward the centre with a little sideways noise, keeping
    /// only steps that lower g: high to low, as `train_feature` expects.
    const CENTRE: [f64; 3] = [0.3, -0.2, 0.5];

    fn g(s: &[f64]) -> f64 {
        (0..3).map(|k| (s[k] - CENTRE[k]).powi(2)).sum::<f64>().sqrt()
    }

    fn unit(rng: &mut StdRng) -> [f64; 3] {
        loop {
            let v = [
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            ];
            let n: f64 = v.iter().map(|x: &f64| x * x).sum::<f64>().sqrt();
            if n > 0.1 && n <= 1.0 {
                return [v[0] / n, v[1] / n, v[2] / n];
            }
        }
    }

    fn planted_state(rng: &mut StdRng, p: [f64; 3], noise_dims: usize) -> Vec<f64> {
        let mut s = p.to_vec();
        s.extend((0..noise_dims).map(|_| rng.random_range(-1.0..1.0)));
        s
    }

    fn planted_traces(n: usize, len: usize, noise_dims: usize, seed: u64) -> Vec<Vec<Vec<f64>>> {
        let mut rng = StdRng::seed_from_u64(seed);
        (0..n)
            .map(|k| {
                // Starts spread over the sphere (Fibonacci points, jittered):
                // 10 traces in random directions can leave a hemisphere unseen,
                // and no feature learner can rank states where it saw none.
                let z = 1.0 - (2 * k + 1) as f64 / n as f64;
                let phi = k as f64 * std::f64::consts::PI * (3.0 - 5f64.sqrt());
                let rz = (1.0 - z * z).sqrt();
                let jitter = unit(&mut rng);
                let v = [0, 1, 2].map(|a| [rz * phi.cos(), rz * phi.sin(), z][a] + 0.25 * jitter[a]);
                let norm = v.iter().map(|x| x * x).sum::<f64>().sqrt();
                let d = v.map(|x| x / norm);
                let r0 = rng.random_range(0.9..1.1);
                let mut p = [0.0; 3];
                for k in 0..3 {
                    p[k] = CENTRE[k] + r0 * d[k];
                }
                let mut trace = vec![planted_state(&mut rng, p, noise_dims)];
                while trace.len() < len {
                    let r = g(&p);
                    let side = unit(&mut rng);
                    let mut next = [0.0; 3];
                    for k in 0..3 {
                        next[k] = p[k] - 0.07 * (p[k] - CENTRE[k]) / r + 0.02 * side[k];
                    }
                    if g(&next) < r {
                        p = next;
                        trace.push(planted_state(&mut rng, p, noise_dims));
                    }
                }
                trace
            })
            .collect()
    }

    fn small_opts(seed: u64) -> TrainOptions {
        TrainOptions {
            hidden: vec![32, 32],
            seed,
            ..TrainOptions::default()
        }
    }

    #[test]
    fn defaults_follow_ferl() {
        let o = TrainOptions::default();
        assert_eq!(o.hidden, vec![64, 64]);
        assert_eq!((o.epochs, o.batch_size, o.seed), (100, 32, 0));
        assert_eq!((o.learning_rate, o.weight_decay), (1e-3, 1e-3));
        assert!(o.equal_ends);
    }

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
    fn learns_a_planted_distance_ranking() {
        let traces = planted_traces(10, 12, 2, 1);
        let (mlp, report) = train_feature(&traces, &small_opts(0), None).unwrap();
        assert_eq!(report.pairs, 10 * 66 + 2 * 45);
        assert_eq!(report.epochs, 100);
        // Held out: points at distance 0.1 .. 1.0 in random directions, fresh noise.
        let mut rng = StdRng::seed_from_u64(99);
        let held: Vec<Vec<f64>> = (0..300)
            .map(|_| {
                let d = unit(&mut rng);
                let r = rng.random_range(0.1..1.0);
                let p = [0, 1, 2].map(|k| CENTRE[k] + r * d[k]);
                planted_state(&mut rng, p, 2)
            })
            .collect();
        let truth: Vec<f64> = held.iter().map(|s| g(s)).collect();
        let learned: Vec<f64> = held.iter().map(|s| mlp.raw(s)).collect();
        let rho = spearman(&learned, &truth);
        eprintln!(
            "planted Spearman rho = {rho:.4}, losses {:?} .. {:?}",
            report.losses[0], report.losses[99]
        );
        assert!(rho >= 0.9, "Spearman {rho}");
    }

    #[test]
    fn inputs_constant_in_training_are_not_read() {
        // Two distractor coordinates, the last held at 0.7 in every state (an
        // object that never moved): moving it afterwards must not change the
        // learned value, while the distance coordinates still do.
        let mut traces = planted_traces(6, 8, 2, 3);
        for s in traces.iter_mut().flatten() {
            s[4] = 0.7;
        }
        let (mlp, _) = train_feature(&traces, &small_opts(1), None).unwrap();
        let s = traces[0][3].clone();
        let mut moved = s.clone();
        moved[4] = -2.0;
        assert_eq!(mlp.raw(&s), mlp.raw(&moved));
        let mut shifted = s.clone();
        shifted[0] += 0.3;
        assert_ne!(mlp.raw(&s), mlp.raw(&shifted));
    }

    #[test]
    fn unread_parts_do_not_change_the_value() {
        // A 15-D task state (one object) whose first 3 coordinates carry the
        // planted distance: with rotation and objects left out, changing them
        // leaves the value alone.
        let traces: Vec<Vec<Vec<f64>>> = planted_traces(6, 8, 12, 5);
        let opts = TrainOptions {
            inputs: StateParts {
                position: true,
                rotation: false,
                objects: false,
            },
            ..small_opts(2)
        };
        let (mlp, _) = train_feature(&traces, &opts, None).unwrap();
        let s = traces[1][2].clone();
        let mut other = s.clone();
        for v in &mut other[3..] {
            *v += 0.5;
        }
        assert_eq!(mlp.raw(&s), mlp.raw(&other));
        let none = TrainOptions {
            inputs: StateParts {
                position: false,
                rotation: false,
                objects: true,
            },
            ..small_opts(2)
        };
        let mut fixed = traces.clone();
        for st in fixed.iter_mut().flatten() {
            for v in &mut st[12..] {
                *v = 0.25;
            }
        }
        match train_feature(&fixed, &none, None) {
            Err(Error::Value { arg: "inputs", .. }) => {}
            other => panic!("expected an inputs error, got {other:?}"),
        }
    }

    #[test]
    fn normalised_to_the_training_states() {
        let traces = planted_traces(4, 6, 1, 2);
        let opts = TrainOptions {
            epochs: 3,
            ..small_opts(1)
        };
        let (mlp, _) = train_feature(&traces, &opts, None).unwrap();
        let mut ws = mlp.new_workspace();
        let mut grad = vec![0.0; 4];
        let values: Vec<f64> = traces
            .iter()
            .flatten()
            .map(|s| mlp.value_and_grad(s, &mut grad, &mut ws))
            .collect();
        let lo = values.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = values.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert!(lo.abs() < 1e-12 && (hi - 1.0).abs() < 1e-12, "{lo} {hi}");
        assert_eq!(mlp.leaky_slope, LEAKY_SLOPE);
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

    #[test]
    fn deterministic_for_a_seed() {
        let traces = planted_traces(3, 8, 1, 4);
        let opts = TrainOptions {
            epochs: 5,
            ..small_opts(7)
        };
        let a = train_feature(&traces, &opts, None).unwrap();
        let b = train_feature(&traces, &opts, None).unwrap();
        assert_eq!(a, b);
        let c = train_feature(
            &traces,
            &TrainOptions {
                seed: 8,
                ..opts.clone()
            },
            None,
        )
        .unwrap();
        assert_ne!(a.0, c.0);
        assert_ne!(a.1.losses, c.1.losses);
    }

    #[test]
    fn loss_decreases_and_progress_is_called_per_epoch() {
        let traces = planted_traces(6, 10, 1, 6);
        let opts = TrainOptions {
            epochs: 40,
            ..small_opts(2)
        };
        let mut seen: Vec<(usize, f64)> = Vec::new();
        let mut cb = |e: usize, l: f64| seen.push((e, l));
        let (_, report) = train_feature(&traces, &opts, Some(&mut cb)).unwrap();
        assert_eq!(seen.len(), 40);
        assert_eq!(
            seen.iter().map(|p| p.0).collect::<Vec<_>>(),
            (1..=40).collect::<Vec<_>>()
        );
        assert_eq!(seen.iter().map(|p| p.1).collect::<Vec<_>>(), report.losses);
        let l = &report.losses;
        assert!(l[39] < 0.6 * l[0], "{} -> {}", l[0], l[39]);
        // Mostly downhill: every 10-epoch mean below the previous one.
        let means: Vec<f64> = l.chunks(10).map(|c| c.iter().sum::<f64>() / 10.0).collect();
        assert!(means.windows(2).all(|w| w[1] < w[0]), "{means:?}");
        // Without the equivalence pairs the loss can approach 0.
        let (_, r2) = train_feature(
            &traces,
            &TrainOptions {
                equal_ends: false,
                ..opts.clone()
            },
            None,
        )
        .unwrap();
        assert_eq!(r2.pairs, 6 * 45);
        assert!(r2.losses[39] < r2.losses[0]);
    }

    #[test]
    fn a_callback_can_stop_training() {
        let traces = planted_traces(3, 5, 0, 3);
        let mut calls = 0;
        let (mlp, report) = train_feature_until(&traces, &small_opts(0), &mut |e, _| {
            calls += 1;
            e < 4
        })
        .unwrap();
        assert_eq!((calls, report.epochs, report.losses.len()), (4, 4, 4));
        assert!(mlp.out_hi > mlp.out_lo);
    }

    #[test]
    fn errors_name_the_problem() {
        let ok = planted_traces(2, 3, 0, 1);
        let opts = TrainOptions::default();
        let err = |t: &[Vec<Vec<f64>>], o: &TrainOptions| train_feature(t, o, None).unwrap_err();
        assert!(matches!(err(&[], &opts), Error::Value { arg: "traces", .. }));
        assert!(matches!(
            err(&[vec![vec![1.0]], vec![vec![2.0]]], &opts),
            Error::Value { arg: "traces", .. }
        ));
        let mut empty = ok.clone();
        empty.push(vec![]);
        assert!(matches!(err(&empty, &opts), Error::Value { arg: "traces", .. }));
        let mut ragged = ok.clone();
        ragged[1][2].push(0.0);
        assert!(matches!(err(&ragged, &opts), Error::Shape { arg: "traces", .. }));
        assert!(matches!(
            err(&[vec![vec![], vec![]]], &opts),
            Error::Shape { arg: "traces", .. }
        ));
        let mut nan = ok.clone();
        nan[0][1][0] = f64::NAN;
        assert!(matches!(err(&nan, &opts), Error::NonFinite { arg: "traces" }));
        let bad = |f: fn(&mut TrainOptions)| {
            let mut o = TrainOptions::default();
            f(&mut o);
            match err(&ok, &o) {
                Error::Value { arg, .. } => arg,
                e => panic!("unexpected {e:?}"),
            }
        };
        assert_eq!(bad(|o| o.hidden = vec![8, 0]), "hidden");
        assert_eq!(bad(|o| o.epochs = 0), "epochs");
        assert_eq!(bad(|o| o.batch_size = 0), "batch_size");
        assert_eq!(bad(|o| o.learning_rate = 0.0), "learning_rate");
        assert_eq!(bad(|o| o.learning_rate = f64::NAN), "learning_rate");
        assert_eq!(bad(|o| o.weight_decay = -1e-3), "weight_decay");
        assert_eq!(bad(|o| o.weight_decay = f64::INFINITY), "weight_decay");
        // A trace that does not change the state leaves nothing to learn.
        let still = vec![vec![vec![0.5, 0.5]; 3]];
        assert!(matches!(err(&still, &opts), Error::Value { arg: "traces", .. }));
        // Single-state traces are fine next to a longer one; an empty hidden
        // list is a linear feature.
        let mut mixed = ok.clone();
        mixed.push(vec![ok[0][0].clone()]);
        let linear = TrainOptions {
            hidden: vec![],
            epochs: 2,
            ..TrainOptions::default()
        };
        let (mlp, report) = train_feature(&mixed, &linear, None).unwrap();
        assert_eq!(mlp.layers().count(), 1);
        assert_eq!(report.pairs, 3 + 3 + 2 * 3);
    }

    #[test]
    fn raw_states_are_what_a_feature_set_reads() {
        let robot = panda();
        let objects = [[0.45, 0.1, 0.2], [0.3, -0.3, 0.1]];
        let dof = robot.dof();
        let qs: Vec<Vec<f64>> = (0..12)
            .map(|k| {
                let mut q = PANDA_HOME.to_vec();
                q[0] += 0.08 * k as f64;
                q[3] += 0.03 * k as f64;
                q[5] -= 0.02 * k as f64;
                q
            })
            .collect();
        let states = raw_states(&robot, &qs, &objects).unwrap();
        assert_eq!(states.len(), 12);
        let pose = robot.ee_pose(&qs[3]).unwrap();
        let rot = pose.rotation.to_rotation_matrix();
        let s = &states[3];
        assert_eq!(s.len(), raw_state_dim(2));
        assert_eq!(&s[..3], pose.translation.vector.as_slice());
        assert_eq!(s[3 + 1], rot[(0, 1)]);
        assert_eq!(s[3 + 5], rot[(1, 2)]);
        assert_eq!(&s[12..], &[0.45, 0.1, 0.2, 0.3, -0.3, 0.1]);

        // Train on two traces (one reversed) so the feature is not trivial, then
        // the FeatureSet's learned value at q (a 2-waypoint trajectory q, q
        // counts it twice) equals the network on raw_states(q).
        let traces = vec![states[..6].to_vec(), states[6..].iter().rev().cloned().collect()];
        let opts = TrainOptions {
            epochs: 5,
            ..small_opts(0)
        };
        let (mlp, _) = train_feature(&traces, &opts, None).unwrap();
        let fs = FeatureSet::new(
            robot.clone(),
            vec![
                Feature::height("h", 0.0, 1.0),
                Feature::learned("learned", mlp.clone()),
            ],
            vec![("laptop".into(), objects[0]), ("vase".into(), objects[1])],
        )
        .unwrap();
        let mut ws = mlp.new_workspace();
        let mut grad = vec![0.0; s.len()];
        let mut distinct = 0;
        for (q, st) in qs.iter().zip(&states) {
            let xi = Trajectory::new(2, dof, [q.as_slice(), q.as_slice()].concat()).unwrap();
            let phi = fs.phi(&xi).unwrap();
            let want = mlp.value_and_grad(st, &mut grad, &mut ws);
            assert!((phi[1] / 2.0 - want).abs() < 1e-14, "{} vs {want}", phi[1] / 2.0);
            if want > 0.0 && want < 1.0 {
                distinct += 1;
            }
        }
        assert!(distinct >= 6);

        assert!(matches!(
            raw_states(&robot, &[vec![0.0; 6]], &objects),
            Err(Error::Shape { arg: "qs", .. })
        ));
        assert!(matches!(
            raw_states(&robot, &[vec![f64::NAN; 7]], &objects),
            Err(Error::NonFinite { arg: "qs" })
        ));
        assert!(matches!(
            raw_states(&robot, &qs, &[[0.0, f64::INFINITY, 0.0]]),
            Err(Error::NonFinite { arg: "objects" })
        ));
        assert!(matches!(
            raw_states(&robot, &qs, &[[0.0, 2e3, 0.0]]),
            Err(Error::Value { arg: "objects", .. })
        ));
        assert_eq!(raw_states(&robot, &[], &objects).unwrap().len(), 0);
    }
}
