//! corrigible: learning from physical corrections with a feature set that can
//! be wrong, after Lourenço, Bobu, Rojas and Wahlberg, "Diagnosing and
//! Augmenting Feature Representations in Correctional Inverse Reinforcement
//! Learning". The numbers of the method, free of Python; `python` (feature
//! `python`) is the thin PyO3 layer.
//!
//! The modules follow the paper's pipeline (the large ones are folders; the
//! files inside are named in brackets):
//!
//! 1. [`kinematics`]: the arm from a URDF (`urdf`), forward kinematics and
//!    Jacobians (`chain`), the one IK descent (`ik`).
//! 2. [`features`]: phi(q, objects) in [0, 1], Phi and its gradients summed
//!    along a trajectory (`eval`, [`trajectory`]), analytic Hessians
//!    (`hessian`); [`mlp`] for learned features.
//! 3. [`deformation`]: xi_H = xi_R + mu A^-1 U_H (the push bends the plan).
//! 4. [`correction`] and [`confidence`]: u* (eq. 5 and 13), the correction the
//!    features explain: Phi_S(u) (`problem`), Newton on the KKT conditions
//!    and the trust-region method for equalities (`equality`), the QP-step
//!    SQP with bounds (`bounded`); and
//!    beta-hat (eq. 7, Algorithm 1).
//! 5. [`update`]: the confidence-weighted weight update (eq. 10-11), with
//!    P(E = 1 | beta-hat) (`relevance`) from chi-square densities
//!    (`chi_square`).
//! 6. [`diagnosis`]: Algorithm 2, Delta and the shifted trajectories through
//!    the same IK (`shift`), beta_Delta per feature, the realignment of eq. 14
//!    (`realign`); [`training`] learns a missing feature (FERL: checks and
//!    standardisation in `validation`, ranked pairs in `pairs`, backprop and
//!    Adam in `network`).
//! 7. [`planner`]: the robot's plan for theta, an SQP over Clarabel QPs: the
//!    convex model (`problem`, `tridiagonal`), one step (`qp`), the
//!    trust-region loop (`sqp`) and the obstacle rows (`collisions`) from
//!    [`collision`] (the arm's sphere model fitted from its URDF, `fit`, and
//!    the distances, `scene`).
//!
//! Around them: [`human`] (the simulated human's own optimal push), [`batch`]
//! (many corrections over a thread pool), [`limits`] (bounds on every size from
//! outside), [`interrupt`] (Ctrl-C), [`error`] (one error type), and `rng`
//! (the one random-number generator, SplitMix64: IK restarts, initial
//! weights, the training shuffle).

pub mod batch;
pub mod collision;
pub mod confidence;
pub mod correction;
pub mod deformation;
pub mod diagnosis;
pub mod error;
pub mod features;
pub mod human;
pub mod interrupt;
pub mod kinematics;
pub mod limits;
pub mod mlp;
pub mod planner;
#[cfg(feature = "python")]
mod python;
mod rng;
#[cfg(test)]
mod robustness;
#[cfg(test)]
mod test_support;
pub mod training;
pub mod trajectory;
pub mod update;
