"""Calibrate the relevance model P(beta-hat | E) from labelled simulated corrections.

The paper (Section IV-C, "Small and large beta") replaces the hand-tuned
"small / large beta-hat" threshold by the Bayesian rule of Bobu et al. (2020),

    P(E | beta) ~ P(beta | E) P(E),

with one chi-square density (loc 0) per hypothesis fitted to labelled samples:
E = 1 ("relevant") when the human corrects for a feature the robot has, E = 0
("irrelevant") when it does not. Bobu et al. fitted them to user studies; here
the samples come from the simulated, noisily rational human of
:mod:`corrigible.human` on a family of scenarios:

* **relevant**: the human corrects ONE feature that the robot has *as the same
  function* (same name, and none of its objects moved since training), with
  Boltzmann noise (``rationality``), at the waypoint where that feature costs
  the most (jittered by a few indices), for randomly perturbed object
  positions and weights;
* **irrelevant**: the human corrects ONE feature the robot does not have: a
  feature missing from the robot's set (``missing_feature``'s ``table``) or one
  whose object moved since training (``laptop_moved``'s ``laptop``: same name,
  but the robot's copy sits where the laptop used to be). For a scenario
  without such a feature (``vase``), :func:`simulate_betas` falls back to
  random pushes: a Cartesian force in a uniformly random direction whose joint
  torque has a magnitude drawn from the scenario's relevant pushes, so only
  the direction is uninformed. :func:`calibrate` uses that fallback only when
  no scenario of the family has a foreign feature: with two features over a
  three-dimensional force space the robot's features explain much of a random
  push, so random betas have a heavy tail into the relevant range (measured
  on the bundled family: P(relevant beta > random beta) about 0.8, against
  about 0.94 for the foreign features' pushes; fitted with random pushes the
  threshold rises from about 2.3 to 10.5 and only 30% of relevant betas
  clear it).

beta-hat is what :meth:`corrigible.loop.Learner.detect` makes of the push on
the learner's own plan (:meth:`~corrigible.loop.Learner.plan`). Pushes the
feature gives the human no reason to make (a noise-free push below
``min_push`` or below ``min_snr`` times the RMS of the human's noise there),
unsolved u* and capped betas are left out of the sample.

Everything here is numpy and the Rust core; scipy is not needed (it is only
used by the tests to check :func:`digamma` and :func:`fit_chi2`).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence, Union

import numpy as np

from ._core import RelevanceModel, Robot
from ._files import read_text, write_atomic
from .errors import ConvergenceError, Error, ParameterError

#: Version of the calibration JSON written by :meth:`Calibration.save`.
FORMAT = "corrigible-calibration"
VERSION = 1
#: Larger calibration files are refused unread.
MAX_FILE_BYTES = 64 * 1024 * 1024

#: The human's Boltzmann rationality beta_H when the scenario sets none. With
#: the bundled scenarios' human effort (0.002) the RMS torque of the noise is
#: then about 2.6 Nm, some 60% of the vase scenario's noise-free push (4.3 Nm);
#: at 20 the noise (5.8 Nm) would drown every push of the bundled scenarios.
DEFAULT_RATIONALITY = 100.0

#: The three bundled scenarios of the paper's experiment.
DEFAULT_SCENARIOS = ("vase", "laptop_moved", "missing_feature")

Density = tuple  # (df, loc, scale)


# ---------------------------------------------------------------- special functions


def _check_positive_arg(name: str, x: float) -> float:
    x = float(x)
    if not (math.isfinite(x) and x > 0.0):
        raise ParameterError(f"{name}: must be positive and finite, got {x!r}")
    return x


def digamma(x: float) -> float:
    """psi(x) = d ln Gamma(x) / dx for x > 0.

    The recurrence psi(x) = psi(x + 1) - 1/x lifts x to at least 6, where the
    asymptotic series ln x - 1/(2x) - sum B_2k / (2k x^2k) is accurate to about
    1e-13 with the terms kept.
    """
    x = _check_positive_arg("x", x)
    acc = 0.0
    while x < 6.0:
        acc -= 1.0 / x
        x += 1.0
    inv2 = 1.0 / (x * x)
    # B_2k / (2k): 1/12, -1/120, 1/252, -1/240, 1/132, -691/32760, 1/12
    series = inv2 * (
        1.0 / 12.0
        - inv2
        * (
            1.0 / 120.0
            - inv2
            * (1.0 / 252.0 - inv2 * (1.0 / 240.0 - inv2 * (1.0 / 132.0 - inv2 * (691.0 / 32760.0))))
        )
    )
    return acc + math.log(x) - 0.5 / x - series


def trigamma(x: float) -> float:
    """psi'(x) for x > 0: recurrence psi'(x) = psi'(x + 1) + 1/x^2 to x >= 6, then
    the asymptotic series 1/x + 1/(2x^2) + sum B_2k / x^(2k+1)."""
    x = _check_positive_arg("x", x)
    acc = 0.0
    while x < 6.0:
        acc += 1.0 / (x * x)
        x += 1.0
    inv = 1.0 / x
    inv2 = inv * inv
    # B_2k: 1/6, -1/30, 1/42, -1/30, 5/66, -691/2730
    series = inv2 * (
        1.0 / 6.0
        - inv2 * (1.0 / 30.0 - inv2 * (1.0 / 42.0 - inv2 * (1.0 / 30.0 - inv2 * (5.0 / 66.0))))
    )
    return acc + inv + 0.5 * inv2 + inv * series


# ---------------------------------------------------------------- fitting


def _samples(samples, what: str = "samples") -> np.ndarray:
    try:
        x = np.asarray(samples, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{what}: must be a sequence of numbers") from None
    if x.ndim != 1:
        raise ParameterError(f"{what}: must be one-dimensional, got shape {x.shape}")
    if x.size < 2:
        raise ParameterError(f"{what}: need at least 2 samples to fit, got {x.size}")
    if not np.all(np.isfinite(x)):
        raise ParameterError(f"{what}: contains a non-finite value (NaN or infinity)")
    if not np.all(x > 0.0):
        raise ParameterError(
            f"{what}: a chi-square with loc 0 needs positive samples, got {float(x.min())!r}"
        )
    return x


def fit_chi2(samples, *, tol: float = 1e-12, max_iterations: int = 100) -> Density:
    """Maximum-likelihood chi-square fit with loc fixed at 0: (df, 0.0, scale).

    chi2(df, scale=c) is Gamma(shape k = df/2, scale 2c). The Gamma likelihood
    is maximal where ln k - psi(k) = ln(mean x) - mean(ln x) (solved for k by
    Newton from Minka's initial guess) and Gamma scale = mean / k, so
    df = 2k and c = mean / df. The same answer as
    ``scipy.stats.chi2.fit(x, floc=0)``, to scipy's optimiser tolerance.

    Raises ParameterError for fewer than 2 samples, a non-positive or
    non-finite sample, or samples that are all equal (the fit degenerates).
    """
    x = _samples(samples)
    mean = float(np.mean(x))
    s = math.log(mean) - float(np.mean(np.log(x)))
    if not s > 1e-14:
        raise ParameterError(
            "samples: all (nearly) equal; a chi-square fit degenerates to infinite df"
        )
    k = (3.0 - s + math.sqrt((s - 3.0) ** 2 + 24.0 * s)) / (12.0 * s)
    for _ in range(max_iterations):
        f = math.log(k) - digamma(k) - s
        fprime = 1.0 / k - trigamma(k)
        step = f / fprime
        k_new = k - step
        if not k_new > 0.0:
            k_new = 0.5 * k
        done = abs(k_new - k) <= tol * k
        k = k_new
        if done:
            break
    else:
        raise ConvergenceError(f"fit_chi2: Newton did not converge in {max_iterations} steps")
    df = 2.0 * k
    return (df, 0.0, mean / df)


def chi2_logpdf(x, density: Density) -> np.ndarray:
    """ln chi2.pdf(x, df, loc, scale), vectorised (x > loc)."""
    df, loc, scale = density
    y = (np.asarray(x, dtype=float) - loc) / scale
    h = 0.5 * df
    return (h - 1.0) * np.log(y) - 0.5 * y - math.lgamma(h) - h * math.log(2.0) - math.log(scale)


# ---------------------------------------------------------------- simulation


def _perturbed(scenario, rng: np.random.Generator, spread: float, weight_spread: float):
    """A copy of `scenario` with every object moved by the same random xy offset in
    both layouts (what moved stays moved) and every weight scaled log-normally."""
    from .scenario import ObjectSpec

    objects = []
    for o in scenario.objects:
        off = np.zeros(3)
        off[:2] = spread * rng.standard_normal(2)
        objects.append(ObjectSpec(o.name, o.shape, o.train + off, o.test + off, o.size.copy()))

    def scaled(theta: dict) -> dict:
        return {
            n: w * float(np.exp(weight_spread * rng.standard_normal())) for n, w in theta.items()
        }

    return dataclasses.replace(
        scenario,
        objects=objects,
        learner_theta=scaled(scenario.learner_theta),
        human_theta=scaled(scenario.human_theta),
    )


def _signal_and_noise(human, xi, deformation, index: int, rationality: float):
    """(||u*_H||, RMS ||u_H - u*_H||) of the human's push at `index`: the optimum's
    torque and that of its Laplace noise, sqrt(trace(B (beta_H H)^-1 B^T))."""
    from ._core import human_correction

    basis = human._basis(np.asarray(xi[index], dtype=float))
    c = human_correction(
        human.feature_set, human.theta, xi, deformation, index, effort=human.effort, basis=basis
    ).check()
    z = np.asarray(c.z)
    u = z if basis is None else basis @ z
    try:
        cov = np.linalg.inv(rationality * np.asarray(c.hessian))
    except np.linalg.LinAlgError:
        raise ConvergenceError("the human's Hessian is singular at the optimum") from None
    b = np.eye(len(z)) if basis is None else basis
    var = float(np.trace(b @ cov @ b.T))
    if not var > 0:
        raise ConvergenceError("the human's Hessian is not positive definite at the optimum")
    return float(np.linalg.norm(u)), math.sqrt(var)


def feature_labels(scenario) -> tuple[list[str], list[str]]:
    """(shared, foreign) human features of a scenario with a non-zero human weight.

    shared: the robot has the same feature (same name, none of its objects moved
    since training); foreign: the robot lacks it, or its copy refers to an
    object that has moved since (the robot's copy is a different function now).
    """
    moved = {o.name for o in scenario.objects if o.moved}
    shared, foreign = [], []
    for f in scenario.features:
        if scenario.human_theta.get(f.name, 0.0) == 0.0:
            continue
        if f.name in scenario.learner_features and not (set(f.objects) & moved):
            shared.append(f.name)
        else:
            foreign.append(f.name)
    return shared, foreign


def simulate_betas(
    scenario,
    n: int,
    rng: Optional[np.random.Generator] = None,
    *,
    rationality: Optional[float] = None,
    spread: float = 0.05,
    weight_spread: float = 0.5,
    per_layout: int = 5,
    index_jitter: int = 2,
    min_push: float = 0.1,
    min_snr: float = 1.0,
    max_layouts: Optional[int] = None,
    irrelevant: str = "auto",
    robot: Optional[Robot] = None,
    stats: Optional[dict] = None,
) -> tuple[np.ndarray, np.ndarray]:
    """(relevant betas, irrelevant betas), up to `n` of each, for one scenario family.

    Each "layout" is the scenario with every object shifted by N(0, spread^2) in
    x and y (the same offset for its training and current position) and every
    learner and human weight multiplied by exp(N(0, weight_spread^2)); the
    learner plans xi_R there once, and `per_layout` pushes of each class are
    drawn on that plan (see the module doc for the labels). A push is at the
    index whose deformation is centred on the corrected feature's costliest
    waypoint, moved by up to `index_jitter` indices. The human's noise is
    `rationality` (default: the scenario's, else :data:`DEFAULT_RATIONALITY`).
    A feature push is kept only when its noise-free torque is at least
    `min_push` and at least `min_snr` times the RMS torque of the human's noise
    there: a push the feature gives the human no real reason to make is noise
    whatever the label says.

    Layouts are drawn until both classes have `n` samples or `max_layouts`
    (default 4 n / per_layout + 4) are used; a scenario where no feature of a
    class makes the human push (e.g. every shared feature is far from the path)
    returns fewer, possibly none. `stats`, when given, is filled with counts of
    what was drawn and dropped.

    `irrelevant` picks the E = 0 source: "auto" (foreign features when the
    scenario has any, else random pushes), "features" (foreign features only;
    none for a scenario without them) or "random" (random pushes only).
    """
    from .human import SimulatedHuman
    from .runner import make_learner
    from .scenario import build_features, endpoints

    if isinstance(n, bool) or int(n) != n or n < 1:
        raise ParameterError(f"n: must be an integer >= 1, got {n!r}")
    n = int(n)
    rng = np.random.default_rng(0) if rng is None else rng
    if rationality is None:
        rationality = scenario.human_rationality or DEFAULT_RATIONALITY
    rationality = _check_positive_arg("rationality", rationality)
    if spread < 0 or weight_spread < 0:
        raise ParameterError("spread and weight_spread: must be >= 0")
    per_layout = max(1, int(per_layout))
    if max_layouts is None:
        max_layouts = 4 * math.ceil(n / per_layout) + 4
    robot = robot or Robot.from_urdf(scenario.urdf, scenario.ee_link)
    start, goal = endpoints(scenario, robot)
    if irrelevant not in ("auto", "features", "random"):
        raise ParameterError(
            f"irrelevant: must be 'auto', 'features' or 'random', got {irrelevant!r}"
        )
    shared, foreign = feature_labels(scenario)
    use_random = irrelevant == "random" or (irrelevant == "auto" and not foreign)
    if irrelevant == "random":
        foreign = []
    names = [f.name for f in scenario.features]

    st = {
        "scenario": scenario.name,
        "rationality": rationality,
        "layouts": 0,
        "plans_failed": 0,
        "shared": shared,
        "foreign": foreign,
        "irrelevant_source": "random pushes" if use_random else "features",
        "drawn": 0,
        "small_push": 0,
        "not_converged": 0,
        "unsolved": 0,
        "capped": 0,
    }
    relevant: list[float] = []
    irrelevant: list[float] = []
    magnitudes: list[float] = []  # |u_H| of relevant pushes, for random pushes

    def detect(learner, xi, u, index) -> Optional[float]:
        if not np.linalg.norm(u) > 1e-9:
            st["small_push"] += 1
            return None
        d = learner.detect(xi, u, index)
        if d.beta_kind.startswith("unsolved"):
            st["unsolved"] += 1
            return None
        if d.beta_kind == "capped" or not (np.isfinite(d.beta) and d.beta > 0):
            st["capped"] += 1
            return None
        return float(d.beta)

    def feature_push(learner, xi, human_fs, theta, feature) -> tuple[Optional[float], float]:
        """beta-hat of one noisy push for `feature` alone, and |u_H| (0 when dropped)."""
        st["drawn"] += 1
        weights = {feature: theta[feature]}
        exact = SimulatedHuman(
            human_fs, weights, effort=scenario.human_effort, push=scenario.human_push
        )
        peak = exact.choose_index(xi, learner.deformation)
        jitter = int(rng.integers(-index_jitter, index_jitter + 1)) if index_jitter else 0
        index = int(np.clip(peak + jitter, 0, learner.deformation.last_index))
        noisy = SimulatedHuman(
            human_fs,
            weights,
            effort=scenario.human_effort,
            rationality=rationality,
            push=scenario.human_push,
            rng=rng,
        )
        try:
            signal, noise = _signal_and_noise(exact, xi, learner.deformation, index, rationality)
            if signal < max(min_push, min_snr * noise):
                st["small_push"] += 1
                return None, 0.0
            u = noisy.correct(xi, learner.deformation, index).u
        except ConvergenceError:
            st["not_converged"] += 1
            return None, 0.0
        return detect(learner, xi, u, index), float(np.linalg.norm(u))

    def random_push(learner, xi) -> Optional[float]:
        st["drawn"] += 1
        index = int(rng.integers(0, learner.deformation.last_index + 1))
        direction = rng.standard_normal(3)
        if scenario.human_push == "force":
            u = robot.jacobian(xi[index])[:3].T @ direction
        else:
            u = rng.standard_normal(robot.dof)
        u *= magnitudes[int(rng.integers(len(magnitudes)))] / np.linalg.norm(u)
        return detect(learner, xi, u, index)

    want_relevant, want_irrelevant = bool(shared), bool(foreign) or use_random
    for _ in range(max_layouts):
        if (not want_relevant or len(relevant) >= n) and (
            not want_irrelevant or len(irrelevant) >= n
        ):
            break
        st["layouts"] += 1
        sc = _perturbed(scenario, rng, spread, weight_spread)
        learner = make_learner(sc, robot)
        human_fs = build_features(sc, names, "test", robot)
        try:
            xi = learner.plan(start, goal, sc.waypoints).xi
        except (ConvergenceError, Error):
            st["plans_failed"] += 1
            continue
        for _ in range(per_layout):
            if shared and len(relevant) < n:
                f = shared[int(rng.integers(len(shared)))]
                beta, size = feature_push(learner, xi, human_fs, sc.human_theta, f)
                if beta is not None:
                    relevant.append(beta)
                    magnitudes.append(size)
            if len(irrelevant) < n and (foreign or use_random):
                if foreign:
                    f = foreign[int(rng.integers(len(foreign)))]
                    beta, _ = feature_push(learner, xi, human_fs, sc.human_theta, f)
                elif use_random and magnitudes:
                    beta = random_push(learner, xi)
                else:
                    beta = None
                if beta is not None:
                    irrelevant.append(beta)
    st["relevant"] = len(relevant)
    st["irrelevant"] = len(irrelevant)
    if stats is not None:
        stats.update(st)
    return np.asarray(relevant, dtype=float), np.asarray(irrelevant, dtype=float)


# ---------------------------------------------------------------- the calibration


def _density_json(d: Density) -> dict:
    return {"df": float(d[0]), "loc": float(d[1]), "scale": float(d[2])}


@dataclass
class Calibration:
    """Fitted P(beta | E): relevant and irrelevant (df, loc, scale), the prior
    P(E = 1), the sample counts and the raw betas they came from."""

    relevant: Density
    irrelevant: Density
    prior_relevant: float
    counts: dict
    relevant_betas: list = field(default_factory=list, repr=False)
    irrelevant_betas: list = field(default_factory=list, repr=False)
    scenarios: list = field(default_factory=list)
    settings: dict = field(default_factory=dict)
    details: list = field(default_factory=list, repr=False)
    #: The robot's features the betas were simulated with ("frozen" analytic
    #: copies or "learned" networks): beta-hat depends on them, so a fit for one
    #: does not hold for the other (:meth:`relevance_model_for`). None: not recorded.
    learner_model: Optional[str] = None

    def relevance_model_for(self, learner_model: str) -> RelevanceModel:
        """The relevance model, for a robot whose features are `learner_model`;
        ParameterError when the fit was made for other features or says not."""
        if self.learner_model != learner_model:
            fitted = (
                f"was fitted for {self.learner_model} features"
                if self.learner_model is not None
                else "does not record which features it was fitted for"
            )
            raise ParameterError(
                f"calibration {fitted}, and this robot's are {learner_model}: fit one with "
                f"`corrigible calibrate --model {learner_model}`"
            )
        return self.relevance_model()

    def relevance_model(self) -> RelevanceModel:
        return RelevanceModel(
            relevant=tuple(map(float, self.relevant)),
            irrelevant=tuple(map(float, self.irrelevant)),
            prior_relevant=float(self.prior_relevant),
        )

    def crossings(self, lo: float = 1e-8, hi: float = 1e8, points: int = 2001) -> list:
        """Every beta in [lo, hi] where P(E = 1 | beta) crosses 1/2, as
        (beta, 'up' | 'down'), found on a log grid and refined by bisection."""
        model = self.relevance_model()

        def g(b: float) -> float:
            return model.p_relevant(b) - 0.5

        grid = np.geomspace(lo, hi, points)
        values = [g(float(b)) for b in grid]
        out = []
        for i in range(points - 1):
            a, b, ga, gb = float(grid[i]), float(grid[i + 1]), values[i], values[i + 1]
            if (ga < 0) == (gb < 0):
                continue
            rising = gb >= 0
            for _ in range(200):
                m = math.sqrt(a * b)
                if (g(m) < 0) == (ga < 0):
                    a = m
                else:
                    b = m
                if b - a <= 1e-13 * b:
                    break
            out.append((0.5 * (a + b), "up" if rising else "down"))
        return out

    def threshold_beta(self) -> float:
        """The beta-hat where P(E = 1 | beta) rises through 1/2 (bisection on the
        model): above it a correction counts as explained.

        Two chi-squares can cross more than once (e.g. near 0 when the relevant df
        is the smaller); then the rising crossing nearest (in log) to the
        geometric mean of the two fitted means is the decision threshold.
        Raises ParameterError when P(E = 1 | beta) never rises through 1/2.
        """
        ups = [b for b, kind in self.crossings() if kind == "up"]
        if not ups:
            raise ParameterError(
                "the calibrated model never rises through P(E = 1 | beta) = 1/2: "
                f"relevant {self.relevant}, irrelevant {self.irrelevant}"
            )
        means = [self.relevant[0] * self.relevant[2], self.irrelevant[0] * self.irrelevant[2]]
        centre = math.log(math.sqrt(means[0] * means[1]))
        return min(ups, key=lambda b: abs(math.log(b) - centre))

    def separation(self, threshold: Optional[float] = None) -> tuple[float, float]:
        """(fraction of relevant betas >= threshold, fraction of irrelevant < it)."""
        t = self.threshold_beta() if threshold is None else threshold
        r = np.asarray(self.relevant_betas, dtype=float)
        i = np.asarray(self.irrelevant_betas, dtype=float)
        return (
            float(np.mean(r >= t)) if r.size else float("nan"),
            float(np.mean(i < t)) if i.size else float("nan"),
        )

    # ------------------------------------------------------------ JSON

    def to_json(self) -> dict:
        return {
            "format": FORMAT,
            "version": VERSION,
            "relevant": _density_json(self.relevant),
            "irrelevant": _density_json(self.irrelevant),
            "prior_relevant": float(self.prior_relevant),
            "counts": {k: int(v) for k, v in self.counts.items()},
            "relevant_betas": [float(b) for b in self.relevant_betas],
            "irrelevant_betas": [float(b) for b in self.irrelevant_betas],
            "scenarios": list(self.scenarios),
            "settings": dict(self.settings),
            "details": list(self.details),
            "learner_model": self.learner_model,
        }

    def save(self, path: Union[str, Path]) -> None:
        """Write the calibration JSON to `path` atomically (a new temporary file
        in the same folder, fsynced, renamed onto it): a failed write leaves the
        previous file whole. ParameterError when `path` cannot be written or
        exists and is not a regular file."""
        try:
            text = json.dumps(self.to_json(), indent=2, allow_nan=False) + "\n"
        except ValueError:
            raise ParameterError("calibration: a value is NaN or infinite") from None
        # Read back before writing: save refuses what load would refuse.
        self.from_json(json.loads(text), "calibration")
        write_atomic(path, text, "calibration file")

    @classmethod
    def from_json(cls, data, source: str = "<calibration>") -> Calibration:
        def bad(problem: str) -> ParameterError:
            return ParameterError(f"{source}: {problem}")

        if not isinstance(data, dict):
            raise bad(f"expected a JSON object, got {type(data).__name__}")
        if data.get("format") != FORMAT:
            raise bad(f"'format' must be '{FORMAT}', got {data.get('format')!r}")
        if "version" not in data:
            raise bad("missing field 'version'")
        if data["version"] != VERSION or isinstance(data["version"], bool):
            raise bad(f"unsupported version {data['version']!r} (this reader knows {VERSION})")

        def number(v, where: str) -> float:
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                raise bad(f"'{where}' must be a finite number, got {v!r}")
            return float(v)

        def density(key: str) -> Density:
            d = data.get(key)
            if not isinstance(d, dict):
                raise bad(f"'{key}' must be an object with df, loc and scale, got {d!r}")
            for part in ("df", "loc", "scale"):
                if part not in d:
                    raise bad(f"missing field '{key}.{part}'")
            df, loc, scale = (number(d[p], f"{key}.{p}") for p in ("df", "loc", "scale"))
            if not (df > 0 and scale > 0):
                raise bad(f"'{key}' needs df > 0 and scale > 0, got ({df}, {loc}, {scale})")
            return (df, loc, scale)

        def betas(key: str) -> list:
            v = data.get(key, [])
            if not isinstance(v, list):
                raise bad(f"'{key}' must be a list of numbers")
            out = [number(b, f"{key}[{i}]") for i, b in enumerate(v)]
            if any(b <= 0 for b in out):
                raise bad(f"'{key}' must hold positive betas")
            return out

        for key in ("relevant", "irrelevant", "prior_relevant", "counts"):
            if key not in data:
                raise bad(f"missing field '{key}'")
        relevant, irrelevant = density("relevant"), density("irrelevant")
        prior = number(data["prior_relevant"], "prior_relevant")
        if not 0 < prior < 1:
            raise bad(f"'prior_relevant' must be in (0, 1), got {prior}")
        counts = data["counts"]
        if not isinstance(counts, dict) or not all(
            isinstance(counts.get(k), int)
            and not isinstance(counts.get(k), bool)
            and counts[k] >= 0
            for k in ("relevant", "irrelevant")
        ):
            raise bad(
                f"'counts' must give non-negative integers relevant and irrelevant, got {counts!r}"
            )
        rb, ib = betas("relevant_betas"), betas("irrelevant_betas")
        for key, got in (("relevant", rb), ("irrelevant", ib)):
            if got and len(got) != counts[key]:
                raise bad(
                    f"counts.{key} is {counts[key]} but {key}_betas holds {len(got)} values "
                    "(truncated or edited?)"
                )
        scenarios = data.get("scenarios", [])
        settings = data.get("settings", {})
        details = data.get("details", [])
        if (
            not isinstance(scenarios, list)
            or not isinstance(settings, dict)
            or not isinstance(details, list)
        ):
            raise bad("'scenarios' and 'details' must be lists, 'settings' an object")
        model = data.get("learner_model")
        if model not in (None, "frozen", "learned"):
            raise bad(f"'learner_model' must be 'frozen' or 'learned', got {model!r}")
        return cls(
            relevant, irrelevant, prior, dict(counts), rb, ib, scenarios, settings, details, model
        )

    @classmethod
    def load(cls, path: Union[str, Path]) -> Calibration:
        """Read a file written by :meth:`save`; ParameterError naming the problem for a
        missing, malformed, truncated or wrong-version file."""
        p = Path(path)
        text = read_text(p, "calibration file", MAX_FILE_BYTES)
        if not text.strip():
            raise ParameterError(f"{p}: the file is empty")
        try:
            data = json.loads(text)
        except json.JSONDecodeError as e:
            hint = " (truncated?)" if e.pos >= len(text.rstrip()) else ""
            raise ParameterError(
                f"{p}: not valid JSON{hint}: {e.msg} at line {e.lineno} column {e.colno}"
            ) from None
        except RecursionError:
            raise ParameterError(f"{p}: the JSON is nested too deeply") from None
        return cls.from_json(data, str(p))


def calibrate(
    scenarios: Optional[Sequence] = None,
    n: int = 50,
    seed: int = 0,
    *,
    prior_relevant: Union[float, str] = 0.5,
    irrelevant: str = "auto",
    learner_model: str = "frozen",
    **simulate_options,
) -> Calibration:
    """Simulate labelled corrections on every scenario (names, paths or
    :class:`~corrigible.scenario.Scenario` objects; default the three bundled
    ones), pool them and fit one chi-square (loc 0) per class.

    `n` is per class and per scenario (:func:`simulate_betas`, which gets
    `simulate_options`). `irrelevant="auto"` decides for the family: the
    irrelevant corrections are the foreign features' (see
    :func:`feature_labels`) when any scenario has one, and random pushes only
    when none has (the robot's features explain much of a random push when
    they span most push directions: a poor stand-in, see the module doc); "features"
    and "random" force one source for every scenario.

    The prior P(E = 1) is `prior_relevant` (default 1/2: how many samples of
    each class the simulation yields is its design, not how often real
    corrections are relevant), or the share of relevant samples with
    ``prior_relevant="counts"``. `learner_model`: the robot's features in every
    scenario, "frozen" analytic copies or "learned" networks (slower; what
    `corrigible demo` uses); the calibration records it.
    Raises ParameterError when a class has fewer than 2 samples in all.
    """
    from .scenario import Scenario, load

    if learner_model not in ("frozen", "learned"):
        raise ParameterError(f"learner_model: must be 'frozen' or 'learned', got {learner_model!r}")
    rng = np.random.default_rng(seed)
    loaded = [s if isinstance(s, Scenario) else load(s) for s in (scenarios or DEFAULT_SCENARIOS)]
    loaded = [dataclasses.replace(s, learner_model=learner_model) for s in loaded]
    if irrelevant == "auto":
        source = "features" if any(feature_labels(s)[1] for s in loaded) else "random"
    elif irrelevant in ("features", "random"):
        source = irrelevant
    else:
        raise ParameterError(
            f"irrelevant: must be 'auto', 'features' or 'random', got {irrelevant!r}"
        )
    rel, irr, details = [], [], []
    for s in loaded:
        st: dict = {}
        r, i = simulate_betas(s, n, rng, stats=st, irrelevant=source, **simulate_options)
        rel.append(r)
        irr.append(i)
        details.append(st)
    relevant_betas = np.concatenate(rel)
    irrelevant_betas = np.concatenate(irr)
    for what, b in (("relevant", relevant_betas), ("irrelevant", irrelevant_betas)):
        if b.size < 2:
            raise ParameterError(
                f"only {b.size} {what} corrections could be simulated on "
                f"{', '.join(s.name for s in loaded)}; add scenarios or raise n"
            )
    total = relevant_betas.size + irrelevant_betas.size
    if prior_relevant == "counts":
        prior = relevant_betas.size / total
    elif isinstance(prior_relevant, (int, float)) and not isinstance(prior_relevant, bool):
        prior = float(prior_relevant)
    else:
        raise ParameterError(f"prior_relevant: a number or 'counts', got {prior_relevant!r}")
    if not 0 < prior < 1:
        raise ParameterError(f"prior_relevant: must be in (0, 1), got {prior}")
    settings = {
        "n": int(n),
        "seed": int(seed),
        "prior_relevant": prior_relevant,
        "irrelevant": source,
    }
    settings.update({k: v for k, v in simulate_options.items() if k not in ("robot", "stats")})
    return Calibration(
        relevant=fit_chi2(relevant_betas),
        irrelevant=fit_chi2(irrelevant_betas),
        prior_relevant=prior,
        counts={"relevant": int(relevant_betas.size), "irrelevant": int(irrelevant_betas.size)},
        relevant_betas=relevant_betas.tolist(),
        irrelevant_betas=irrelevant_betas.tolist(),
        scenarios=[s.name for s in loaded],
        settings=settings,
        details=details,
        learner_model=learner_model,
    )


def format_report(cal: Calibration) -> str:
    """What `corrigible calibrate` prints."""

    def dens(d: Density) -> str:
        return f"chi2(df {d[0]:.4g}, loc {d[1]:g}, scale {d[2]:.4g})  (mean {d[0] * d[2]:.4g})"

    out = [
        f"calibration on {', '.join(cal.scenarios)}, {cal.learner_model or 'unrecorded'} "
        f"features  ({cal.settings})"
    ]
    for d in cal.details:
        out.append(
            f"  {d['scenario']:<18} relevant {d['relevant']:>4}  irrelevant {d['irrelevant']:>4}"
            f"  (shared: {', '.join(d['shared']) or '-'}; irrelevant from "
            f"{', '.join(d['foreign']) or d['irrelevant_source']}; dropped: "
            f"{d['small_push']} small pushes, {d['unsolved']} unsolved, {d['capped']} capped)"
        )
    out.append(f"P(beta | relevant)   = {dens(cal.relevant)}   n = {cal.counts['relevant']}")
    out.append(f"P(beta | irrelevant) = {dens(cal.irrelevant)}   n = {cal.counts['irrelevant']}")
    out.append(f"P(E = 1)             = {cal.prior_relevant:.4g}")
    try:
        t = cal.threshold_beta()
    except ParameterError as e:
        out.append(f"no decision threshold: {e}")
        return "\n".join(out)
    sr, si = cal.separation(t)
    out.append(f"threshold: P(E = 1 | beta) = 1/2 at beta-hat = {t:.4g}")
    others = [b for b, _ in cal.crossings() if abs(b - t) > 1e-9 * t]
    if others:
        out.append(
            f"  (P(E = 1 | beta) also crosses 1/2 at {', '.join(f'{b:.3g}' for b in others)})"
        )
    out.append(
        f"separation: {100 * sr:.1f}% of relevant betas at or above it, "
        f"{100 * si:.1f}% of irrelevant betas below it"
    )
    return "\n".join(out)


__all__ = [
    "Calibration",
    "DEFAULT_RATIONALITY",
    "DEFAULT_SCENARIOS",
    "calibrate",
    "digamma",
    "feature_labels",
    "fit_chi2",
    "format_report",
    "simulate_betas",
    "trigamma",
]
