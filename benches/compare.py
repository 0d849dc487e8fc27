"""corrigible side by side with a plain numpy/scipy/PyBullet reference (not a test).

    cd /tmp && python3 /work/main/benches/compare.py

The same computations, on the same inputs and in the same run, once through
corrigible's Python API and once through the reference a researcher would write
with numpy, scipy.optimize and PyBullet's own kinematics; each stage checks that
the two give the same answers before the medians are compared. Setting: the Panda
(panda_grasptarget), T = 20, the bundled `laptop_moved` scenario's geometry and
the learner's features (two proximity features, sigma from the scenario, objects
at their training positions), xi_R = the learner's first plan, u_H = the simulated
human's push on it.

Stages:
  1. Phi and dPhi/dxi               reference: PyBullet FK + calculateJacobian per waypoint
  2. one u* solve                   reference: scipy SLSQP, numpy windowed deformation
     (2b: the same from u_H, as explain_push and diagnose start it; SLSQP from u_H too)
  3. IK of xi_R shifted by Delta    reference: pybullet.calculateInverseKinematics per waypoint
  4. one Algorithm 2 diagnosis      reference: 3 twice (xi_R, xi_H) + 2 per changed feature
  5. Python overhead of tiny calls  against the Rust (criterion) medians in benches/README.md

then corrigible's growth in T and M as log-log slopes. OPENBLAS_CORETYPE is left as
found (it is printed). Times are medians of time.perf_counter runs after untimed
warm-up runs. About 10 s on a 2-CPU machine.
"""

from __future__ import annotations

import datetime
import os
import platform
import statistics
import time
from importlib import metadata

import corrigible
import numpy as np
import pybullet
import pybullet_data
import scipy
from corrigible import features as F
from corrigible.runner import make_human, make_learner
from corrigible.scenario import endpoints, load
from scipy.optimize import minimize

SCENARIO = "laptop_moved"
#: Criterion medians from benches/README.md (## Results), in seconds: used only when
#: `cargo bench --bench core` has not left its own estimates (see rust_median).
RUST_README = {
    "deformation_apply/windowed,T=20": 89.8e-9,
    "fk_jacobian": 127.8e-9,
}


def rust_median(key: str) -> tuple[float, str]:
    """The Rust-only time of `key`: criterion's last median on this machine if
    `cargo bench --bench core` has run (target/criterion/<key>/new/estimates.json,
    or under $CARGO_TARGET_DIR), else the figure in benches/README.md."""
    import json
    from pathlib import Path

    root = Path(os.environ.get("CARGO_TARGET_DIR", Path(__file__).resolve().parents[1] / "target"))
    est = root / "criterion" / Path(*key.split("/")) / "new" / "estimates.json"
    try:
        return json.loads(est.read_text())["median"]["point_estimate"] * 1e-9, "criterion"
    except (OSError, ValueError, KeyError):
        return RUST_README[key], "README"


RUST = {k: rust_median(k) for k in RUST_README}
#: The Algorithm 2 rule both sides follow: a feature whose shifted value changed
#: by at most this much needs no correction (corrigible's default).
FEATURE_TOLERANCE = 1e-3
#: A constraint row of u* whose gradient (w.r.t. u) is below this norm is flat
#: (corrigible's default gradient_tolerance); SLSQP gets only the others.
GRADIENT_TOLERANCE = 1e-12
#: Reference u* counts as converged when every constraint (dropped rows too) is
#: met to this (PyBullet's link positions carry ~1e-8 m of rounding).
REFERENCE_RESIDUAL = 1e-8
#: Both IKs must put the end effector this close to its shifted target.
IK_POSITION = 1e-4
#: Stage 4: |u*_Delta| of the two diagnoses may differ by this much, relative. The
#: two IKs return different valid solutions (the Panda is redundant: each shifted
#: pose has a one-dimensional self-motion set, and the two solvers stop at points of
#: it about 0.01 rad apart), and u*_Delta is solved on those joint configurations.
U_SHIFTED_TOLERANCE = 1e-3
#: On the very same shifted trajectory the two u*_Delta must agree to this (stage 2's).
U_TOLERANCE = 1e-4


# ---------------------------------------------------------------- timing


def timed(fn, repeats: int, warmup: int = 2) -> list[float]:
    for _ in range(warmup):
        fn()
    out = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return out


def per_call(fn, calls: int, batches: int) -> float:
    """Median over `batches` of the mean time of `calls` back-to-back calls."""
    for _ in range(calls):
        fn()
    out = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(calls):
            fn()
        out.append((time.perf_counter() - t0) / calls)
    return statistics.median(out)


def fmt(seconds: float) -> str:
    for unit, scale in (("s", 1.0), ("ms", 1e-3), ("us", 1e-6)):
        if seconds >= scale:
            return f"{seconds / scale:.3g} {unit}"
    return f"{seconds / 1e-9:.3g} ns"


def slope(xs, ys) -> float:
    return float(np.polyfit(np.log(xs), np.log(ys), 1)[0])


# ---------------------------------------------------------------- the reference


class PyBulletPanda:
    """The arm in a headless PyBullet world, used only through PyBullet's own
    kinematics (resetJointState, getLinkState, calculateJacobian,
    calculateInverseKinematics)."""

    def __init__(self, urdf: str, ee_link: str):
        self.client = pybullet.connect(pybullet.DIRECT)
        pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=self.client)
        self.body = pybullet.loadURDF(urdf, useFixedBase=True, physicsClientId=self.client)
        info = [
            pybullet.getJointInfo(self.body, j, physicsClientId=self.client)
            for j in range(pybullet.getNumJoints(self.body, physicsClientId=self.client))
        ]
        self.ee = next(i[0] for i in info if i[12].decode() == ee_link)
        # Every movable joint (7 arm joints and 2 fingers): calculateJacobian and
        # calculateInverseKinematics work on all of them.
        self.movable = [i[0] for i in info if i[2] != pybullet.JOINT_FIXED]
        self.arm = [i[0] for i in info if i[2] == pybullet.JOINT_REVOLUTE]
        self.lower = [info[j][8] for j in self.movable]
        self.upper = [info[j][9] for j in self.movable]
        self.ranges = [hi - lo for lo, hi in zip(self.lower, self.upper)]
        self.arm_lower = np.array([info[j][8] for j in self.arm])
        self.arm_upper = np.array([info[j][9] for j in self.arm])
        self.fingers = [0.0] * (len(self.movable) - len(self.arm))
        self.dof = len(self.arm)

    def set(self, q) -> None:
        for j, v in zip(self.arm, q):
            pybullet.resetJointState(self.body, j, float(v), physicsClientId=self.client)

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        """End-effector link-frame position (3,) and quaternion (x, y, z, w)."""
        self.set(q)
        s = pybullet.getLinkState(
            self.body, self.ee, computeForwardKinematics=True, physicsClientId=self.client
        )
        return np.array(s[4]), np.array(s[5])

    def jacobian_v(self, q) -> np.ndarray:
        """(3, dof) linear Jacobian at the link-frame origin (localPosition = 0)."""
        n = len(self.movable)
        lin, _ = pybullet.calculateJacobian(
            self.body,
            self.ee,
            [0.0, 0.0, 0.0],
            [float(v) for v in q] + self.fingers,
            [0.0] * n,
            [0.0] * n,
            physicsClientId=self.client,
        )
        return np.array(lin)[:, : self.dof]

    def ik(self, target, orientation, seed, iterations=20, calls=20):
        """calculateInverseKinematics with the orientation and the joint limits and
        ranges, re-called from its own result (rest pose = the current iterate) until
        the pose is within 1e-5 m and 1e-4 rad; one call keeps pulling towards its
        rest pose and stalls millimetres short on a 40 cm shift."""
        q = np.array(seed, dtype=float)
        for _ in range(calls):
            self.set(q)
            sol = pybullet.calculateInverseKinematics(
                self.body,
                self.ee,
                list(target),
                list(orientation),
                lowerLimits=self.lower,
                upperLimits=self.upper,
                jointRanges=self.ranges,
                restPoses=list(q) + self.fingers,
                maxNumIterations=iterations,
                residualThreshold=1e-10,
                physicsClientId=self.client,
            )
            q = np.clip(np.array(sol[: self.dof]), self.arm_lower, self.arm_upper)
            p, o = self.fk(q)
            if np.linalg.norm(p - target) < 1e-5 and quat_angle(o, orientation) < 1e-4:
                break
        return q


def quat_angle(a, b) -> float:
    """Rotation angle between quaternions (x, y, z, w), by atan2 (arccos of the dot
    product loses ~1e-4 rad to PyBullet's float rounding)."""
    x1, y1, z1, w1 = a
    x2, y2, z2, w2 = b
    w = w1 * w2 + x1 * x2 + y1 * y2 + z1 * z2
    v = np.array(
        [
            w1 * x2 - x1 * w2 - (y1 * z2 - z1 * y2),
            w1 * y2 - y1 * w2 - (z1 * x2 - x1 * z2),
            w1 * z2 - z1 * w2 - (x1 * y2 - y1 * x2),
        ]
    )
    return float(2.0 * np.arctan2(np.linalg.norm(v), abs(w)))


def ref_phi(arm, xi, objects, sigmas) -> np.ndarray:
    """(M,) sum over waypoints of exp(-|p_ee - o|^2 / (2 sigma^2))."""
    phi = np.zeros(len(sigmas))
    for q in xi:
        d = arm.fk(q)[0] - objects
        phi += np.exp(-np.sum(d * d, axis=1) / (2 * sigmas**2))
    return phi


def ref_phi_jac(arm, xi, objects, sigmas) -> tuple[np.ndarray, np.ndarray]:
    """Phi (M,) and dPhi/dxi (M, T*dof), xi flattened row-major."""
    T, n = xi.shape
    phi = np.zeros(len(sigmas))
    jac = np.zeros((len(sigmas), T, n))
    for t, q in enumerate(xi):
        d = arm.fk(q)[0] - objects  # (M, 3)
        jv = arm.jacobian_v(q)  # (3, n)
        val = np.exp(-np.sum(d * d, axis=1) / (2 * sigmas**2))
        phi += val
        jac[:, t, :] = -(val / sigmas**2)[:, None] * (d @ jv)
    return phi, jac.reshape(len(sigmas), T * n)


def window_shape(n_waypoints: int, mu: float, window: int, index: int) -> np.ndarray:
    """(T,) weight of a unit correction at `index`: the `window` waypoints after it
    move along H = R^-1 e_1, R = K^T K for the (n+2) x n second-difference matrix K,
    scaled to |H| = sqrt(n), times mu."""
    K = np.zeros((window + 2, window))
    for j in range(window):
        K[j : j + 3, j] = (1.0, -2.0, 1.0)
    e1 = np.zeros(window)
    e1[0] = 1.0
    h = np.linalg.solve(K.T @ K, e1)
    out = np.zeros(n_waypoints)
    out[index + 1 : index + 1 + window] = h * mu * np.sqrt(window) / np.linalg.norm(h)
    return out


def ref_u_star(arm, xi_base, target, objects, sigmas, shape, initial=None) -> dict:
    """argmin |u|^2 s.t. Phi_S(xi_base + shape u^T) = target, by SLSQP, with the
    analytic gradients, from 0 or `initial`; rows whose gradient vanishes there are
    left out of SLSQP (they make its least-squares subproblem singular) and only
    checked at the end."""
    T, n = xi_base.shape
    target = np.asarray(target, dtype=float)
    cache: dict = {}

    def evaluate(u):
        key = u.tobytes()
        if key not in cache:
            cache.clear()
            phi, jac = ref_phi_jac(arm, xi_base + np.outer(shape, u), objects, sigmas)
            cache[key] = (phi - target, np.einsum("mtj,t->mj", jac.reshape(-1, T, n), shape))
        return cache[key]

    u0 = np.zeros(n) if initial is None else np.asarray(initial, dtype=float)
    keep = np.linalg.norm(evaluate(u0)[1], axis=1) > GRADIENT_TOLERANCE
    if keep.any():
        res = minimize(
            lambda u: u @ u,
            u0,
            jac=lambda u: 2 * u,
            method="SLSQP",
            constraints=[
                {
                    "type": "eq",
                    "fun": lambda u: evaluate(u)[0][keep],
                    "jac": lambda u: evaluate(u)[1][keep],
                }
            ],
            # ftol is absolute on |u|^2 (40 to 150 here). At 1e-10 or below, SLSQP can
            # spend all 200 iterations on PyBullet's float rounding (~1e-9 in Phi)
            # with the answer already found; 1e-8 stops there.
            options={"ftol": 1e-8, "maxiter": 200},
        )
        u, ok, nit, msg = res.x, bool(res.success), int(res.nit), res.message
    else:
        u, ok, nit, msg = u0, True, 0, "every row flat"
    residual = float(np.max(np.abs(evaluate(u)[0])))
    return {
        "u": u,
        "converged": ok and residual <= REFERENCE_RESIDUAL,
        "residual": residual,
        "iterations": nit,
        "message": msg,
        "dropped": int((~keep).sum()),
    }


def slsqp_all_rows(arm, xi_base, target, objects, sigmas, shape) -> str:
    """What SLSQP says when the flat rows are left in (the prior art's failure)."""
    T, n = xi_base.shape

    def g(u):
        phi, jac = ref_phi_jac(arm, xi_base + np.outer(shape, u), objects, sigmas)
        return phi - target, np.einsum("mtj,t->mj", jac.reshape(-1, T, n), shape)

    res = minimize(
        lambda u: u @ u,
        np.zeros(n),
        jac=lambda u: 2 * u,
        method="SLSQP",
        constraints=[{"type": "eq", "fun": lambda u: g(u)[0], "jac": lambda u: g(u)[1]}],
        options={"ftol": 1e-8, "maxiter": 200},
    )
    return f"success={res.success}, '{res.message}' after {res.nit} iterations"


def ref_shift(arm, xi, delta) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Every end-effector position moved by delta, orientation kept, by PyBullet IK.
    Waypoint 0 is seeded with itself, waypoint t with the previous shifted waypoint
    plus the original step (continuity on a redundant arm). Returns the shifted
    trajectory and each waypoint's position and orientation error (by FK)."""
    out = np.zeros_like(xi)
    pos_err, ori_err = np.zeros(len(xi)), np.zeros(len(xi))
    for t, q in enumerate(xi):
        p, o = arm.fk(q)
        target = p + delta
        seed = q if t == 0 else np.clip(out[t - 1] + q - xi[t - 1], arm.arm_lower, arm.arm_upper)
        out[t] = arm.ik(target, o, seed)
        p_new, o_new = arm.fk(out[t])
        pos_err[t] = np.linalg.norm(p_new - target)
        ori_err[t] = quat_angle(o_new, o)
    return out, pos_err, ori_err


def ref_beta(u_h, u_star, lam, k=None, beta_max=1e6) -> float:
    """eq. (12), beta = k / (2 lambda (|u_H|^2 - |u*|^2)), k = dof by default, with
    the same conventions as corrigible (|gap| when |u*| > |u_H|, capped at beta_max
    when the gap is within 1e-9 |u_H|^2)."""
    h2, s2 = float(u_h @ u_h), float(u_star @ u_star)
    k = len(u_h) if k is None else k
    gap = h2 - s2
    if abs(gap) <= max(1e-12, 1e-9 * h2):
        return beta_max
    return min(k / (2 * lam * abs(gap)), beta_max)


def ref_diagnose(arm, xi_r, u_h, shape, delta, objects, sigmas, lam, k) -> dict:
    xi_h = xi_r + np.outer(shape, u_h)
    xr, er_r, eo_r = ref_shift(arm, xi_r, delta)
    xh, er_h, eo_h = ref_shift(arm, xi_h, delta)
    phi_rs, phi_hs = ref_phi(arm, xr, objects, sigmas), ref_phi(arm, xh, objects, sigmas)
    out = []
    for i in range(len(sigmas)):
        if abs(phi_hs[i] - phi_rs[i]) <= FEATURE_TOLERANCE:
            c = {"u": np.zeros(len(u_h)), "converged": True, "residual": 0.0, "iterations": 0}
        else:
            c = ref_u_star(arm, xr, [phi_hs[i]], objects[i : i + 1], sigmas[i : i + 1], shape)
        beta = ref_beta(u_h, c["u"], lam, k) if c["converged"] else 0.0
        out.append(
            {"u_star": c, "beta": beta, "phi_r_shifted": phi_rs[i], "phi_h_shifted": phi_hs[i]}
        )
    return {
        "features": out,
        "xi_r_shifted": xr,
        "position_error": max(er_r.max(), er_h.max()),
        "orientation_error": max(eo_r.max(), eo_h.max()),
    }


# ---------------------------------------------------------------- the setting


def setting():
    s = load(SCENARIO)
    robot = corrigible.Robot.from_urdf(s.urdf, s.ee_link)
    start, goal = endpoints(s, robot)
    learner = make_learner(s, robot)
    human = make_human(s, robot, np.random.default_rng(s.seed))
    xi = np.ascontiguousarray(learner.plan(start, goal, s.waypoints).xi)
    index = human.choose_index(xi, learner.deformation)
    u_h = np.asarray(human.correct(xi, learner.deformation, index=index).u, dtype=float)
    specs = [s.feature(n) for n in s.learner_features]
    assert all(f.kind == "proximity" and not f.params["planar"] for f in specs)
    objects = np.array([s.object(f.objects[0]).train for f in specs])
    sigmas = np.array([f.params["sigma"] for f in specs])
    laptop = s.object("laptop")
    delta = laptop.train - laptop.test
    return s, robot, learner, xi, index, u_h, objects, sigmas, delta


def main() -> None:
    t_start = time.perf_counter()
    s, robot, learner, xi, index, u_h, objects, sigmas, delta = setting()
    fs, D = learner.feature_set, learner.deformation
    arm = PyBulletPanda(s.urdf, s.ee_link)
    assert arm.dof == robot.dof
    model = corrigible.RelevanceModel()
    print(f"corrigible side by side with numpy/scipy/PyBullet -- {datetime.date.today()}")
    print(
        f"python {platform.python_version()}, numpy {np.__version__}, scipy {scipy.__version__}, "
        f"pybullet {metadata.version('pybullet')}, {os.cpu_count()} CPUs, "
        f"OPENBLAS_CORETYPE={os.environ.get('OPENBLAS_CORETYPE', '(unset)')}"
    )
    print(
        f"{SCENARIO}: T = {len(xi)}, features {fs.names} (sigma {sigmas.tolist()}), push at "
        f"waypoint {index}, |u_H| = {np.linalg.norm(u_h):.3f} Nm, "
        f"Delta = {np.round(delta, 3).tolist()}"
    )
    shape = window_shape(len(xi), D.mu, D.window, index)
    shape_err = float(np.abs(shape - D.shape(index)).max())
    print(f"numpy deformation shape vs Deformation.shape: max |diff| = {shape_err:.1e}")
    rows = []

    # 1. Phi and its Jacobian -----------------------------------------------------
    phi_c, jac_c = fs.phi(xi), fs.jacobian(xi)
    phi_r, jac_r = ref_phi_jac(arm, xi, objects, sigmas)
    e_phi, e_jac = np.abs(phi_c - phi_r).max(), np.abs(jac_c - jac_r).max()
    ok1 = e_phi <= 1e-6 and e_jac <= 1e-6
    tc = statistics.median(timed(lambda: (fs.phi(xi), fs.jacobian(xi)), 3000, 50))
    tr = statistics.median(timed(lambda: ref_phi_jac(arm, xi, objects, sigmas), 300, 5))
    rows.append(
        ("1 Phi + dPhi/dxi (T=20, M=2)", tc, tr, ok1, f"max|dPhi| {e_phi:.0e}, max|dJ| {e_jac:.0e}")
    )

    # 2. One u* solve (eq. 5, both features) ---------------------------------------
    target_c = fs.phi(D.apply(xi, u_h, index))
    target_r = ref_phi(arm, xi + np.outer(shape, u_h), objects, sigmas)
    c2 = corrigible.optimal_correction(fs, xi, target_c, D, index)
    r2 = ref_u_star(arm, xi, target_r, objects, sigmas, shape)
    rel2 = abs(c2.norm - np.linalg.norm(r2["u"])) / max(c2.norm, 1e-300)
    ok2 = c2.converged and r2["converged"] and rel2 <= U_TOLERANCE
    kept = slsqp_all_rows(arm, xi, target_r, objects, sigmas, shape)
    tc = statistics.median(
        timed(lambda: corrigible.optimal_correction(fs, xi, target_c, D, index), 1000, 20)
    )
    tr = statistics.median(
        timed(lambda: ref_u_star(arm, xi, target_r, objects, sigmas, shape), 15, 1)
    )
    rows.append(
        (
            "2 u* solve (T=20, S=both)",
            tc,
            tr,
            ok2,
            f"|u*| {c2.norm:.6f} vs {np.linalg.norm(r2['u']):.6f} (rel {rel2:.0e}); "
            f"{c2.status} in {c2.iterations} it / SLSQP {r2['iterations']} it, "
            f"{r2['dropped']} flat row dropped",
        )
    )
    print(f"SLSQP with the flat 'vase' row kept instead: {kept}")

    # 2b. The same u* from the human's push, as explain_push and diagnose solve it --
    c2b = corrigible.optimal_correction(fs, xi, target_c, D, index, initial=u_h)
    r2b = ref_u_star(arm, xi, target_r, objects, sigmas, shape, initial=u_h)
    rel2b = abs(c2b.norm - np.linalg.norm(r2b["u"])) / max(c2b.norm, 1e-300)
    ok2b = c2b.converged and r2b["converged"] and rel2b <= U_TOLERANCE
    tc = statistics.median(
        timed(
            lambda: corrigible.optimal_correction(fs, xi, target_c, D, index, initial=u_h),
            1000,
            20,
        )
    )
    tr = statistics.median(
        timed(lambda: ref_u_star(arm, xi, target_r, objects, sigmas, shape, u_h), 15, 1)
    )
    rows.append(
        (
            "2b u* solve from u_H (T=20, S=both)",
            tc,
            tr,
            ok2b,
            f"|u*| {c2b.norm:.6f} vs {np.linalg.norm(r2b['u']):.6f} (rel {rel2b:.0e}); "
            f"{c2b.status} in {c2b.iterations} it / SLSQP {r2b['iterations']} it, "
            f"{r2b['dropped']} flat row dropped",
        )
    )

    # 3. IK of the whole trajectory shifted by Delta ---------------------------------
    xs_c, unreachable = corrigible.shift_trajectory(robot, xi, delta)
    xs_r, pe_r, oe_r = ref_shift(arm, xi, delta)
    pe_c, oe_c = np.zeros(len(xi)), np.zeros(len(xi))
    for t, q in enumerate(xi):  # corrigible's shift checked with PyBullet's FK
        p, o = arm.fk(q)
        p_new, o_new = arm.fk(xs_c[t])
        pe_c[t], oe_c[t] = np.linalg.norm(p_new - (p + delta)), quat_angle(o_new, o)
    ok3 = not unreachable and pe_c.max() <= IK_POSITION and pe_r.max() <= IK_POSITION
    dq3 = float(np.abs(xs_c - xs_r).max())
    tc = statistics.median(timed(lambda: corrigible.shift_trajectory(robot, xi, delta), 1000, 20))
    tr = statistics.median(timed(lambda: ref_shift(arm, xi, delta), 20, 1))
    rows.append(
        (
            "3 IK shift of xi_R (T=20)",
            tc,
            tr,
            ok3,
            f"pos err {pe_c.max():.0e} / {pe_r.max():.0e} m, rot err {oe_c.max():.0e} / "
            f"{oe_r.max():.0e} rad; joints differ by <= {dq3:.3f} rad",
        )
    )

    # 4. One whole Algorithm 2 diagnosis ---------------------------------------------
    def diag_c():
        return corrigible.diagnose(
            fs,
            xi,
            u_h,
            D,
            index,
            delta,
            lam=learner.effort,
            k=learner.k,
            feature_tolerance=FEATURE_TOLERANCE,
        )

    def diag_r():
        return ref_diagnose(arm, xi, u_h, shape, delta, objects, sigmas, learner.effort, learner.k)

    dc, dr = diag_c(), diag_r()
    h2 = float(u_h @ u_h)
    lines4, ok4 = [], dc.reachable and dr["position_error"] <= IK_POSITION
    worst_beta, worst_same = 0.0, 0.0
    for i, (fc, fr) in enumerate(zip(dc.features, dr["features"])):
        pc, pr = model.p_relevant(fc.beta), model.p_relevant(fr["beta"])
        nc, nr = fc.u_star.norm, float(np.linalg.norm(fr["u_star"]["u"]))
        rel_u = abs(nc - nr) / nc if nc > 0 else abs(nr)
        rel_b = abs(fc.beta - fr["beta"]) / fc.beta
        # beta = k / (2 lam |h2 - s2|): a relative change e of |u*| moves it by about
        # amp * e, amp = 2 s2 / |h2 - s2|; so the beta tolerance follows from |u*|'s.
        amp = 2 * nc**2 / max(abs(h2 - nc**2), 1e-300)
        beta_tol = amp * U_SHIFTED_TOLERANCE + 1e-9
        worst_beta = max(worst_beta, rel_b)
        ok4 &= fc.u_star.converged and fr["u_star"]["converged"]
        ok4 &= (pc >= 0.5) == (pr >= 0.5) and rel_u <= U_SHIFTED_TOLERANCE and rel_b <= beta_tol
        same = ""
        if fc.u_star.iterations > 0:  # the reference u*_Delta on corrigible's shifted xi_R
            r = ref_u_star(
                arm,
                np.asarray(dc.xi_r_shifted),
                [fc.phi_h_shifted],
                objects[i : i + 1],
                sigmas[i : i + 1],
                shape,
            )
            rel_same = abs(nc - np.linalg.norm(r["u"])) / nc
            worst_same = max(worst_same, rel_same)
            ok4 &= r["converged"] and rel_same <= U_TOLERANCE
            same = f"; on corrigible's shifted xi_R: |u*| rel {rel_same:.0e}"
        lines4.append(
            f"    {fc.name:<7} |u*_Delta| {nc:.5f} vs {nr:.5f} (rel {rel_u:.0e}), beta_Delta "
            f"{fc.beta:.5g} vs {fr['beta']:.5g} (rel {rel_b:.0e}, tol {beta_tol:.0e}), "
            f"P(E=1) {pc:.4f} vs {pr:.4f}: {'explains' if pc >= 0.5 else 'no'} / "
            f"{'explains' if pr >= 0.5 else 'no'}{same}"
        )
    tc = statistics.median(timed(diag_c, 300, 10))
    tr = statistics.median(timed(diag_r, 15, 1))
    rows.append(
        (
            "4 Algorithm 2 diagnosis (2 features)",
            tc,
            tr,
            ok4,
            f"decisions {'agree' if ok4 else 'see below'}, betas within {worst_beta:.0e} rel "
            f"(same shifted base: |u*| within {worst_same:.0e})",
        )
    )

    # 5. Python overhead of tiny calls ---------------------------------------------------
    q0 = np.ascontiguousarray(xi[index])
    t_apply = per_call(lambda: D.apply(xi, u_h, index), 2000, 25)
    t_jac = per_call(lambda: robot.jacobian(q0), 2000, 25)
    overhead = [
        ("Deformation.apply, T=20", t_apply, "deformation_apply/windowed,T=20"),
        ("Robot.jacobian", t_jac, "fk_jacobian"),
    ]

    # ---- the table
    print()
    print(f"{'stage':<38} | {'corrigible':>10} | {'reference':>10} | {'ratio':>8} | agree")
    print("-" * 90)
    for name, tc, tr, ok, detail in rows:
        print(
            f"{name:<38} | {fmt(tc):>10} | {fmt(tr):>10} | {tr / tc:>7.0f}x | "
            f"{'yes' if ok else 'NO'}: {detail}"
        )
    print("  stage 4 per feature (corrigible vs reference):")
    print("\n".join(lines4))
    print(
        f"  shifted poses: corrigible max position error {dc.max_position_error:.1e} m; reference "
        f"{dr['position_error']:.1e} m, {dr['orientation_error']:.1e} rad"
    )
    for name, t, key in overhead:
        print(
            f"5 {name:<36} | {fmt(t):>10} | Rust {fmt(RUST[key][0]):>6} ({key}, "
            f"{RUST[key][1]}) | overhead {fmt(t - RUST[key][0])}"
        )

    # ---- growth of corrigible in T and M
    print()
    print("corrigible's growth (medians; slopes of log time against log T or log M)")
    slopes = growth(s, robot, learner, xi, index, u_h)

    # ---- the targets
    print()
    diag_ratio = rows[3][2] / rows[3][1]
    worst_overhead = max(t - RUST[k][0] for _, t, k in overhead)
    print("targets:")
    print(
        f"  diagnosis >= 1000x faster than the reference with every answer agreeing: "
        f"{diag_ratio:.0f}x, answers {'agree' if all(r[3] for r in rows) else 'DISAGREE'} -> "
        f"{'met' if diag_ratio >= 1000 and all(r[3] for r in rows) else 'NOT met'}"
    )
    print(
        f"  Python overhead per call < 5 us beyond Rust: worst {fmt(worst_overhead)} -> "
        f"{'met' if worst_overhead < 5e-6 else 'NOT met'}"
    )
    steep = {k: v for k, v in slopes.items() if v > 1.0}
    print(
        "  growth at most linear (slope <= 1): "
        + ", ".join(f"{k} {v:.2f}" for k, v in slopes.items())
        + (f" -> NOT met for {', '.join(steep)}" if steep else " -> met")
    )
    print(f"whole run {time.perf_counter() - t_start:.0f} s")


def growth(s, robot, learner, xi20, index20, u_h) -> dict:
    fs = learner.feature_set

    def resample(T):
        grid = np.linspace(0, len(xi20) - 1, T)
        return np.ascontiguousarray(
            np.column_stack(
                [np.interp(grid, np.arange(len(xi20)), xi20[:, j]) for j in range(xi20.shape[1])]
            )
        )

    def case(fs, xi, index, push):
        D = corrigible.Deformation(len(xi), learner.deformation.mu, learner.deformation.window)
        target = fs.phi(D.apply(xi, push, index))
        c = corrigible.optimal_correction(fs, xi, target, D, index)
        t_phi = statistics.median(timed(lambda: (fs.phi(xi), fs.jacobian(xi)), 1000, 20))
        t_u = statistics.median(
            timed(lambda: corrigible.optimal_correction(fs, xi, target, D, index), 200, 5)
        )
        return t_phi, t_u, c

    Ts = [20, 50, 100]
    rows = []
    for T in Ts:
        xi = resample(T)
        rows.append(case(fs, xi, round(index20 * (T - 1) / (len(xi20) - 1)), u_h))
    slopes = report(
        "T", Ts, rows, "M = 2 (the scenario's features), the same push u_H, index scaled"
    )

    # M proximity features on objects 6 to 10 cm off the end-effector path, spread
    # from 30% to 90% of the way (the push moves waypoints 14..18 of 20).
    ee = np.array([robot.fk(q) for q in xi20])
    Ms = [2, 5, 10]

    def scene(M):
        feats, objs = [], {}
        for k in range(M):
            at = (0.3 + 0.6 * k / (M - 1)) * (len(xi20) - 1)
            p = np.array([np.interp(at, np.arange(len(xi20)), ee[:, c]) for c in range(3)])
            a, r = 2.4 * k, 0.06 + 0.04 * ((k % 3) / 2)
            objs[f"o{k}"] = p + [r * np.cos(a), r * np.sin(a), -0.03 + 0.02 * (k % 4)]
            feats.append(F.Proximity(f"o{k}", f"o{k}", 0.15 + 0.02 * (k % 3)))
        return corrigible.FeatureSet(robot, feats, objs)

    nudge = 0.05 * u_h
    rows = [case(scene(M), xi20, index20, nudge) for M in Ms]
    slopes |= report(
        "M",
        Ms,
        rows,
        f"T = 20, S = all M features, a small push 0.05 u_H (|u| = {np.linalg.norm(nudge):.2f} Nm)",
    )
    full = []
    for M in Ms:
        fsM = scene(M)
        target = fsM.phi(learner.deformation.apply(xi20, u_h, index20))
        c = corrigible.optimal_correction(fsM, xi20, target, learner.deformation, index20)
        full.append(
            f"M={M}: {c.status} ({c.iterations} it, |u*| {c.norm:.3g}, residual {c.residual:.1e})"
        )
    print(
        f"  the same scenes with the full push (|u_H| = {np.linalg.norm(u_h):.2f} Nm, "
        "u_H itself feasible): " + "; ".join(full)
    )
    return slopes


def report(var, xs, rows, what) -> dict:
    print(f"  in {var} ({what}):")
    for x, (t_phi, t_u, c) in zip(xs, rows):
        print(
            f"    {var} = {x:>3}: Phi+Jacobian {fmt(t_phi):>8}   u* {fmt(t_u):>8} "
            f"({c.status}, {c.iterations} it, {fmt(t_u / max(c.iterations, 1))}/it)"
        )
    t_phi = [r[0] for r in rows]
    t_u = [r[1] for r in rows]
    per_it = [r[1] / max(r[2].iterations, 1) for r in rows]
    print(
        f"    slopes in {var}: Phi+Jacobian {slope(xs, t_phi):.2f}, u* {slope(xs, t_u):.2f} "
        f"(per SQP iteration {slope(xs, per_it):.2f})"
    )
    if not all(r[2].converged for r in rows):
        print(f"    (not every u* in {var} converged: its slope times failed solves)")
    return {f"Phi+J in {var}": slope(xs, t_phi), f"u* in {var}": slope(xs, t_u)}


if __name__ == "__main__":
    main()
