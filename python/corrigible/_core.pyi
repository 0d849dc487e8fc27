"""Type stubs for the native module corrigible._core (Rust, PyO3)."""

from collections.abc import Callable, Mapping, Sequence
from os import PathLike
from typing import Any, Literal, final

import numpy as np
import numpy.typing as npt
from typing_extensions import TypeAlias

# Stub-only aliases (private: they do not exist at runtime).
_ArrayLike: TypeAlias = npt.ArrayLike
_F64: TypeAlias = npt.NDArray[np.float64]
# The fixed strings the core returns or accepts.
_CorrectionStatus: TypeAlias = Literal["converged", "infeasible", "max_iterations", "degenerate"]
_HumanStatus: TypeAlias = Literal["converged", "max_iterations", "failed"]
_PlanStatus: TypeAlias = Literal["converged", "max_iterations", "stalled", "failed", "infeasible"]
_ConfidenceKind: TypeAlias = Literal["finite", "capped", "excess"]
_StatePart: TypeAlias = Literal["position", "rotation", "objects"]

__all__ = [
    "Robot",
    "Deformation",
    "Feature",
    "FeatureSet",
    "Correction",
    "RelevanceModel",
    "optimal_correction",
    "explain_push",
    "confidence_detail",
    "update_weights",
    "chi2_pdf",
    "feature_kinds",
    "LIMITS",
    "Plan",
    "plan",
    "CollisionScene",
    "SEGMENT_SUBSTEPS",
    "trajectory_cost",
    "HumanCorrection",
    "human_correction",
    "train_feature",
    "raw_states",
    "FeatureDiagnosis",
    "Diagnosis",
    "shift_trajectory",
    "diagnose",
    "realign",
    "batch_optimal_correction",
    "batch_detect",
    "batch_diagnose",
]

#: The core's documented bounds (rust/limits.rs): sizes by name, and
#: "magnitude" for weights, cost scales and pushes.
LIMITS: dict[str, int | float]

#: The planner keeps its collision margin at the waypoints and at k /
#: SEGMENT_SUBSTEPS of every segment between them (CollisionScene.clearance's
#: default substeps).
SEGMENT_SUBSTEPS: int

@final
class Robot:
    """A serial arm loaded from a URDF: kinematics, Jacobian, inverse kinematics."""

    @staticmethod
    def from_urdf(path: str | PathLike[str], ee_link: str) -> Robot: ...
    @staticmethod
    def from_urdf_string(xml: str, ee_link: str) -> Robot: ...
    @property
    def dof(self) -> int: ...
    @property
    def joint_names(self) -> list[str]: ...
    @property
    def link_names(self) -> list[str]: ...
    def joint_limits(self) -> _F64:
        """(dof, 2) array of [lower, upper]."""
    def fk(self, q: _ArrayLike) -> _F64:
        """End-effector position (3,)."""
    def ee_pose(self, q: _ArrayLike) -> tuple[_F64, _F64]:
        """End-effector (position (3,), rotation (3, 3))."""
    def link_positions(self, q: _ArrayLike) -> _F64:
        """(n_links, 3) world positions of the chain's links, root first."""
    def jacobian(self, q: _ArrayLike) -> _F64:
        """(6, dof) geometric Jacobian: linear rows, then angular."""
    def ik(
        self,
        position: _ArrayLike,
        seed: _ArrayLike,
        orientation: _ArrayLike | None = None,
        max_iterations: int | None = None,
        tolerance: float | None = None,
    ) -> _F64:
        """Joint configuration reaching the target; raises UnreachableError."""

@final
class Deformation:
    """xi_H = xi_R + mu A^-1 U_H (window=None: whole trajectory, A is T x T)."""

    def __new__(cls, n_waypoints: int, mu: float, window: int | None = None) -> Deformation: ...
    @property
    def n_waypoints(self) -> int: ...
    @property
    def mu(self) -> float: ...
    @property
    def window(self) -> int | None: ...
    @property
    def last_index(self) -> int: ...
    def shape(self, index: int) -> _F64:
        """(T,) per-waypoint weight of a unit correction at `index` (mu included)."""
    def apply(self, xi: _ArrayLike, u: _ArrayLike, index: int) -> _F64:
        """(T, dof) deformed trajectory."""

@final
class Feature:
    @staticmethod
    def proximity(name: str, object: str, sigma: float, planar: bool = False) -> Feature: ...
    @staticmethod
    def height(name: str, table_z: float = 0.0, range: float = 1.0) -> Feature: ...
    @staticmethod
    def upright(name: str, axis: tuple[float, float, float] = ...) -> Feature:
        """Tilt of the end effector's `axis` from vertical; axis defaults to (0, 0, 1)."""
    @staticmethod
    def efficiency(name: str, scale: float = 1.0) -> Feature: ...
    @staticmethod
    def between(name: str, a: str, b: str, sigma: float) -> Feature: ...
    @staticmethod
    def shifted(name: str, inner: Feature, delta: _ArrayLike) -> Feature: ...
    @staticmethod
    def learned(
        name: str,
        layers: Sequence[tuple[_ArrayLike, _ArrayLike]],
        leaky_slope: float = 0.01,
        output_range: tuple[float, float] = ...,
        softplus: bool = False,
    ) -> Feature:
        """An MLP on the task state; output_range defaults to (0, 1); softplus:
        FERL's unclamped softplus head instead of a clamped linear one."""
    @property
    def name(self) -> str: ...
    @property
    def kind(self) -> str: ...
    @property
    def is_segment(self) -> bool:
        """True for a feature of the motion between consecutive waypoints
        (efficiency): it has no value at a single configuration."""
    @property
    def objects(self) -> list[str]:
        """Names of the objects the feature refers to."""
    @property
    def shift(self) -> _F64 | None:
        """Delta of a realigned ('shifted') feature, else None."""
    def to_dict(self) -> dict[str, Any]:
        """Everything that defines the feature, as plain Python values (for saving;
        :meth:`Feature.from_dict` rebuilds it)."""
    @staticmethod
    def from_dict(d: Mapping[str, Any], at: str | None = None, authored: bool = False) -> Feature:
        """The feature a description gives, every field checked (ParameterError
        naming it, located at `at`, default "feature '<name>'"). `authored`: a
        scenario's ``[[features]]`` table (defaults filled in, objects listed under
        ``objects``); else the form :meth:`to_dict` writes."""

@final
class FeatureSet:
    def __new__(
        cls,
        robot: Robot,
        features: Sequence[Feature],
        objects: Mapping[str, _ArrayLike] | None = None,
    ) -> FeatureSet: ...
    @property
    def names(self) -> list[str]: ...
    @property
    def robot(self) -> Robot: ...
    @property
    def objects(self) -> dict[str, _F64]: ...
    @property
    def features(self) -> list[Feature]: ...
    def with_feature(self, feature: Feature) -> FeatureSet:
        """A new set: these features plus `feature` (same robot and objects)."""
    def set_object(self, name: str, position: _ArrayLike) -> None: ...
    def __len__(self) -> int: ...
    def phi(self, xi: _ArrayLike) -> _F64:
        """(M,) features summed over the waypoints of xi (T, dof)."""
    def waypoint_values(self, xi: _ArrayLike) -> _F64:
        """(T, M) per-waypoint values; rows sum to phi(xi)."""
    def values(self, qs: _ArrayLike) -> _F64:
        """(P, M) each feature at each configuration of qs (P, dof), one by one
        (not a trajectory: efficiency, a motion, is 0)."""
    def gradients(self, qs: _ArrayLike) -> tuple[_F64, _F64]:
        """(values (P, M), gradients (P, M, dof)): each feature at each
        configuration of qs (P, dof), one by one, and its gradient there."""
    def jacobian(self, xi: _ArrayLike) -> _F64:
        """(M, T*dof) d Phi / d xi, xi flattened row-major."""

@final
class Correction:
    @property
    def u(self) -> _F64: ...
    @property
    def status(self) -> _CorrectionStatus:
        """'converged' (the only answer), 'infeasible' (the least-squares fit of the targets
        stopped at a nonzero residual; the search is local, so from 0 a reachable target can end
        here too, never after an iterate met the targets), 'max_iterations' or 'degenerate' (a
        feature the moved waypoints cannot change was asked to)."""
    @property
    def converged(self) -> bool: ...
    @property
    def iterations(self) -> int: ...
    @property
    def residual(self) -> float: ...
    @property
    def norm(self) -> float: ...
    def check(self) -> Correction:
        """Self if converged; raises ConvergenceError otherwise."""

@final
class HumanCorrection:
    """The simulated human's optimal push u = B z (see human_correction)."""

    @property
    def u(self) -> _F64:
        """(dof,) joint torque u = B z."""
    @property
    def z(self) -> _F64:
        """(k,) coordinates in the basis; equal to u without one."""
    @property
    def cost(self) -> float:
        """theta^T Phi(xi + deform(u)) + effort ||u||^2."""
    @property
    def hessian(self) -> _F64:
        """(k, k) Hessian of the cost in z at z."""
    @property
    def status(self) -> _HumanStatus:
        """'converged', 'max_iterations' or 'failed'."""
    @property
    def converged(self) -> bool: ...
    @property
    def iterations(self) -> int: ...
    @property
    def gradient_norm(self) -> float: ...
    def check(self) -> HumanCorrection:
        """Self if converged; raises ConvergenceError otherwise."""

@final
class RelevanceModel:
    def __new__(
        cls,
        relevant: tuple[float, float, float] | None = None,
        irrelevant: tuple[float, float, float] | None = None,
        prior_relevant: float | None = None,
    ) -> RelevanceModel: ...
    @property
    def relevant(self) -> tuple[float, float, float]: ...
    @property
    def irrelevant(self) -> tuple[float, float, float]: ...
    @property
    def prior_relevant(self) -> float: ...
    def p_relevant(self, beta: float) -> float:
        """P(E = 1 | beta); ParameterError for NaN or a negative beta."""
        ...

def optimal_correction(
    feature_set: FeatureSet,
    xi_base: _ArrayLike,
    target: _ArrayLike,
    deformation: Deformation,
    index: int,
    features: Sequence[str] | None = None,
    *,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
    gradient_tolerance: float = 1e-12,
    u_norm_max: float | None = None,
    joint_limits: bool = False,
    initial: _ArrayLike | None = None,
) -> Correction: ...
def explain_push(
    feature_set: FeatureSet,
    xi_r: _ArrayLike,
    u_h: _ArrayLike,
    deformation: Deformation,
    index: int,
    *,
    feature_tolerance: float = 1e-3,
) -> tuple[Correction, list[str], _F64, _F64]:
    """u_H* as Algorithm 1 detects it: the features the push changed by more than
    feature_tolerance are the constraints, solved from u_h (which meets them, so u* is never
    longer than the push). Returns (Correction, names of the features solved for --
    all of them, with u* = 0, when the push changed none -- Phi(xi_r) (M,), Phi(xi_h) (M,))."""

def human_correction(
    feature_set: FeatureSet,
    theta: _ArrayLike,
    xi: _ArrayLike,
    deformation: Deformation,
    index: int,
    *,
    effort: float = 1.0,
    basis: _ArrayLike | None = None,
    max_iterations: int = 100,
    tolerance: float = 1e-9,
) -> HumanCorrection:
    """argmin_z theta^T Phi(xi + deform(B z, index)) + effort ||B z||^2 (B = basis or I)."""

def confidence_detail(
    u_h: _ArrayLike,
    u_star: _ArrayLike,
    lam: float = 1.0,
    k: float | None = None,
    beta_max: float = 1e6,
) -> tuple[float, _ConfidenceKind]: ...
def update_weights(
    theta: _ArrayLike,
    phi_h: _ArrayLike,
    phi_r: _ArrayLike,
    *,
    alpha: float | _ArrayLike | None = None,
    beta: float | None = None,
    model: RelevanceModel | None = None,
    theta_min: float = 0.0,
    theta_max: float = ...,  # default: inf (no upper bound)
    likelihood_ratio: float | None = None,
) -> tuple[_F64, float]: ...
def chi2_pdf(x: float, df: float, loc: float = 0.0, scale: float = 1.0) -> float: ...
def feature_kinds() -> list[dict[str, Any]]:
    """Every feature kind and its fields (rust/features/spec.rs): [{"name",
    "authored", "objects", "fields": [{"name", "type", "objects", "default",
    "meaning"}]}]; a field's default is None when it is required."""

@final
class Plan:
    """Result of :func:`plan`; only status 'converged' is a (local) optimum."""

    @property
    def xi(self) -> _F64:
        """(T, dof) waypoints from start to goal."""
    @property
    def status(self) -> _PlanStatus:
        """'converged', 'max_iterations', 'stalled' or 'failed'."""
    @property
    def converged(self) -> bool: ...
    @property
    def iterations(self) -> int: ...
    @property
    def cost(self) -> float: ...
    @property
    def feature_cost(self) -> float: ...
    @property
    def smoothness_cost(self) -> float: ...
    @property
    def min_distance(self) -> float | None:
        """With a CollisionScene: the smallest link-obstacle distance (m) over the
        waypoints and segment midpoints."""
    def check(self) -> Plan:
        """Self if converged; raises ConvergenceError otherwise."""

@final
class CollisionScene:
    """Link spheres bounding the URDF's collision geometry, static obstacles
    (name, shape, center, size) and the margins a collision-aware plan keeps."""

    def __new__(
        cls,
        robot: Robot,
        urdf: str | PathLike[str],
        obstacles: Sequence[tuple[str, str, _ArrayLike, _ArrayLike]],
        *,
        margin: float = 0.02,
        joint_margin: float = 0.05,
    ) -> CollisionScene: ...
    @property
    def margin(self) -> float: ...
    @property
    def joint_margin(self) -> float: ...
    @property
    def obstacle_names(self) -> list[str]: ...
    @property
    def links(self) -> list[str]: ...
    @property
    def n_spheres(self) -> int: ...
    def capsules(self, robot: Robot) -> list[tuple[str, _F64, _F64, float]]:
        """(chain link, a, b, radius) of each modelled link's bounding capsule."""
    def link_distances(self, robot: Robot, q: _ArrayLike) -> _F64:
        """(links, obstacles) smallest signed distances (m) at configuration q."""
    def clearance(self, robot: Robot, xi: _ArrayLike, substeps: int = 8) -> dict[str, Any] | None:
        """{distance, at, link, obstacle, margin, clear}: xi's closest approach."""

def plan(
    feature_set: FeatureSet,
    theta: _ArrayLike,
    start: _ArrayLike,
    goal: _ArrayLike,
    n_waypoints: int,
    seed: _ArrayLike | None = None,
    *,
    smoothness: float = 1.0,
    max_iterations: int = 100,
    trust_radius: float = 0.3,
    min_trust_radius: float = 1e-5,
    tolerance: float = 1e-6,
    collision: CollisionScene | None = None,
) -> Plan:
    """argmin theta . Phi(xi) + smoothness * sum ||q_{t+1} - q_t||^2,
    endpoints fixed, within joint limits (and clear of `collision`'s obstacles)."""

def trajectory_cost(
    feature_set: FeatureSet, theta: _ArrayLike, xi: _ArrayLike, smoothness: float = 1.0
) -> tuple[float, float, float]:
    """(total, feature, smoothness) cost of xi (T, dof)."""

# ---------------------------------------------------------------- Algorithm 2: diagnosis

def shift_trajectory(robot: Robot, xi: _ArrayLike, delta: _ArrayLike) -> tuple[_F64, list[int]]:
    """xi + delta: each end-effector position moved by delta (3,), orientation kept (IK,
    within joint limits). Returns (xi_shifted (T, dof), unreachable waypoint indices); an
    unreachable waypoint holds a best-effort configuration that misses its pose."""

@final
class FeatureDiagnosis:
    """One feature's diagnosis: values where the trajectories are and shifted by delta,
    u*_Delta (eq. 13) and beta_Delta (eq. 12)."""

    @property
    def name(self) -> str: ...
    @property
    def phi_r(self) -> float:
        """Phi_i(xi_R)."""
    @property
    def phi_h(self) -> float:
        """Phi_i(xi_H)."""
    @property
    def phi_r_shifted(self) -> float:
        """Phi_i(xi_R + delta)."""
    @property
    def phi_h_shifted(self) -> float:
        """Phi_i(xi_H + delta)."""
    @property
    def u_star(self) -> Correction:
        """u*_Delta with its status; zero (converged) for a feature that changed by at most
        feature_tolerance."""
    @property
    def beta(self) -> float:
        """beta_Delta; 0.0 when u* did not converge."""
    @property
    def beta_kind(self) -> str:
        """'finite', 'capped', 'excess', or 'unsolved (<status>)'."""

@final
class Diagnosis:
    """Result of :func:`diagnose`. When `reachable` is False the shifted values come from
    best-effort waypoints listed in unreachable_r / unreachable_h."""

    @property
    def delta(self) -> _F64: ...
    @property
    def features(self) -> list[FeatureDiagnosis]: ...
    @property
    def betas(self) -> dict[str, float]: ...
    @property
    def unreachable_r(self) -> list[int]: ...
    @property
    def unreachable_h(self) -> list[int]: ...
    @property
    def reachable(self) -> bool: ...
    @property
    def max_position_error(self) -> float: ...
    @property
    def xi_r_shifted(self) -> _F64: ...
    @property
    def xi_h_shifted(self) -> _F64: ...

def diagnose(
    feature_set: FeatureSet,
    xi_r: _ArrayLike,
    u_h: _ArrayLike,
    deformation: Deformation,
    index: int,
    delta: _ArrayLike,
    *,
    lam: float = 1.0,
    k: float | None = None,
    feature_tolerance: float = 1e-3,
) -> Diagnosis:
    """Per feature (one at a time), u*_Delta = argmin ||u||^2 s.t.
    Phi_i(xi_R + delta + deform(u)) = Phi_i(xi_H + delta), and beta_Delta."""

def realign(
    feature_set: FeatureSet, features: Sequence[str], object: str, new_position: _ArrayLike
) -> FeatureSet:
    """A new FeatureSet where each named feature is wrapped as itself evaluated with the
    end effector displaced by Delta = o_train(object) - new_position (eq. 14); objects and
    other features unchanged. Works for learned features too."""

# ---------------------------------------------------------------- learned features (FERL)

def train_feature(
    name: str,
    traces: Sequence[_ArrayLike],
    *,
    hidden: Sequence[int] = (64, 64),
    epochs: int = 100,
    learning_rate: float = 1e-3,
    weight_decay: float = 1e-3,
    batch_size: int = 32,
    seed: int = 0,
    equal_ends: bool = True,
    inputs: Sequence[_StatePart] | None = None,
    head: Literal["softplus", "linear"] = "softplus",
    progress: Callable[[int, float], object] | None = None,
) -> tuple[Feature, dict[str, Any]]:
    """Learn a feature from traces (list of (L_i, D) raw states, each from HIGH to LOW
    feature value). Returns (learned Feature normalised to [0, 1] over the training states,
    {"losses": (epochs,) _F64, "pairs": int, "epochs": int}). inputs: the parts of the task
    state read, of "position", "rotation", "objects" (None: all); unread parts and
    coordinates constant over the traces get zero weights. progress(epoch, loss) is
    called after every epoch (epoch from 1)."""

def raw_states(
    robot: Robot, qs: _ArrayLike, objects: Mapping[str, _ArrayLike] | None = None
) -> _F64:
    """(N, D) task states [p_ee, R_ee row-major, objects in dict order] of qs (N, dof)."""

# ---------------------------------------------------------------- batches (rayon, GIL released)
# Items are stacked along a leading axis N and solved in parallel on `threads` workers (None:
# all cores; 0 raises ParameterError); each result equals the one-by-one function's. If an
# item fails, its error is raised (same class, "batch item <i>: " in front) for the first
# failing item, and no partial results are returned.

def batch_optimal_correction(
    feature_set: FeatureSet,
    xi_bases: _ArrayLike,
    targets: _ArrayLike,
    deformation: Deformation,
    indices: _ArrayLike,
    features: Sequence[str] | None = None,
    *,
    threads: int | None = None,
    max_iterations: int = 50,
    tolerance: float = 1e-10,
) -> list[Correction]:
    """optimal_correction of every item: xi_bases (N, T, dof), targets (N, |S|), indices (N,)."""

def batch_detect(
    feature_set: FeatureSet,
    xi_r: _ArrayLike,
    u_h: _ArrayLike,
    indices: _ArrayLike,
    deformation: Deformation,
    *,
    lam: float = 1.0,
    k: float | None = None,
    feature_tolerance: float = 1e-3,
    threads: int | None = None,
) -> tuple[_F64, _F64, list[str]]:
    """Per push (xi_r (N, T, dof), u_h (N, dof), indices (N,)): u* by explain_push and
    beta-hat, as Learner.detect does it. Returns (betas (N,), u_star_norms (N,), u*
    statuses); beta is 0.0 where u* did not converge."""

def batch_diagnose(
    feature_set: FeatureSet,
    xi_r: _ArrayLike,
    u_h: _ArrayLike,
    indices: _ArrayLike,
    deltas: _ArrayLike,
    deformation: Deformation,
    *,
    lam: float = 1.0,
    k: float | None = None,
    threads: int | None = None,
    feature_tolerance: float = 1e-3,
) -> list[Diagnosis]:
    """diagnose of every push: xi_r (N, T, dof), u_h (N, dof), indices (N,), deltas (N, 3)."""
