"""Bad input from Python gets a clear exception that names the problem, never a
Rust panic.

A panic inside the extension surfaces as ``pyo3_runtime.PanicException``, which
derives from BaseException, not Exception: ``pytest.raises(SomeError)`` does not
swallow it, so every test here that expects a specific class also fails on a
panic. The hypothesis tests catch BaseException explicitly and turn anything
that is not a ``corrigible.Error`` (or a TypeError for non-numeric input) into a
failure.

Documented behaviour, found while writing these tests:

* a non-numeric array (strings that are not numbers, ragged nested lists) is a
  TypeError whose message names the argument ("q: not an array of numbers");
  strings that numpy can parse ("1.5") are accepted as numbers;
* ``None`` as an array is a 0-d NaN array to numpy, so it is a ShapeError;
* a negative waypoint index is rejected by PyO3's integer conversion with an
  OverflowError, before corrigible sees it.

The extreme-value tests at the end of the file pin bugs the fuzzing once found, now fixed.
"""

from __future__ import annotations

import os
import subprocess
import sys

import corrigible
import numpy as np
import pytest
from corrigible import features as F
from corrigible.errors import (
    ConvergenceError,
    NonFiniteError,
    ParameterError,
    ShapeError,
    UnknownNameError,
    UnreachableError,
    UrdfError,
)

hypothesis = pytest.importorskip("hypothesis")
from hypothesis import given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402
from hypothesis.extra import numpy as hnp  # noqa: E402

PANDA = ("franka_panda/panda.urdf", "panda_grasptarget")
OBJECTS = {"vase": [0.48, 0.22, 0.25], "laptop": [0.55, -0.15, 0.10]}
T = 10
WINDOW = 3

MINIMAL_URDF = """<robot name="r">
  <link name="base"/>
  <link name="tip"/>
  <joint name="j" type="revolute">
    <parent link="base"/><child link="tip"/>
    <origin xyz="0 0 0.1" rpy="0 0 0"/>
    <axis xyz="0 0 1"/>
    <limit lower="-1" upper="1" effort="1" velocity="1"/>
  </joint>
</robot>"""


@pytest.fixture(scope="module")
def robot() -> corrigible.Robot:
    return corrigible.Robot.from_urdf(*PANDA)


@pytest.fixture(scope="module")
def q0(robot) -> np.ndarray:
    return np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])


@pytest.fixture(scope="module")
def xi(q0) -> np.ndarray:
    goal = q0 + np.array([0.4, 0.2, -0.3, 0.3, 0.2, -0.2, 0.1])
    return np.linspace(q0, goal, T)


@pytest.fixture(scope="module")
def fset(robot) -> corrigible.FeatureSet:
    return corrigible.FeatureSet(
        robot,
        [
            F.Proximity("vase", "vase", 0.15),
            F.Height("height", 0.0, 1.0),
            F.Upright("upright"),
            F.Efficiency("efficiency", 1.0),
        ],
        OBJECTS,
    )


@pytest.fixture(scope="module")
def deform() -> corrigible.Deformation:
    return corrigible.Deformation(T, 0.1, window=WINDOW)


def assert_named(err: pytest.ExceptionInfo, *words: str) -> None:
    msg = str(err.value)
    for w in words:
        assert w in msg, f"{w!r} not in message {msg!r}"


# ---------------------------------------------------------------- class hierarchy


def test_error_hierarchy():
    errors = corrigible.errors
    assert corrigible.Error is errors.Error
    for cls in (
        ShapeError,
        NonFiniteError,
        ParameterError,
        UnknownNameError,
        UrdfError,
        UnreachableError,
        ConvergenceError,
    ):
        assert issubclass(cls, corrigible.Error)
        assert issubclass(cls, Exception)
    for cls in (ShapeError, NonFiniteError, ParameterError, UrdfError):
        assert issubclass(cls, ValueError)
    assert issubclass(UnknownNameError, LookupError)


# ---------------------------------------------------------------- shapes


def test_q_of_wrong_length(robot):
    q6 = np.zeros(6)
    for method in (robot.fk, robot.ee_pose, robot.jacobian, robot.link_positions):
        with pytest.raises(ShapeError) as err:
            method(q6)
        assert_named(err, "q", "(7,)", "(6,)")
    with pytest.raises(ValueError):  # also a ValueError
        robot.fk(q6)
    with pytest.raises(ShapeError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q6)
    assert_named(err, "seed")


@pytest.mark.parametrize("bad", [np.zeros((7, 1)), np.zeros((1, 7)), 0.5, np.zeros(0), []])
def test_q_of_wrong_dimensions(robot, bad):
    with pytest.raises(ShapeError) as err:
        robot.fk(bad)
    assert_named(err, "q")


def test_xi_of_wrong_shape(fset, deform, xi):
    bad = np.zeros((20, 6))
    with pytest.raises(ShapeError) as err:
        fset.phi(bad)
    assert_named(err, "xi", "7")
    with pytest.raises(ShapeError):
        fset.jacobian(bad)
    with pytest.raises(ShapeError) as err:
        corrigible.optimal_correction(fset, bad, [1.0] * 4, deform, 2)
    assert_named(err, "xi_base")
    # Right number of joints, but not the waypoints the Deformation was built for.
    with pytest.raises(ShapeError) as err:
        deform.apply(np.zeros((20, 7)), np.zeros(7), 2)
    assert_named(err, "xi", str(T))
    with pytest.raises(ShapeError):
        corrigible.optimal_correction(fset, np.zeros((20, 7)), [1.0] * 4, deform, 2)
    # A single waypoint is not a trajectory.
    with pytest.raises(ShapeError):
        fset.phi(xi[:1])


def test_one_dimensional_xi(fset, deform, xi):
    flat = xi.ravel()
    for call in (
        lambda: fset.phi(flat),
        lambda: fset.jacobian(flat),
        lambda: deform.apply(flat, np.zeros(7), 2),
        lambda: corrigible.optimal_correction(fset, flat, [1.0] * 4, deform, 2),
    ):
        with pytest.raises(ShapeError) as err:
            call()
        assert_named(err, "2-D", "1-D")


def test_target_of_wrong_length(robot, q0, fset, deform, xi):
    with pytest.raises(ShapeError) as err:
        robot.ik([0.4, 0.0], seed=q0)
    assert_named(err, "position", "(3,)")
    with pytest.raises(ShapeError) as err:
        corrigible.optimal_correction(fset, xi, [1.0, 2.0], deform, 2)
    assert_named(err, "target", "(4,)")
    with pytest.raises(ShapeError):
        corrigible.optimal_correction(fset, xi, [1.0, 2.0], deform, 2, features=["vase"])
    with pytest.raises(ShapeError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q0, orientation=np.eye(2))
    assert_named(err, "orientation", "(3, 3)")


def test_u_of_wrong_length(deform, xi):
    with pytest.raises(ShapeError) as err:
        deform.apply(xi, np.zeros(6), 2)
    assert_named(err, "u", "(7,)")
    with pytest.raises(ShapeError):
        deform.apply(xi, np.zeros((7, 1)), 2)
    with pytest.raises(ShapeError) as err:
        corrigible.confidence(np.ones(7), np.ones(6))
    assert_named(err, "u_star")
    with pytest.raises(ShapeError) as err:
        corrigible.confidence([], [])
    assert_named(err, "u_h")


def test_other_vectors_of_wrong_shape(robot, fset):
    with pytest.raises(ShapeError):
        F.Upright("u", (0.0, 1.0))
    with pytest.raises(ShapeError) as err:
        fset.set_object("vase", [0.1, 0.2])
    assert_named(err, "position")
    with pytest.raises(ShapeError):
        corrigible.FeatureSet(robot, [F.Proximity("v", "vase", 0.1)], {"vase": [0.0, 1.0]})
    with pytest.raises(ShapeError):
        corrigible.update_weights([1.0, 1.0], [0.0], [0.0, 0.0])
    # A learned feature must take the raw state of this robot and these objects.
    with pytest.raises(ShapeError):
        corrigible.FeatureSet(robot, [F.Learned("l", [(np.zeros((1, 5)), np.zeros(1))])])


# ---------------------------------------------------------------- non-finite values


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_q_and_target(robot, q0, bad):
    q = q0.copy()
    q[3] = bad
    for method in (robot.fk, robot.ee_pose, robot.jacobian, robot.link_positions):
        with pytest.raises(NonFiniteError) as err:
            method(q)
        assert_named(err, "q")
    with pytest.raises(NonFiniteError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q)
    assert_named(err, "seed")
    with pytest.raises(NonFiniteError) as err:
        robot.ik([0.4, bad, 0.4], seed=q0)
    assert_named(err, "position")
    rot = np.eye(3)
    rot[0, 0] = bad
    with pytest.raises(NonFiniteError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q0, orientation=rot)
    assert_named(err, "orientation")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_xi_u_and_target(fset, deform, xi, bad):
    xi_bad = xi.copy()
    xi_bad[4, 2] = bad
    with pytest.raises(NonFiniteError) as err:
        fset.phi(xi_bad)
    assert_named(err, "xi")
    with pytest.raises(NonFiniteError):
        fset.jacobian(xi_bad)
    with pytest.raises(NonFiniteError):
        deform.apply(xi_bad, np.zeros(7), 2)
    with pytest.raises(NonFiniteError) as err:
        corrigible.optimal_correction(fset, xi_bad, [1.0] * 4, deform, 2)
    assert_named(err, "xi_base")
    u = np.ones(7)
    u[0] = bad
    with pytest.raises(NonFiniteError) as err:
        deform.apply(xi, u, 2)
    assert_named(err, "u")
    with pytest.raises(NonFiniteError) as err:
        corrigible.optimal_correction(fset, xi, [1.0, bad, 1.0, 1.0], deform, 2)
    assert_named(err, "target")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_non_finite_u_h(bad):
    u_h = np.ones(7)
    u_h[2] = bad
    with pytest.raises(NonFiniteError) as err:
        corrigible.confidence(u_h, np.zeros(7))
    assert_named(err, "u_h")
    with pytest.raises(NonFiniteError) as err:
        corrigible.confidence_detail(np.ones(7), u_h)
    assert_named(err, "u_star")


def test_non_finite_objects_and_mu(robot, fset):
    with pytest.raises(NonFiniteError):
        corrigible.FeatureSet(robot, [F.Proximity("v", "vase", 0.1)], {"vase": [0.0, np.nan, 0.0]})
    with pytest.raises(NonFiniteError):
        fset.set_object("vase", [np.inf, 0.0, 0.0])
    with pytest.raises(NonFiniteError):
        corrigible.Deformation(T, float("nan"))
    with pytest.raises(NonFiniteError):
        F.Learned("l", [(np.full((1, 19), np.nan), np.zeros(1))])


# ---------------------------------------------------------------- unknown names


def test_unknown_ee_link():
    with pytest.raises(UnknownNameError) as err:
        corrigible.Robot.from_urdf(PANDA[0], "nope_link")
    assert_named(err, "nope_link", "panda_link0")  # the name, and what there is
    with pytest.raises(LookupError):
        corrigible.Robot.from_urdf(PANDA[0], "nope_link")
    with pytest.raises(UnknownNameError) as err:
        corrigible.Robot.from_urdf_string(MINIMAL_URDF, "hand")
    assert_named(err, "hand", "base")


def test_unknown_object_in_proximity(robot, fset):
    with pytest.raises(UnknownNameError) as err:
        corrigible.FeatureSet(robot, [F.Proximity("cup", "mug", 0.1)], OBJECTS)
    assert_named(err, "mug", "cup")
    with pytest.raises(UnknownNameError):
        corrigible.FeatureSet(robot, [F.Proximity("cup", "mug", 0.1)])
    with pytest.raises(UnknownNameError) as err:
        fset.set_object("mug", [0.0, 0.0, 0.0])
    assert_named(err, "mug")


def test_unknown_feature_name(fset, deform, xi):
    with pytest.raises(UnknownNameError) as err:
        corrigible.optimal_correction(fset, xi, [1.0], deform, 2, features=["nope"])
    assert_named(err, "nope", "vase")
    with pytest.raises(LookupError):
        corrigible.optimal_correction(fset, xi, [1.0, 1.0], deform, 2, features=["vase", "nope"])


# ---------------------------------------------------------------- URDF problems


def test_missing_urdf_file(tmp_path):
    missing = tmp_path / "no_such_arm.urdf"
    with pytest.raises(UrdfError) as err:
        corrigible.Robot.from_urdf(missing, "tip")
    assert_named(err, str(missing))
    with pytest.raises(UrdfError) as err:
        corrigible.Robot.from_urdf("not_a_robot/none.urdf", "tip")
    assert_named(err, "not_a_robot/none.urdf")


def test_unparsable_urdf_file(tmp_path):
    path = tmp_path / "broken.urdf"
    path.write_text("<robot name='r'><link name='a'>")
    with pytest.raises(UrdfError) as err:
        corrigible.Robot.from_urdf(path, "a")
    assert_named(err, str(path))


@pytest.mark.parametrize(
    "xml",
    [
        "",
        "not xml at all",
        "<robot name='r'><link name='a'>",
        "<robot name='r'><link name='a'/><link name='b'/><joint name='j' type='revolute'>"
        "<parent link='a'/><child link='b'/>"
        "<limit lower='1' upper='-1' effort='1' velocity='1'/></joint></robot>",
    ],
)
def test_malformed_urdf_string(xml):
    with pytest.raises(UrdfError):
        corrigible.Robot.from_urdf_string(xml, "b")


def test_minimal_urdf_string_works():
    r = corrigible.Robot.from_urdf_string(MINIMAL_URDF, "tip")
    assert r.dof == 1
    np.testing.assert_allclose(r.fk([0.3]), [0.0, 0.0, 0.1], atol=1e-15)


# ---------------------------------------------------------------- parameters out of range


@pytest.mark.parametrize("sigma", [-0.1, 0.0, float("nan"), float("inf")])
def test_bad_sigma(robot, sigma):
    with pytest.raises(ParameterError) as err:
        corrigible.FeatureSet(robot, [F.Proximity("v", "vase", sigma)], OBJECTS)
    assert_named(err, "sigma")


def test_other_bad_feature_parameters(robot):
    with pytest.raises(ParameterError):
        corrigible.FeatureSet(robot, [F.Height("h", 0.0, 0.0)])
    with pytest.raises(ParameterError):
        corrigible.FeatureSet(robot, [F.Efficiency("e", -1.0)])
    with pytest.raises(ParameterError):
        corrigible.FeatureSet(robot, [F.Upright("u", (0.0, 0.0, 0.0))])
    with pytest.raises(ParameterError) as err:
        corrigible.FeatureSet(robot, [F.Height("h"), F.Height("h")])
    assert_named(err, "'h'")
    with pytest.raises(ParameterError):
        F.Learned("l", [(np.zeros((1, 19)), np.zeros(1))], output_range=(1.0, 1.0))


@pytest.mark.parametrize("mu", [0.0, -0.1, -np.inf])
def test_bad_mu(mu):
    err_cls = NonFiniteError if not np.isfinite(mu) else ParameterError
    with pytest.raises(err_cls) as err:
        corrigible.Deformation(T, mu)
    assert_named(err, "mu")
    with pytest.raises(err_cls):
        corrigible.Deformation(T, mu, window=WINDOW)


@pytest.mark.parametrize("window", [0, T - 1, T, 10 * T])
def test_bad_window(window):
    with pytest.raises(ParameterError) as err:
        corrigible.Deformation(T, 0.1, window=window)
    assert_named(err, "window")


def test_largest_window_is_accepted():
    d = corrigible.Deformation(T, 0.1, window=T - 2)
    assert d.window == T - 2 and d.last_index == 0


@pytest.mark.parametrize("n", [0, 1])
def test_too_few_waypoints(n):
    with pytest.raises(ParameterError) as err:
        corrigible.Deformation(n, 0.1)
    assert_named(err, "n_waypoints")


def test_index_past_last_index(fset, deform, xi):
    last = deform.last_index
    assert last == T - 2 - WINDOW
    deform.apply(xi, np.ones(7), last)  # the last index itself is fine
    for index in (last + 1, T, 10**6):
        with pytest.raises(ParameterError) as err:
            deform.apply(xi, np.ones(7), index)
        assert_named(err, "index", str(last))
        with pytest.raises(ParameterError):
            deform.shape(index)
        with pytest.raises(ParameterError):
            corrigible.optimal_correction(fset, xi, [1.0] * 4, deform, index)
    whole = corrigible.Deformation(T, 0.1)
    assert whole.last_index == T - 1
    with pytest.raises(ParameterError):
        whole.apply(xi, np.ones(7), T)


def test_negative_index(deform, xi):
    # Rejected by PyO3's usize conversion (OverflowError, "can't convert negative
    # int to unsigned"), which does not name the argument; a ParameterError would
    # be clearer, either is a clean exception.
    with pytest.raises((OverflowError, ParameterError)):
        deform.apply(xi, np.ones(7), -1)


@pytest.mark.parametrize("lam", [0.0, -1.0, float("nan"), float("inf")])
def test_bad_lambda(lam):
    with pytest.raises(ParameterError) as err:
        corrigible.confidence(np.ones(7), np.zeros(7), lam=lam)
    assert_named(err, "lambda")


def test_zero_u_h():
    with pytest.raises(ParameterError) as err:
        corrigible.confidence(np.zeros(7), np.zeros(7))
    assert_named(err, "u_h", "zero")
    with pytest.raises(ParameterError):
        corrigible.confidence_detail(np.zeros(3), np.ones(3))


def test_bad_k_and_beta_max():
    for kw in ({"k": 0.0}, {"k": -2.0}, {"beta_max": 0.0}, {"beta_max": float("nan")}):
        with pytest.raises(ParameterError):
            corrigible.confidence(np.ones(3), np.zeros(3), **kw)


def test_bad_solver_options(robot, q0, fset, deform, xi):
    with pytest.raises(ParameterError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q0, tolerance=-1.0)
    assert_named(err, "tolerance")
    with pytest.raises(ParameterError) as err:
        robot.ik([0.4, 0.0, 0.4], seed=q0, orientation=2.0 * np.eye(3))
    assert_named(err, "rotation")
    with pytest.raises(ParameterError):
        robot.ik([0.4, 0.0, 0.4], seed=q0, orientation=np.diag([1.0, 1.0, -1.0]))
    with pytest.raises(ParameterError):
        corrigible.optimal_correction(fset, xi, [1.0] * 4, deform, 2, tolerance=0.0)
    with pytest.raises(ParameterError):
        corrigible.optimal_correction(fset, xi, [1.0] * 4, deform, 2, u_norm_max=-1.0)
    with pytest.raises(ParameterError):
        corrigible.optimal_correction(fset, xi, [], deform, 2, features=[])
    with pytest.raises(ParameterError):
        corrigible.RelevanceModel(prior_relevant=1.5)
    with pytest.raises(ParameterError):
        corrigible.RelevanceModel(relevant=(-1.0, 0.0, 1.0))


# ---------------------------------------------------------------- non-numeric input


def test_strings_are_a_type_error(robot, q0, fset, deform, xi):
    with pytest.raises(TypeError) as err:
        robot.fk(["a"] * 7)
    assert_named(err, "q", "not an array of numbers")
    with pytest.raises(TypeError) as err:
        fset.phi([["x"] * 7] * T)
    assert_named(err, "xi")
    with pytest.raises(TypeError) as err:
        deform.apply(xi, ["up"] * 7, 2)
    assert_named(err, "u")
    with pytest.raises(TypeError) as err:
        corrigible.confidence(["big"], ["small"])
    assert_named(err, "u_h")
    with pytest.raises(TypeError):
        robot.ik(["x", "y", "z"], seed=q0)
    with pytest.raises(TypeError):
        robot.fk({"a": 1})


def test_ragged_lists_are_a_type_error(robot, fset):
    with pytest.raises(TypeError):
        robot.fk([[0.0, 0.0], [0.0]])
    with pytest.raises(TypeError):
        fset.phi([[0.0] * 7, [0.0] * 6])


def test_numeric_strings_and_other_dtypes_are_accepted(robot, q0):
    # numpy converts "0.5" to 0.5, and ints/float32 to float64.
    np.testing.assert_array_equal(robot.fk([str(v) for v in q0]), robot.fk(q0))
    np.testing.assert_array_equal(robot.fk(np.zeros(7, dtype=int)), robot.fk(np.zeros(7)))
    np.testing.assert_allclose(robot.fk(q0.astype(np.float32)), robot.fk(q0), atol=1e-6)
    # A Python list is as good as an array.
    np.testing.assert_array_equal(robot.fk(list(q0)), robot.fk(q0))


def test_none_is_a_shape_error(robot):
    with pytest.raises(ShapeError):
        robot.fk(None)


# ---------------------------------------------------------------- non-converged u*


def test_check_on_a_non_converged_correction(robot):
    """A Proximity target far above what 5 waypoints can give (each is at most 1)."""
    fs = corrigible.FeatureSet(robot, [F.Proximity("vase", "vase", 0.15)], OBJECTS)
    q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
    xi5 = np.linspace(q0, q0 + 0.3, 5)
    d = corrigible.Deformation(5, 0.1)
    c = corrigible.optimal_correction(fs, xi5, [50.0], d, 2)
    assert not c.converged
    assert c.status in ("infeasible", "max_iterations", "degenerate")
    assert np.all(np.isfinite(c.u)) and np.isfinite(c.residual)
    with pytest.raises(ConvergenceError) as err:
        c.check()
    assert_named(err, c.status)
    # The positive control: a reachable target converges and check() returns it.
    reachable = fs.phi(d.apply(xi5, 0.2 * np.ones(7), 2))
    ok = corrigible.optimal_correction(fs, xi5, reachable, d, 2)
    assert ok.converged and ok.check() is not None
    assert ok.residual <= 1e-10


# ---------------------------------------------------------------- fuzzing with hypothesis

FUZZ = settings(max_examples=100, deadline=None, database=None)
SPECIAL = [np.nan, np.inf, -np.inf, 1e300, -1e300, 0.0, -0.0, 5e-324]


@st.composite
def float_arrays(draw, *good_shapes, max_abs: float = np.inf):
    """float64 arrays, mostly of an expected shape, else of a random one (empty
    and 0-d included); the values all in the joint range, all finite up to
    `max_abs` (1e300 and 5e-324 included), or anything (NaN and inf too)."""
    if draw(st.sampled_from([True] + [False] * 4)):
        shape = draw(hnp.array_shapes(min_dims=0, max_dims=3, min_side=0, max_side=12))
    else:
        shape = draw(st.sampled_from(good_shapes))
    huge = min(max_abs, 1e300)
    finite = [v for v in SPECIAL if np.isfinite(v) and abs(v) <= huge]
    elements = draw(
        st.sampled_from(
            [
                st.floats(-3.0, 3.0),
                st.floats(-3.0, 3.0),
                st.floats(-3.0, 3.0),
                st.floats(-max_abs, max_abs) | st.sampled_from(finite + [huge, -huge]),
                st.floats(-max_abs, max_abs) | st.sampled_from(SPECIAL),
            ]
        )
    )
    return draw(hnp.arrays(np.float64, shape, elements=elements))


@st.composite
def fuzz_input(draw, *good_shapes, max_abs: float = np.inf):
    """(value, numeric): mostly a float array, now and then a list of strings."""
    if draw(st.sampled_from([True] + [False] * 9)):
        return draw(st.lists(st.text(max_size=3), min_size=1, max_size=8)), False
    return draw(float_arrays(*good_shapes, max_abs=max_abs)), True


def attempt(fn, *args, numeric: bool = True, **kwargs):
    """fn(*args) or None if it raised a corrigible.Error (or a TypeError for
    non-numeric input); any other exception, a panic included, fails the test."""
    try:
        out = fn(*args, **kwargs)
    except corrigible.Error as e:
        hypothesis.event(type(e).__name__)
        return None
    except TypeError as e:
        if numeric:
            pytest.fail(f"TypeError for numeric input: {e}")
        hypothesis.event("TypeError")
        return None
    except KeyboardInterrupt:
        raise
    except BaseException as e:  # noqa: BLE001 - PanicException derives from BaseException
        pytest.fail(f"{type(e).__module__}.{type(e).__name__} from {fn}: {e}")
    hypothesis.event("returned")
    return out


def assert_finite(out, shape) -> None:
    out = np.asarray(out)
    assert out.shape == shape
    assert np.all(np.isfinite(out)), out


@FUZZ
@given(q=fuzz_input((7,)))
def test_fuzz_fk_and_jacobian(robot, q):
    value, numeric = q
    out = attempt(robot.fk, value, numeric=numeric)
    if out is not None:
        assert_finite(out, (3,))
    out = attempt(robot.jacobian, value, numeric=numeric)
    if out is not None:
        assert_finite(out, (6, 7))


@st.composite
def rotations(draw):
    quat = np.array(draw(st.lists(st.floats(-1, 1), min_size=4, max_size=4)))
    if np.linalg.norm(quat) < 1e-3:
        quat = np.array([1.0, 0.0, 0.0, 0.0])
    w, x, y, z = quat / np.linalg.norm(quat)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


WORKSPACE = st.tuples(st.floats(-0.6, 0.6), st.floats(-0.6, 0.6), st.floats(0.05, 0.9))


@FUZZ
@given(
    position=fuzz_input((3,)) | WORKSPACE.map(lambda p: (np.array(p), True)),
    seed=fuzz_input((7,)),
    orientation=st.sampled_from([0, 0, 1, 1, 2]).flatmap(
        lambda k: [st.none(), rotations(), float_arrays((3, 3))][k]
    ),
)
def test_fuzz_ik(robot, position, seed, orientation):
    (pos, pos_numeric), (q, q_numeric) = position, seed
    out = attempt(robot.ik, pos, q, orientation=orientation, numeric=pos_numeric and q_numeric)
    if out is not None:
        assert_finite(out, (7,))
        limits = robot.joint_limits()
        assert np.all(out >= limits[:, 0]) and np.all(out <= limits[:, 1])
        assert np.linalg.norm(robot.fk(out) - np.asarray(pos, float)) < 1e-4


@FUZZ
@given(xi=fuzz_input((T, 7), (3, 7), (2, 7)))
def test_fuzz_phi_and_feature_jacobian(fset, xi):
    value, numeric = xi
    out = attempt(fset.phi, value, numeric=numeric)
    if out is not None:
        assert_finite(out, (len(fset),))
    # Beyond 1e300 consecutive waypoints can differ by more than the float maximum,
    # which makes the Efficiency gradient NaN (test_efficiency_jacobian_overflow).
    if numeric and np.all(np.abs(np.nan_to_num(value, nan=0.0, posinf=0.0, neginf=0.0)) <= 1e300):
        out = attempt(fset.jacobian, value, numeric=numeric)
        if out is not None:
            assert_finite(out, (len(fset), np.size(value)))


# Values up to 1e300 keep xi + mu A^-1 u clear of float overflow (see
# test_apply_overflow_is_not_reported below for what happens beyond).
@FUZZ
@given(
    xi=fuzz_input((T, 7), (T, 3), max_abs=1e300),
    u=fuzz_input((7,), (3,), max_abs=1e300),
    index=st.integers(0, T + 2),
    whole=st.booleans(),
)
def test_fuzz_deformation_apply(deform, xi, u, index, whole):
    d = corrigible.Deformation(T, 0.1) if whole else deform
    (xv, x_numeric), (uv, u_numeric) = xi, u
    out = attempt(d.apply, xv, uv, index, numeric=x_numeric and u_numeric)
    if out is not None:
        assert_finite(out, np.shape(xv))


@FUZZ
@given(
    xi=fuzz_input((T, 7)),
    index=st.integers(0, T),
    subset=st.none() | st.just(["vase"]),
    data=st.data(),
)
def test_fuzz_optimal_correction(fset, deform, xi, index, subset, data):
    n_target = len(fset) if subset is None else len(subset)
    target = data.draw(fuzz_input((n_target,), (3,)), label="target")
    (xv, x_numeric), (tv, t_numeric) = xi, target
    c = attempt(
        corrigible.optimal_correction,
        fset,
        xv,
        tv,
        deform,
        index,
        features=subset,
        max_iterations=20,
        numeric=x_numeric and t_numeric,
    )
    if c is not None:
        assert_finite(c.u, (7,))
        assert np.isfinite(c.residual) and np.isfinite(c.norm)
        assert c.status in ("converged", "infeasible", "max_iterations", "degenerate")
        if c.converged:
            assert c.residual <= 1e-10
            assert c.check() is not None
        else:
            with pytest.raises(ConvergenceError):
                c.check()


@FUZZ
@given(u_h=fuzz_input((7,), (1,)), lam=st.floats(1e-3, 10.0) | st.floats(), data=st.data())
def test_fuzz_confidence(u_h, lam, data):
    hv, h_numeric = u_h
    u_star = data.draw(fuzz_input(np.shape(hv) if h_numeric else (7,), (7,)), label="u_star")
    sv, s_numeric = u_star
    numeric = h_numeric and s_numeric
    beta = attempt(corrigible.confidence, hv, sv, lam, numeric=numeric)
    if beta is not None:
        # 0 is reachable: k / (2 lam gap) underflows when lam * gap is near the float maximum.
        assert np.isfinite(beta) and 0.0 <= beta <= 1e6
    out = attempt(corrigible.confidence_detail, hv, sv, lam, numeric=numeric)
    if out is not None:
        assert out[1] in ("finite", "capped", "excess")
        assert out[0] == beta


# ---------------------------------------------------------------- extreme values
# Each of these once panicked, aborted or returned NaN/inf; now each is refused
# with a ParameterError that names the argument, or handled.


def test_huge_window_is_a_parameter_error():
    with pytest.raises(ParameterError, match="window"):
        corrigible.Deformation(T, 0.1, window=2**64 - 1)


def test_huge_whole_deformation_is_refused_before_allocating():
    code = (
        "import corrigible\n"
        "try:\n"
        "    corrigible.Deformation(10**6, 0.1)\n"
        "except corrigible.errors.ParameterError as e:\n"
        "    print('raised', e)\n"
    )
    env = {**os.environ, "RUST_BACKTRACE": "0"}
    proc = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        timeout=60,
        env=env,
        cwd=os.path.dirname(os.path.abspath(__file__)),
    )
    assert proc.returncode == 0, proc.stderr[-500:]
    assert "raised" in proc.stdout and "n_waypoints" in proc.stdout


def test_absurd_feature_scales_and_positions_are_refused(robot):
    with pytest.raises(ParameterError, match="sigma"):
        corrigible.FeatureSet(robot, [F.Proximity("vase", "vase", 1e300)], {"vase": [0.5, 0, 0]})
    with pytest.raises(ParameterError, match="sigma"):
        corrigible.FeatureSet(robot, [F.Proximity("vase", "vase", 1e-300)], OBJECTS)
    with pytest.raises(ParameterError, match="objects"):
        corrigible.FeatureSet(robot, [F.Proximity("vase", "vase", 0.1)], {"vase": [1e300, 0, 0]})


def test_absurd_joint_values_and_pushes_are_refused(robot, deform, xi):
    with pytest.raises(ParameterError, match="xi"):
        deform.apply(np.full_like(xi, 1.7e308), np.zeros(7), 2)
    with pytest.raises(ParameterError, match="u"):
        deform.apply(xi, np.full(7, 1.7e308), 2)
    fs = corrigible.FeatureSet(robot, [F.Efficiency("e")])
    xi2 = np.zeros((2, 7))
    xi2[0, 0], xi2[1, 0] = 1e308, -1e308
    with pytest.raises(ParameterError, match="xi"):
        fs.jacobian(xi2)
