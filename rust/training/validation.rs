//! FERL training's input checks (options, traces, problem size) and the
//! standardisation of the raw states.

use super::*;
use crate::error::{check_finite, Error, Num, Result};
use crate::limits::{
    at_most, product_at_most, MAX_ARRAY_VALUES, MAX_EPOCHS, MAX_HIDDEN_LAYERS, MAX_HIDDEN_WIDTH,
    MAX_NETWORK_WEIGHTS, MAX_TRAINING_BATCH, MAX_TRAINING_PAIRS,
};

pub(super) fn validate_options(opts: &TrainOptions) -> Result<()> {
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
pub(super) fn validate_traces(traces: &[Vec<Vec<f64>>]) -> Result<(usize, Vec<std::ops::Range<usize>>)> {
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
pub(super) fn check_problem_size(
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
pub(super) fn standardisation(states: &[&[f64]], dim: usize) -> (Vec<f64>, Vec<f64>, Vec<bool>) {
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::training::tests::*;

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
}
