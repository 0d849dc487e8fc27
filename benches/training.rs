//! Criterion benchmarks of learned-feature training (FERL) and of evaluating
//! the learned network.
//!
//! Run with `cargo bench --bench training`. The traces are synthetic (no
//! URDF needed) but sized like the Python test's: 10 traces of 20 raw states
//! of the Panda with two objects (D = 7 + 12 + 6 = 25), 1900 ordering pairs
//! plus 90 equivalence pairs per epoch.

use corrigible::features::raw_state_dim;
use corrigible::mlp::Mlp;
use corrigible::training::{train_feature, TrainOptions};
use criterion::{criterion_group, criterion_main, Criterion};
use rand::rngs::StdRng;
use rand::{Rng, SeedableRng};
use std::hint::black_box;

const N_TRACES: usize = 10;
const TRACE_LEN: usize = 20;

fn dim() -> usize {
    raw_state_dim(2)
}

/// Random walks in the raw-state space (the values do not change the cost of
/// an epoch, only the sizes do).
fn traces() -> Vec<Vec<Vec<f64>>> {
    let mut rng = StdRng::seed_from_u64(0);
    (0..N_TRACES)
        .map(|_| {
            let mut s: Vec<f64> = (0..dim()).map(|_| rng.random_range(-1.0..1.0)).collect();
            (0..TRACE_LEN)
                .map(|_| {
                    for v in s.iter_mut() {
                        *v += rng.random_range(-0.05..0.05);
                    }
                    s.clone()
                })
                .collect()
        })
        .collect()
}

fn bench_train(c: &mut Criterion) {
    let traces = traces();
    let mut g = c.benchmark_group("train_feature");
    for (label, hidden) in [("64x64", vec![64, 64]), ("128x128x128", vec![128, 128, 128])] {
        let one = TrainOptions {
            hidden: hidden.clone(),
            epochs: 1,
            ..TrainOptions::default()
        };
        g.bench_function(format!("1 epoch, {label}, 10 traces x 20"), |b| {
            b.iter(|| train_feature(black_box(&traces), &one, None).expect("trains"))
        });
    }
    g.sample_size(10);
    let full = TrainOptions::default();
    g.bench_function("100 epochs, 64x64, 10 traces x 20", |b| {
        b.iter(|| train_feature(black_box(&traces), &full, None).expect("trains"))
    });
    g.finish();
}

fn bench_eval(c: &mut Criterion) {
    let mut g = c.benchmark_group("mlp");
    for (label, sizes) in [
        ("18-64-64-1", vec![dim(), 64, 64, 1]),
        ("18-128-128-128-1", vec![dim(), 128, 128, 128, 1]),
    ] {
        let mut mlp = Mlp::random(&sizes, 1);
        mlp.set_normalization(-1e3, 1e3).expect("valid range");
        let x: Vec<f64> = (0..dim()).map(|i| (i as f64 * 0.37).sin()).collect();
        let mut grad = vec![0.0; dim()];
        let mut ws = mlp.new_workspace();
        g.bench_function(format!("value_and_grad {label}"), |b| {
            b.iter(|| mlp.value_and_grad(black_box(&x), &mut grad, &mut ws))
        });
    }
    g.finish();
}

criterion_group!(benches, bench_train, bench_eval);
criterion_main!(benches);
