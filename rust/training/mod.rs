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
//! Finally the output is normalised ([`Mlp::set_normalization`]) so that, like
//! every feature of the crate, larger means "more of it". With FERL's softplus
//! head (the default) the feature is softplus(raw) divided by its largest
//! value on the training states: 1 at the highest, positive everywhere, and
//! fading smoothly to 0 beyond the lowest, where the plan usually passes (a
//! trace ends where the feature has fallen to a few percent of its top), with
//! the network's gradient still there. With a linear head, min-max over the
//! training states: the highest gets 1, the lowest 0, and the value is
//! clamped to [0, 1], so beyond the traces it is 0 with no gradient at all.
//! On 150 generated dev scenes with learned features the softplus head took
//! the right verdicts from 48 to 70 (see the README).

mod network;
mod pairs;
mod validation;

use network::{batch_loss_and_grad, Adam, Params, Scratch};
use pairs::{build_pairs, Pair};
use validation::{check_problem_size, standardisation, validate_options, validate_traces};

use crate::error::{check_finite, check_len, Error, Result};
use crate::features::raw_state_dim;
use crate::interrupt;
use crate::kinematics::Robot;
use crate::mlp::Mlp;
use crate::rng::SplitMix64;
use nalgebra::DMatrix;

/// Hyperparameters of [`train_feature`]. The defaults follow FERL (Adam, lr
/// 1e-3, weight decay 1e-3, batch 32, 100 epochs, equivalence pairs on, a
/// softplus output unit) with two hidden layers of 64 instead of FERL's three
/// of 128.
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
    /// FERL's softplus output unit instead of a linear one. The feature is
    /// then `softplus(raw) / max over the training states`: no clamp, so it
    /// fades smoothly beyond the traces and keeps a gradient there.
    pub softplus: bool,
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
            softplus: true,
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
    let mut start = Mlp::random(&sizes, opts.seed);
    start.softplus = opts.softplus;
    let mut params = Params::from_mlp(&start);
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
        let r = mlp.activate(mlp.raw(s));
        lo = lo.min(r);
        hi = hi.max(r);
    }
    if mlp.softplus {
        // Softplus is positive: 0 stays 0, so the feature fades to 0 away
        // from the traces instead of below it.
        lo = 0.0;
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{Feature, FeatureSet};
    use crate::test_support::{panda, PANDA_HOME};
    use crate::trajectory::Trajectory;
    use rand::rngs::StdRng;
    use rand::{Rng, SeedableRng};

    /// Spearman's rho: Pearson correlation of the ranks (ties get their mean rank).
    pub(super) fn spearman(a: &[f64], b: &[f64]) -> f64 {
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
    pub(super) const CENTRE: [f64; 3] = [0.3, -0.2, 0.5];

    pub(super) fn g(s: &[f64]) -> f64 {
        (0..3).map(|k| (s[k] - CENTRE[k]).powi(2)).sum::<f64>().sqrt()
    }

    pub(super) fn unit(rng: &mut StdRng) -> [f64; 3] {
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

    pub(super) fn planted_state(rng: &mut StdRng, p: [f64; 3], noise_dims: usize) -> Vec<f64> {
        let mut s = p.to_vec();
        s.extend((0..noise_dims).map(|_| rng.random_range(-1.0..1.0)));
        s
    }

    pub(super) fn planted_traces(n: usize, len: usize, noise_dims: usize, seed: u64) -> Vec<Vec<Vec<f64>>> {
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

    pub(super) fn small_opts(seed: u64) -> TrainOptions {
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
        assert!(o.equal_ends && o.softplus);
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
            softplus: false,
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
        assert_eq!(mlp.leaky_slope, network::LEAKY_SLOPE);
    }

    #[test]
    fn a_softplus_head_keeps_0_and_a_gradient_beyond_the_traces() {
        // Traces walk in from g ~ 1 towards the centre.
        let traces = planted_traces(10, 12, 2, 4);
        let opts = TrainOptions {
            softplus: true,
            ..small_opts(3)
        };
        let (mlp, _) = train_feature(&traces, &opts, None).unwrap();
        assert!(mlp.softplus && mlp.out_lo == 0.0);
        let mut ws = mlp.new_workspace();
        let mut grad = vec![0.0; traces[0][0].len()];
        let on_traces: Vec<f64> = traces
            .iter()
            .flatten()
            .map(|s| mlp.value_and_grad(s, &mut grad, &mut ws))
            .collect();
        let hi = on_traces.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        assert!((hi - 1.0).abs() < 1e-12 && on_traces.iter().all(|v| *v > 0.0));
        // The feature is the distance g. Twice as far out as any trace
        // started (g = 2, the traces' top is g ~ 1): no clamp at 1, and a
        // gradient pointing on outwards. At the centre, closer in than any
        // trace ended, the value stays above 0 (what it is there the traces
        // do not say).
        let mut rng = StdRng::seed_from_u64(5);
        let mut outward = 0;
        for _ in 0..50 {
            let d = unit(&mut rng);
            let p = [0, 1, 2].map(|k| CENTRE[k] + 2.0 * d[k]);
            let s = planted_state(&mut rng, p, 2);
            let v = mlp.value_and_grad(&s, &mut grad, &mut ws);
            assert!(v > 1.0, "{v} clamped");
            let norm = grad.iter().map(|x| x * x).sum::<f64>().sqrt();
            let along: f64 = (0..3).map(|k| grad[k] * d[k]).sum::<f64>() / norm;
            outward += usize::from(along > 0.5);
            let p = [0, 1, 2].map(|k| CENTRE[k] + 0.05 * d[k]);
            let v = mlp.value_and_grad(&planted_state(&mut rng, p, 2), &mut grad, &mut ws);
            assert!(v > 0.0, "{v} at the centre");
        }
        assert!(outward >= 45, "{outward} of 50 gradients point outwards");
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
