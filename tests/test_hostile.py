"""Hostile input to the native core: sizes that wrap or exhaust memory, URDFs
built to crash the parser, values that overflow, and Ctrl-C during long calls.

Every case runs in its own interpreter, so a crash (SIGSEGV, SIGABRT) fails
that case instead of taking the test runner down. Each must end with the
library's own exception, naming the problem, within seconds. Regression tests
for the defects of issue 15; the persistence and CLI cases live in
test_persist_hostile.py and test_cli_hostile.py.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import textwrap
import time

import pytest

SETUP = """
import numpy as np, corrigible
from corrigible import features as F
R = corrigible.Robot.from_urdf("franka_panda/panda.urdf", "panda_grasptarget")
HOME = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
GOAL = np.array([0.5, -0.2, 0.1, -2.0, 0.1, 1.9, 0.7])
FS = corrigible.FeatureSet(
    R, [F.Proximity("laptop", "laptop", 0.15), F.Height("table", 0.0, 0.5)],
    {"laptop": [0.5, 0.0, 0.2]},
)
XI = np.linspace(HOME, GOAL, 20)
D = corrigible.Deformation(20, 0.05, window=5)
TRACE = np.random.default_rng(0).random((10, 15))

def urdf(joints, links=("a", "b")):
    body = "".join(f'<link name="{n}"/>' for n in links)
    return f'<robot name="r">{body}{joints}</robot>'

LIMIT = '<limit lower="-1" upper="1" effort="1" velocity="1"/>'
def revolute(name="j", parent="a", child="b", extra=LIMIT):
    return (f'<joint name="{name}" type="revolute"><parent link="{parent}"/>'
            f'<child link="{child}"/><axis xyz="0 0 1"/>{extra}</joint>')
"""

# (id, code, expected exception class name, a fragment of its message)
CASES = [
    # Sizes whose products wrap past 2**64 (a heap overflow before).
    (
        "wrapping deformation",
        "corrigible.Deformation(2**63 - 2, 0.05, window=2**63 - 4)",
        "ParameterError",
        "n_waypoints",
    ),
    (
        "wrapping hidden width",
        "corrigible.train_feature('f', [TRACE], hidden=[2**62])",
        "ParameterError",
        "hidden",
    ),
    # Allocations with no bound (SIGABRT or a PanicException before).
    (
        "huge window",
        "corrigible.Deformation(10**6, 0.05, window=10**6 - 2)",
        "ParameterError",
        "between 2 and 10000",
    ),
    (
        "huge deformation",
        "corrigible.Deformation(10**12, 0.05, window=5)",
        "ParameterError",
        "n_waypoints",
    ),
    (
        "huge plan",
        "corrigible.plan(FS, [1.0, 1.0], HOME, GOAL, 10**12)",
        "ParameterError",
        "n_waypoints",
    ),
    (
        "plan of 2**62",
        "corrigible.plan(FS, [1.0, 1.0], HOME, GOAL, 2**62)",
        "ParameterError",
        "n_waypoints",
    ),
    (
        "huge epochs",
        "corrigible.train_feature('f', [TRACE], epochs=10**15)",
        "ParameterError",
        "epochs",
    ),
    (
        "huge batch",
        "corrigible.train_feature('f', [TRACE], batch_size=10**15)",
        "ParameterError",
        "batch_size",
    ),
    (
        "huge layer",
        "corrigible.train_feature('f', [TRACE], hidden=[10**9])",
        "ParameterError",
        "hidden",
    ),
    (
        "many layers",
        "corrigible.train_feature('f', [TRACE], hidden=[2] * 100)",
        "ParameterError",
        "hidden",
    ),
    (
        "broadcast trajectory",
        "FS.phi(np.broadcast_to(HOME, (10**10, 7)))",
        "ParameterError",
        "values",
    ),
    (
        "too many threads",
        "corrigible.batch_detect(FS, XI[None], np.ones((1, 7)), [3], D, threads=10**6)",
        "ParameterError",
        "threads",
    ),
    (
        "too many iterations",
        "corrigible.optimal_correction(FS, XI, FS.phi(XI), D, 3, max_iterations=10**12)",
        "ParameterError",
        "max_iterations",
    ),
    # URDFs.
    (
        "URDF nested 20,000 deep",
        'corrigible.Robot.from_urdf_string(\'<robot name="r"><link name="a"><visual>\''
        " + '<g>' * 20000 + '</g>' * 20000 + '</visual></link></robot>', 'a')",
        "UrdfError",
        "nest",
    ),
    (
        "URDF of fixed joints only",
        'corrigible.Robot.from_urdf_string(urdf(\'<joint name="j" type="fixed"><parent link="a"/>'
        "<child link=\"b\"/></joint>'), 'b')",
        "UrdfError",
        "no movable joint",
    ),
    (
        "URDF with duplicate joints",
        "corrigible.Robot.from_urdf_string(urdf(revolute() + revolute(parent='b', child='c'),"
        " ('a', 'b', 'c')), 'c')",
        "UrdfError",
        "two joints are named 'j'",
    ),
    (
        "URDF with a duplicate link",
        "corrigible.Robot.from_urdf_string(urdf(revolute(), ('a', 'b', 'b')), 'b')",
        "UrdfError",
        "two links are named 'b'",
    ),
    (
        "revolute joint without limits",
        "corrigible.Robot.from_urdf_string(urdf(revolute(extra='')), 'b')",
        "UrdfError",
        "continuous",
    ),
    (
        "URDF origin of 1e308",
        "corrigible.Robot.from_urdf_string("
        "urdf(revolute(extra=LIMIT + '<origin xyz=\"1e308 0 0\"/>')), 'b')",
        "UrdfError",
        "1e308",
    ),
    # Values that overflow or say nothing.
    ("complex trajectory", "FS.phi(XI + 5j)", "TypeError", "complex"),
    (
        "orientation that is not a rotation",
        "R.ik([0.4, 0.0, 0.3], HOME, orientation=np.diag([2.0, 1.0, 1.0]))",
        "ParameterError",
        "not a rotation",
    ),
    (
        "theta of 1e308",
        "corrigible.trajectory_cost(FS, [1e308, 1.0], XI)",
        "ParameterError",
        "theta",
    ),
    (
        "smoothness of 1e308",
        "corrigible.trajectory_cost(FS, [1.0, 1.0], XI, smoothness=1e308)",
        "ParameterError",
        "smoothness",
    ),
    (
        "u_norm_max of 1e300",
        "corrigible.optimal_correction(FS, XI, FS.phi(XI) + 0.01, D, 3, u_norm_max=1e300)",
        "ParameterError",
        "u_norm_max",
    ),
    (
        "p_relevant(nan)",
        "corrigible.RelevanceModel().p_relevant(float('nan'))",
        "ParameterError",
        "beta",
    ),
    ("p_relevant(-1)", "corrigible.RelevanceModel().p_relevant(-1.0)", "ParameterError", "beta"),
    (
        "a huge value is printed short",
        "corrigible.Deformation(20, -1e300, window=5)",
        "ParameterError",
        "-1e300",
    ),
]


def run_python(code: str, timeout: float = 60.0) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=timeout
    )


@pytest.mark.parametrize("case", CASES, ids=[c[0] for c in CASES])
def test_hostile_input_raises_a_named_error(case):
    _, code, expected, fragment = case
    probe = SETUP + textwrap.dedent(f"""
        import time
        t = time.monotonic()
        try:
            {code}
        except Exception as e:
            print("RAISED", type(e).__name__, round(time.monotonic() - t, 3), "|", e)
        else:
            print("NO ERROR")
    """)
    p = run_python(probe)
    assert p.returncode == 0, f"the interpreter died ({p.returncode}): {p.stderr[-800:]}"
    line = p.stdout.strip().splitlines()[-1]
    assert line.startswith(f"RAISED {expected} "), line
    assert fragment in line.split("|", 1)[1], line
    seconds = float(line.split()[2])
    assert seconds < 5.0, f"refusing took {seconds} s: {line}"


def test_set_object_during_a_batch_in_another_thread():
    """A FeatureSet changed while a batch runs on it: the batch keeps its own
    snapshot, the change applies to later calls, and nothing raises PyO3's
    bare 'Already borrowed'."""
    probe = SETUP + textwrap.dedent("""
        import threading
        xs = np.repeat(XI[None], 400, axis=0)
        us = np.tile([0.0, 2.0, 0.0, -2.0, 0.0, 1.0, 0.0], (400, 1))
        errors = []
        def batch():
            try:
                for _ in range(5):
                    corrigible.batch_detect(FS, xs, us, [3] * 400, D, threads=2)
            except Exception as e:
                errors.append(repr(e))
        t = threading.Thread(target=batch)
        t.start()
        for k in range(200):
            FS.set_object("laptop", [0.5, 0.001 * k, 0.2])
        t.join()
        assert not errors, errors
        assert abs(FS.objects["laptop"][1] - 0.199) < 1e-12
        print("OK")
    """)
    p = run_python(probe)
    assert p.returncode == 0 and p.stdout.strip().endswith("OK"), p.stderr[-800:]


# Long native calls and how each is started (after SETUP). The planner polls the
# stop flag once per SQP step, not inside a step's QP solve. With the banded QP
# solver (rust/planner/ipm.rs) a T = 2000 plan converges in 17 steps and ~1.2 s,
# too close to the 1 s at which the signal is sent; at T = 4000 a step takes
# ~0.14 s on this machine, so the latency bound keeps its margin.
LONG_CALLS = {
    "plan": "corrigible.plan(FS, [1.0, 1.0], HOME, GOAL, 4000, max_iterations=10**6,"
    " tolerance=1e-300, min_trust_radius=1e-300)",
    "batch": "corrigible.batch_optimal_correction(FS, np.repeat(XI[None], 100000, axis=0),"
    " np.tile(FS.phi(XI) + [0.05, -0.05], (100000, 1)), D, np.full(100000, 3))",
    "shift": "corrigible.shift_trajectory(R, np.linspace(HOME, GOAL, 10000), [0.3, 0.3, 0.3])",
    "training": "corrigible.train_feature('f', [np.random.default_rng(1).random((300, 15))] * 3,"
    " epochs=10**6)",
}


@pytest.mark.skipif(os.name != "posix", reason="sends SIGINT")
@pytest.mark.parametrize("call", sorted(LONG_CALLS))
def test_ctrl_c_stops_a_long_native_call_within_half_a_second(call):
    probe = SETUP + textwrap.dedent(f"""
        import sys, time
        print("START", flush=True)
        try:
            {LONG_CALLS[call]}
        except KeyboardInterrupt:
            print("STOPPED", time.monotonic(), flush=True)
        else:
            print("FINISHED", flush=True)
    """)
    p = subprocess.Popen(
        [sys.executable, "-c", probe], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    try:
        assert p.stdout.readline().strip() == "START", p.stderr.read()
        time.sleep(1.0)  # well inside the call
        sent = time.monotonic()
        p.send_signal(signal.SIGINT)
        out, err = p.communicate(timeout=30)
    finally:
        p.kill()
    words = out.split()
    assert words and words[0] == "STOPPED", f"{out} {err[-800:]}"
    latency = float(words[1]) - sent
    assert latency < 0.5, f"{call}: KeyboardInterrupt {latency:.3f} s after Ctrl-C"


def test_fuzzed_arguments_never_crash_the_interpreter():
    """Hypothesis draws shapes, sizes and values (NaN, inf, huge, tiny,
    negative, wrapping integers) for the core's entry points; each call must
    answer or raise corrigible's own error or TypeError, never crash or let a
    PanicException through. Runs in its own interpreter."""
    probe = SETUP + textwrap.dedent("""
        from hypothesis import given, settings, HealthCheck, strategies as st
        from corrigible.errors import Error

        values = st.one_of(
            st.floats(allow_nan=True, allow_infinity=True), st.just(1e300), st.just(-1e-300),
            st.floats(-4, 4),
        )
        sizes = st.one_of(
            st.integers(-3, 40), st.integers(9_990, 10_010), st.just(2**62), st.just(2**63 - 1),
        )
        arrays = st.builds(
            lambda shape, fill: np.full(shape, fill),
            st.lists(st.integers(0, 25), min_size=0, max_size=3).map(tuple), values,
        )

        def call(f, *args, **kw):
            try:
                f(*args, **kw)
            except (Error, TypeError, OverflowError):
                pass  # OverflowError: a Python int too large for the argument's type

        @settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
        @given(n=sizes, window=st.one_of(st.none(), sizes), mu=values, q=arrays, xi=arrays,
               t=sizes, width=sizes, threads=st.one_of(st.none(), sizes))
        def fuzz(n, window, mu, q, xi, t, width, threads):
            call(corrigible.Deformation, n, mu, window=window)
            call(R.fk, q)
            call(R.jacobian, q)
            call(FS.phi, xi)
            call(FS.jacobian, xi)
            call(corrigible.trajectory_cost, FS, [1.0, 1.0], xi)
            index = t % 40 if t > 0 else t
            call(corrigible.optimal_correction, FS, XI, FS.phi(XI) + 0.01, D, index)
            # Large plans are slow, not dangerous (test_ctrl_c covers them).
            call(corrigible.plan, FS, [1.0, 1.0], HOME, GOAL, t if t < 60 or t > 10_000 else 60,
                 max_iterations=3)
            call(corrigible.train_feature, "f", [TRACE], hidden=[width], epochs=1)
            call(corrigible.batch_detect, FS, XI[None], np.ones((1, 7)), [3], D, threads=threads)

        fuzz()
        print("OK")
    """)
    p = run_python(probe, timeout=300)
    assert p.returncode == 0 and p.stdout.strip().endswith("OK"), (
        f"rc {p.returncode}: {p.stdout[-400:]} {p.stderr[-1500:]}"
    )
