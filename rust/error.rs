//! One error type for the whole crate. Every fallible public function returns
//! `Result<T>`; the Python layer maps each variant to a documented exception.

use thiserror::Error;

#[derive(Debug, Clone, PartialEq, Error)]
pub enum Error {
    /// The URDF could not be read, parsed, or turned into a serial chain.
    #[error("URDF: {0}")]
    Urdf(String),
    /// A link, joint, object or feature name that does not exist.
    #[error("unknown {kind} '{name}'{hint}")]
    UnknownName {
        kind: &'static str,
        name: String,
        hint: String,
    },
    /// An argument has the wrong length or shape.
    #[error("{arg}: expected {expected}, got {got}")]
    Shape {
        arg: &'static str,
        expected: String,
        got: String,
    },
    /// An argument holds NaN or infinity.
    #[error("{arg}: contains a non-finite value (NaN or infinity)")]
    NonFinite { arg: &'static str },
    /// An argument is outside its allowed range.
    #[error("{arg}: {problem}")]
    Value { arg: &'static str, problem: String },
    /// A field of a plain description (a feature's, see `features::spec`) is
    /// missing, of the wrong type or out of range; `at` is where, e.g.
    /// "feature 'vase'.sigma" or "features[1].sigma".
    #[error("{at}: {problem}")]
    Field { at: String, problem: String },
    /// Inverse kinematics did not reach the target within tolerance.
    #[error("IK: target unreachable ({0})")]
    Unreachable(String),
    /// The caller asked the computation to stop (see `crate::interrupt`).
    #[error("interrupted")]
    Interrupted,
}

pub type Result<T> = std::result::Result<T, Error>;

/// A number as error messages show it: plain when it reads well, in
/// scientific notation when huge or tiny (Rust prints 1e300 with 300 digits).
#[derive(Debug, Clone, Copy)]
pub struct Num(pub f64);

impl std::fmt::Display for Num {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let a = self.0.abs();
        if a.is_finite() && (a >= 1e6 || (a > 0.0 && a < 1e-4)) {
            write!(f, "{:e}", self.0)
        } else {
            write!(f, "{}", self.0)
        }
    }
}

/// Fail with `Error::NonFinite` if any value is NaN or infinite.
pub fn check_finite(arg: &'static str, values: &[f64]) -> Result<()> {
    if values.iter().all(|v| v.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite { arg })
    }
}

/// Fail with `Error::Value` unless `v` is finite and positive.
pub fn check_positive(arg: &'static str, v: f64) -> Result<()> {
    if v.is_finite() && v > 0.0 {
        Ok(())
    } else {
        Err(Error::Value {
            arg,
            problem: format!("must be positive and finite, got {}", Num(v)),
        })
    }
}

/// Fail with `Error::Shape` unless `values` has exactly `expected` entries.
pub fn check_len(arg: &'static str, values: &[f64], expected: usize) -> Result<()> {
    if values.len() == expected {
        Ok(())
    } else {
        Err(Error::Shape {
            arg,
            expected: format!("{expected} values"),
            got: format!("{}", values.len()),
        })
    }
}
