//! Upper bounds on every size that comes from outside (a caller, a scenario,
//! a URDF, a learner file). Each is checked before anything is allocated, so
//! an absurd number is a clear `Error::Value`, never an overflowed product, an
//! allocation that aborts the process or a call that runs for hours.
//!
//! The bounds are far above what the method needs (the paper's trajectories
//! have tens of waypoints, its networks two layers of 64) and low enough that
//! the largest allowed problem still fits in memory and answers Ctrl-C.

use crate::error::{Error, Result};

/// Waypoints of a trajectory (T), of a plan, or of a deformation.
pub const MAX_WAYPOINTS: usize = 10_000;
/// Joints of a robot (its degrees of freedom).
pub const MAX_JOINTS: usize = 64;
/// Features in one feature set.
pub const MAX_FEATURES: usize = 256;
/// Objects in one scene.
pub const MAX_OBJECTS: usize = 1_000;
/// Items (pushes or problems) in one batch call.
pub const MAX_BATCH_ITEMS: usize = 1_000_000;
/// Worker threads of a batch call.
pub const MAX_THREADS: usize = 256;
/// Iterations of any iterative solver (IK, u*, the planner, the human model).
pub const MAX_ITERATIONS: usize = 1_000_000;
/// Width of one hidden layer of a learned feature's network.
pub const MAX_HIDDEN_WIDTH: usize = 4_096;
/// Hidden layers of a learned feature's network.
pub const MAX_HIDDEN_LAYERS: usize = 16;
/// Weights of a learned feature's network (80 MB of f64).
pub const MAX_NETWORK_WEIGHTS: usize = 10_000_000;
/// Training epochs.
pub const MAX_EPOCHS: usize = 1_000_000;
/// Minibatch size in training.
pub const MAX_TRAINING_BATCH: usize = 1_000_000;
/// Ranked pairs of states in training (every pair within a trace, and the
/// ends across traces): 240 MB of pairs.
pub const MAX_TRAINING_PAIRS: usize = 10_000_000;
/// Realigned (shifted) features wrapped inside one another in a description.
pub const MAX_FEATURE_NESTING: usize = 64;
/// Bytes of a URDF document.
pub const MAX_URDF_BYTES: usize = 16 << 20;
/// Element nesting depth of a URDF document (real ones nest 4-5 deep).
pub const MAX_URDF_DEPTH: usize = 64;
/// Values in one array argument (a trajectory, a batch of them): 400 MB of f64.
pub const MAX_ARRAY_VALUES: usize = 50_000_000;

/// Magnitude of a weight (theta, a gain), a cost scale (smoothness, the
/// human's effort), a network weight, or a push bound in Nm. Beyond it the
/// products of a cost overflow to inf and their differences to NaN.
pub const MAX_MAGNITUDE: f64 = 1e6;

/// Fail with `Error::NonFinite` or `Error::Value` unless every value is finite
/// and within +-`MAX_MAGNITUDE`.
pub fn check_magnitude(arg: &'static str, values: &[f64]) -> Result<()> {
    crate::error::check_finite(arg, values)?;
    match values.iter().find(|v| v.abs() > MAX_MAGNITUDE) {
        None => Ok(()),
        Some(v) => Err(Error::Value {
            arg,
            problem: format!("{v:e} is beyond +-{MAX_MAGNITUDE:e}"),
        }),
    }
}

/// Fail with `Error::Value` if `value` exceeds `max`.
pub fn at_most(arg: &'static str, value: usize, max: usize) -> Result<()> {
    if value <= max {
        Ok(())
    } else {
        Err(Error::Value {
            arg,
            problem: format!("must be at most {max}, got {value}"),
        })
    }
}

/// The product of `sizes`, or `Error::Value` naming `arg` when it exceeds
/// `max` (or would overflow usize).
pub fn product_at_most(arg: &'static str, sizes: &[usize], max: usize) -> Result<usize> {
    let mut p: usize = 1;
    for s in sizes {
        p = p
            .checked_mul(*s)
            .filter(|p| *p <= max)
            .ok_or_else(|| Error::Value {
                arg,
                problem: format!("{sizes:?} holds more than {max} values"),
            })?;
    }
    Ok(p)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn products_that_wrap_are_refused() {
        assert_eq!(product_at_most("a", &[3, 4], 12), Ok(12));
        assert!(product_at_most("a", &[3, 5], 12).is_err());
        assert!(product_at_most("a", &[usize::MAX / 2, 4], usize::MAX).is_err());
        assert!(product_at_most("a", &[1 << 62, 1 << 62], usize::MAX).is_err());
        assert!(at_most("a", 5, 5).is_ok());
        assert!(at_most("a", 6, 5).is_err());
    }
}
