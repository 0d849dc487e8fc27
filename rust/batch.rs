//! Many corrections at once, spread over a rayon thread pool.
//!
//! Each entry point takes a slice of independent items and returns one result
//! per item, in the items' order. Every item is solved exactly as its
//! one-by-one function would solve it (same code, same inputs, its own
//! [`crate::features::Workspace`]: each [`CorrectionProblem`] makes one), so a
//! batch result is bitwise equal to the serial one whatever the number of
//! threads.
//!
//! Two levels of error: the outer `Result` is the batch's own (an invalid
//! thread count, invalid confidence options, a pool that could not be
//! started), the inner one is each item's, so one bad item never hides the
//! answers of the others.
//!
//! `threads = None` runs on rayon's global pool; an explicit count runs on a
//! pool of that size started at its first use and kept for later calls.
//!
//! [`CorrectionProblem`]: crate::correction::CorrectionProblem

use crate::confidence::{confidence, Confidence, ConfidenceOptions};
use crate::correction::{explain_push, optimal_correction, Correction, CorrectionOptions};
use crate::deformation::Deformation;
use crate::diagnosis::{diagnose, Diagnosis, DiagnosisOptions};
use crate::error::{Error, Result};
use crate::features::FeatureSet;
use crate::interrupt;
use crate::limits::{at_most, MAX_BATCH_ITEMS, MAX_THREADS};
use crate::trajectory::Trajectory;
use nalgebra::Vector3;
use rayon::prelude::*;
use std::sync::{Arc, Mutex, OnceLock};

/// One u* problem: the base trajectory, the target Phi_S values and the
/// correction index.
pub type CorrectionItem = (Trajectory, Vec<f64>, usize);

/// One push to explain: xi_R, u_H and the correction index.
pub type DetectionItem = (Trajectory, Vec<f64>, usize);

/// One push to diagnose: xi_R, u_H, the correction index and Delta
/// (training minus current object position).
pub type DiagnosisItem = (Trajectory, Vec<f64>, usize, Vector3<f64>);

/// The result of one detection: u* over all features, and beta-hat when u*
/// converged (`None` otherwise: an unsolved u* is no explanation, and
/// `corrigible.loop.Learner.detect` then counts beta-hat as 0).
pub type Detection = (Correction, Option<Confidence>);

/// Pools kept alive between calls hold at most this many threads in all;
/// others get a pool for the one call (so odd sizes cannot pile up idle
/// threads).
const CACHED_THREADS: usize = 64;

/// Pools already started, by thread count: starting one costs about 70 us
/// and 24-40 allocations, which a batch of small solves should not pay.
static POOLS: OnceLock<Mutex<Vec<CachedPool>>> = OnceLock::new();

/// A pool and its number of threads.
type CachedPool = (usize, Arc<rayon::ThreadPool>);

fn build_pool(threads: usize) -> Result<rayon::ThreadPool> {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .thread_name(|i| format!("corrigible-batch-{i}"))
        .build()
        .map_err(|e| Error::Value {
            arg: "threads",
            problem: format!("could not start a pool of {threads} threads: {e}"),
        })
}

/// The pool of `threads` workers, started once per thread count and then
/// reused; `None` is rayon's global pool (one worker per core, or
/// `RAYON_NUM_THREADS`).
fn pool(threads: Option<usize>) -> Result<Option<Arc<rayon::ThreadPool>>> {
    let Some(threads) = threads else {
        return Ok(None);
    };
    if threads == 0 {
        return Err(Error::Value {
            arg: "threads",
            problem: "must be at least 1 (or None for all cores)".into(),
        });
    }
    at_most("threads", threads, MAX_THREADS)?;
    let mut pools = POOLS
        .get_or_init(Default::default)
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner());
    if let Some((_, p)) = pools.iter().find(|(n, _)| *n == threads) {
        return Ok(Some(Arc::clone(p)));
    }
    let p = Arc::new(build_pool(threads)?);
    if pools.iter().map(|(n, _)| n).sum::<usize>() + threads <= CACHED_THREADS {
        pools.push((threads, Arc::clone(&p)));
    }
    Ok(Some(p))
}

/// `f` over every item on a pool of `threads` workers, results in item order.
fn run<I, T, F>(items: &[I], threads: Option<usize>, f: F) -> Result<Vec<Result<T>>>
where
    I: Sync,
    T: Send,
    F: Fn(&I) -> Result<T> + Sync,
{
    at_most("number of items", items.len(), MAX_BATCH_ITEMS)?;
    // Without a pool of its own the work runs on the global pool (or, when
    // called from inside a rayon pool, on that one).
    // Each item runs under the caller's stop flag, whichever worker runs it.
    let flag = interrupt::current();
    let work = || {
        items
            .par_iter()
            .map(|item| {
                interrupt::with_flag(flag.clone(), || {
                    interrupt::check()?;
                    f(item)
                })
            })
            .collect()
    };
    Ok(match pool(threads)? {
        Some(p) => p.install(work),
        None => work(),
    })
}

/// [`optimal_correction`] of every problem, all with the same feature subset,
/// deformation and options, on `threads` workers (`None`: all cores).
///
/// # Errors
/// The outer error for `threads == Some(0)` or a pool that cannot start; each
/// item's own error is that of [`optimal_correction`].
pub fn optimal_corrections(
    fs: &FeatureSet,
    problems: &[CorrectionItem],
    deformation: &Deformation,
    subset: &[usize],
    opts: &CorrectionOptions,
    threads: Option<usize>,
) -> Result<Vec<Result<Correction>>> {
    run(problems, threads, |(xi, target, index)| {
        optimal_correction(fs, xi, target, deformation, *index, subset, opts)
    })
}

/// One detection: u* by [`explain_push`] and beta-hat from u_H and u* when u*
/// converged.
fn detection(
    fs: &FeatureSet,
    (xi_r, u_h, index): &DetectionItem,
    deformation: &Deformation,
    conf: &ConfidenceOptions,
    corr: &CorrectionOptions,
    feature_tolerance: f64,
) -> Result<Detection> {
    let u_star = explain_push(fs, xi_r, u_h, deformation, *index, feature_tolerance, corr)?.u_star;
    let beta = if u_star.converged() {
        Some(confidence(u_h, &u_star.u, conf)?)
    } else {
        None
    };
    Ok((u_star, beta))
}

/// The detection step of Algorithm 1 for every push, exactly as
/// `corrigible.loop.Learner.detect` does it ([`explain_push`] with
/// `feature_tolerance`, then beta-hat, eq. 12, when u* converged), on
/// `threads` workers (`None`: all cores).
///
/// # Errors
/// The outer error for `threads == Some(0)`, invalid confidence options or a
/// pool that cannot start; each item's own error is that of
/// [`explain_push`] or [`confidence`] (a zero push, for one).
pub fn detections(
    fs: &FeatureSet,
    items: &[DetectionItem],
    deformation: &Deformation,
    conf: &ConfidenceOptions,
    corr: &CorrectionOptions,
    feature_tolerance: f64,
    threads: Option<usize>,
) -> Result<Vec<Result<Detection>>> {
    // The options are the batch's: check them once (with a valid pair of
    // vectors) rather than only in items whose u* happened to converge.
    confidence(&[1.0], &[0.0], conf)?;
    run(items, threads, |item| {
        detection(fs, item, deformation, conf, corr, feature_tolerance)
    })
}

/// [`diagnose`] of every push, each with its own Delta, on `threads` workers
/// (`None`: all cores).
///
/// # Errors
/// The outer error for `threads == Some(0)` or a pool that cannot start; each
/// item's own error is that of [`diagnose`].
pub fn diagnoses(
    fs: &FeatureSet,
    items: &[DiagnosisItem],
    deformation: &Deformation,
    opts: &DiagnosisOptions,
    threads: Option<usize>,
) -> Result<Vec<Result<Diagnosis>>> {
    run(items, threads, |(xi_r, u_h, index, delta)| {
        diagnose(fs, xi_r, u_h, deformation, *index, delta, opts)
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::correction::Status;
    use crate::test_support::{crossing_scene, lcg};

    const T: usize = 20;

    /// `n` random pushes at indices 3..=9 of the crossing scene's trajectory.
    fn pushes(xi: &Trajectory, n: usize) -> Vec<DetectionItem> {
        let mut seed = 7;
        (0..n)
            .map(|_| {
                let u: Vec<f64> = (0..xi.dof()).map(|_| 4.0 * lcg(&mut seed) - 2.0).collect();
                let index = 3 + (7.0 * lcg(&mut seed)) as usize;
                (xi.clone(), u, index)
            })
            .collect()
    }

    fn same(a: &Correction, b: &Correction) {
        assert_eq!(a.status, b.status);
        assert_eq!(a.iterations, b.iterations);
        assert_eq!(a.u, b.u);
        assert_eq!(a.residual.to_bits(), b.residual.to_bits());
    }

    #[test]
    fn optimal_corrections_equal_the_serial_solves() {
        let (fs, xi) = crossing_scene(vec![], vec![]);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let subset = [0usize, 1];
        let problems: Vec<CorrectionItem> = pushes(&xi, 12)
            .into_iter()
            .map(|(xi, u, index)| {
                let target = fs.phi(&d.apply(&xi, &u, index).unwrap()).unwrap();
                (xi, target, index)
            })
            .collect();
        let opts = CorrectionOptions::default();
        for threads in [Some(1), Some(2), None] {
            let got = optimal_corrections(&fs, &problems, &d, &subset, &opts, threads).unwrap();
            assert_eq!(got.len(), problems.len());
            for ((xi, target, index), c) in problems.iter().zip(&got) {
                let serial = optimal_correction(&fs, xi, target, &d, *index, &subset, &opts).unwrap();
                same(c.as_ref().unwrap(), &serial);
            }
        }
    }

    #[test]
    fn pools_are_started_once_per_thread_count() {
        let a = pool(Some(2)).unwrap().unwrap();
        let b = pool(Some(2)).unwrap().unwrap();
        assert!(Arc::ptr_eq(&a, &b));
        assert_eq!(a.current_num_threads(), 2);
        assert_eq!(pool(Some(1)).unwrap().unwrap().current_num_threads(), 1);
        assert!(pool(None).unwrap().is_none(), "None is the global pool");
    }

    #[test]
    fn an_item_error_stays_with_its_item() {
        let (fs, xi) = crossing_scene(vec![], vec![]);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let phi = fs.phi(&xi).unwrap();
        let problems = vec![
            (xi.clone(), phi.clone(), 6),
            (xi.clone(), phi.clone(), 19), // past the deformation's last index
            (xi.clone(), vec![phi[0]], 6), // one target for two features
        ];
        let got = optimal_corrections(
            &fs,
            &problems,
            &d,
            &[0, 1],
            &CorrectionOptions::default(),
            Some(2),
        )
        .unwrap();
        assert_eq!(got[0].as_ref().unwrap().status, Status::Converged);
        assert!(got[1].is_err());
        assert!(matches!(got[2], Err(Error::Shape { arg: "target", .. })));
    }

    #[test]
    fn zero_threads_and_bad_confidence_options_are_batch_errors() {
        let (fs, xi) = crossing_scene(vec![], vec![]);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let problems = vec![(xi.clone(), fs.phi(&xi).unwrap(), 6)];
        let o = CorrectionOptions::default();
        assert!(matches!(
            optimal_corrections(&fs, &problems, &d, &[0, 1], &o, Some(0)),
            Err(Error::Value { arg: "threads", .. })
        ));
        let bad = ConfidenceOptions {
            lambda: -1.0,
            ..Default::default()
        };
        assert!(matches!(
            detections(&fs, &pushes(&xi, 2), &d, &bad, &o, 1e-3, None),
            Err(Error::Value { arg: "lambda", .. })
        ));
        assert!(optimal_corrections(&fs, &[], &d, &[0], &o, Some(1))
            .unwrap()
            .is_empty());
    }

    #[test]
    fn detections_equal_the_serial_steps() {
        let (fs, xi) = crossing_scene(vec![], vec![]);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let mut items = pushes(&xi, 10);
        items.push((xi.clone(), vec![0.0; 7], 6)); // a zero push: confidence refuses it
        let conf = ConfidenceOptions::default();
        let corr = CorrectionOptions::default();
        for threads in [Some(1), Some(2)] {
            let got = detections(&fs, &items, &d, &conf, &corr, 1e-3, threads).unwrap();
            for (item, r) in items.iter().zip(&got) {
                match (detection(&fs, item, &d, &conf, &corr, 1e-3), r) {
                    (Ok((c, b)), Ok((cb, bb))) => {
                        same(cb, &c);
                        assert_eq!(b, *bb);
                        assert_eq!(bb.is_some(), cb.converged());
                    }
                    (Err(e), Err(eb)) => assert_eq!(&e, eb),
                    (s, b) => panic!("serial {s:?} vs batch {b:?}"),
                }
            }
            assert!(matches!(got.last(), Some(Err(Error::Value { arg: "u_h", .. }))));
            assert!(
                got[..10]
                    .iter()
                    .filter(|r| r.as_ref().unwrap().1.is_some())
                    .count()
                    >= 5
            );
        }
    }

    #[test]
    fn diagnoses_equal_the_serial_ones() {
        let (fs, xi) = crossing_scene(vec![], vec![]);
        let d = Deformation::windowed(T, 0.05, 5).unwrap();
        let mut seed = 11;
        let items: Vec<DiagnosisItem> = pushes(&xi, 6)
            .into_iter()
            .map(|(xi, u, index)| {
                let delta = Vector3::from_fn(|_, _| 0.1 * lcg(&mut seed) - 0.05);
                (xi, u, index, delta)
            })
            .collect();
        let opts = DiagnosisOptions::default();
        for threads in [Some(1), Some(2)] {
            let got = diagnoses(&fs, &items, &d, &opts, threads).unwrap();
            for ((xi, u, index, delta), r) in items.iter().zip(got) {
                let serial = diagnose(&fs, xi, u, &d, *index, delta, &opts).unwrap();
                let batch = r.unwrap();
                assert_eq!(batch.xi_r_shifted, serial.xi_r_shifted);
                assert_eq!(batch.xi_h_shifted, serial.xi_h_shifted);
                assert_eq!(batch.unreachable_h, serial.unreachable_h);
                for (a, b) in batch.features.iter().zip(&serial.features) {
                    same(&a.u_star, &b.u_star);
                    assert_eq!(a.beta.to_bits(), b.beta.to_bits());
                    assert_eq!(a.beta_kind, b.beta_kind);
                }
            }
        }
    }
}
