"""PyBullet simulation: an arm that follows plans and feels pushes through its joint torques.

A :class:`Scene` holds a PyBullet world with the arm (fixed base at the origin),
a table and named objects, plus ``scene.robot``, corrigible's kinematic model of
the same URDF. The arm is driven under position control; a push is an external
force on a link, and the arm senses it the way a torque-controlled arm does::

    tau_ext = ID(q, qd, qdd) - tau_motor        (then a per-joint dead band)

because ``tau_motor + tau_ext = M(q) qdd + C(q, qd) + G(q)``. ``ID`` is
``p.calculateInverseDynamics`` over every movable joint (the Panda's fingers
included; the chain's entries are kept), ``tau_motor`` is the torque the motor
applied during the last step (``getJointState()[3]``) and ``qdd`` is the finite
difference of the joint velocities over that step; ``ID`` is evaluated at the
state the step started from, which is where PyBullet's semi-implicit integrator
evaluated the dynamics. The sign convention is that
of corrigible: ``u_H`` is the joint torque the *human* applies, so a force ``F``
(N, world frame) at the end effector is sensed as ``J_v(q)^T F``, see
:func:`jacobian_transpose_force`.

The simulated arm has no joint damping or friction and no link damping (they are
set to zero on load), so the model behind ``ID`` is exactly the simulated one:
the estimate matches ``J^T F`` to ~1e-4 relative while holding still and ~1e-8
while moving (tests/test_sim.py). A real arm's estimate is only as good as its
dynamic model; use ``torque_noise`` to make the simulated sensor less ideal.

Units are SI (m, rad, N, Nm, s). pybullet is imported lazily, so
``import corrigible.sim`` works without it; constructing a Scene needs it
(``pip install corrigible[sim]``).

GUI mode (needs a display)::

    from corrigible.sim import Scene
    import numpy as np
    with Scene(gui=True) as scene:
        q0 = np.array([0.0, -0.3, 0.0, -2.2, 0.0, 2.0, 0.8])
        q1 = np.array([0.6, 0.1, 0.0, -1.9, 0.0, 2.0, 0.8])
        xi = np.linspace(q0, q1, 20)
        scene.gui_loop(xi, lambda index, u_h: print(index, u_h.round(2)))

then drag the arm with the left mouse button (in PyBullet's viewer, Ctrl + drag
turns the camera, the wheel zooms). PyBullet's own picking is off: a press on
the arm (``rayTest`` along the mouse ray) grabs that point, and while the button
is held a spring pulls it towards the mouse, its force capped at
:data:`MAX_DRAG_FORCE` and applied before each step (:func:`drag_force`,
:meth:`Scene.grab`), so the torque estimate reads J^T F of a known force.
``python -m corrigible.sim`` opens the bundled vase scenario (``corrigible run
NAME --gui --interactive`` any scenario) and learns from each push
(corrigible.interactive.Session: detection, diagnosis, update, replan; keys move
an object, reset, quit).
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Callable

import numpy as np

from ._core import Robot
from ._paths import pybullet_data_path, resolve_urdf
from .errors import ParameterError, ShapeError, UnknownNameError, UrdfError

if TYPE_CHECKING:
    from typing_extensions import Self

__all__ = [
    "Execution",
    "Push",
    "Scene",
    "SceneObject",
    "StepInfo",
    "estimate_force",
    "jacobian_transpose_force",
]

SHAPES = ("box", "cylinder", "sphere")
#: Table: its top at z = table_height, in front of the arm (x from 0.2 m to 1.1 m)
#: so that it clears the base whatever its height.
TABLE_X = (0.2, 1.1)
TABLE_HALF_Y = 0.8
TABLE_THICKNESS = 0.05
TABLE_COLOR = (0.55, 0.42, 0.3, 1.0)
#: Position-control gains (PyBullet's multibody motor: the velocity it aims at
#: after a step is target_velocity + position_gain * (target - q) / time_step).
POSITION_GAIN = 0.1
VELOCITY_GAIN = 1.0
#: Motor force limit (N or Nm) for joints whose URDF gives no effort limit.
DEFAULT_MAX_FORCE = 200.0
#: A chain joint this close to a limit (rad or m) during a push may be held by
#: the limit's reaction, which the torque estimate cannot tell from the human's:
#: such a push is flagged as not usable (Execution.sensing).
LIMIT_BAND = 0.01
#: The GUI's mouse drag (Scene.grab, drag_to, release; gui_loop reads the mouse):
#: a spring F = DRAG_STIFFNESS * (target - point) from the grabbed point on the
#: arm to where the mouse ray is at the grab's depth, its norm capped at
#: MAX_DRAG_FORCE and applied with applyExternalForce before each step, so the
#: torque estimate feels a force of known size (J^T F at that point). 30 N is
#: what a person uses to guide a cobot by hand and the size of the scripted
#: pushes the sensing is tested at (25-30 N): J^T F is then well above the 2 Nm
#: dead band at the hand, and well inside the motors' effort limits (12 Nm on
#: the Panda's wrist), so the arm stays on its plan instead of being held by a
#: saturated motor or a joint limit whose reaction the estimate cannot remove.
#: PyBullet's own picking constraint pulled with ~115 Nm of joint torque.
MAX_DRAG_FORCE = 30.0
#: N/m: the cap is reached 10 cm from the grabbed point, a short mouse move.
DRAG_STIFFNESS = 300.0
#: getMouseEvents(): (event type, x, y, button index, button state); the types.
MOUSE_MOVE_EVENT = 1
MOUSE_BUTTON_EVENT = 2
LEFT_BUTTON = 0


#: Colours of a scenario's objects, in their order (RGBA), so each can be told apart.
OBJECT_COLORS = (
    (0.85, 0.33, 0.10, 1.0),
    (0.00, 0.45, 0.74, 1.0),
    (0.47, 0.67, 0.19, 1.0),
    (0.49, 0.18, 0.56, 1.0),
    (0.93, 0.69, 0.13, 1.0),
    (0.30, 0.75, 0.93, 1.0),
)


@contextlib.contextmanager
def _stdout_to_stderr():
    """File descriptor 1 pointed at 2 for the duration: PyBullet's C code prints
    banners and GL information with printf, which would end up in a program's
    stdout (and break `--json`). C's buffer is flushed before fd 1 comes back."""
    try:
        sys.stdout.flush()
        saved = os.dup(1)
    except (OSError, ValueError):  # no real fd 1 (e.g. captured): nothing to protect
        yield
        return
    try:
        os.dup2(2, 1)
        yield
    finally:
        try:
            ctypes.CDLL(None).fflush(None)
        except (OSError, AttributeError):  # pragma: no cover - no C library handle
            pass
        os.dup2(saved, 1)
        os.close(saved)


def _pybullet():
    try:
        with _stdout_to_stderr():
            import pybullet
    except ImportError as e:  # pragma: no cover - depends on the environment
        raise ImportError("corrigible.sim needs pybullet: pip install 'corrigible[sim]'") from e
    return pybullet


def drag_force(point, target, stiffness: float = DRAG_STIFFNESS, cap: float = MAX_DRAG_FORCE):
    """The mouse drag's force (3,) N: ``stiffness * (target - point)``, scaled down
    to norm ``cap`` when larger."""
    if not (np.isfinite(stiffness) and stiffness >= 0 and np.isfinite(cap) and cap >= 0):
        raise ParameterError(f"drag: need stiffness >= 0 and cap >= 0, got {stiffness}, {cap}")
    f = float(stiffness) * (_vector(target, 3, "drag target") - _vector(point, 3, "drag point"))
    n = float(np.linalg.norm(f))
    return f * (cap / n) if n > cap else f


def mouse_ray(camera, x: float, y: float) -> tuple[np.ndarray, np.ndarray]:
    """(from, to): the world ray through pixel (x, y), from the camera's eye
    10 km out, given ``camera`` = ``getDebugVisualizerCamera()`` (width, height,
    view, projection, up, forward, horizontal, vertical, yaw, pitch, distance,
    target). PyBullet's horizontal and vertical span the far plane (10 km) over
    the window, as in its examples' getRayFromTo."""
    width, height = float(camera[0]), float(camera[1])
    if width <= 0 or height <= 0:
        raise ParameterError("mouse_ray: the camera has no window (width or height 0)")
    forward, horizontal, vertical = (np.asarray(camera[k], float) for k in (5, 6, 7))
    distance, target = float(camera[10]), np.asarray(camera[11], float)
    eye = target - distance * forward
    unit = forward / np.linalg.norm(forward)
    centre = eye + 10000.0 * unit
    to = centre - 0.5 * horizontal + 0.5 * vertical
    to = to + float(x) / width * horizontal - float(y) / height * vertical
    return eye, to


def mouse_actions(events, dragging: bool = False) -> list[tuple]:
    """What getMouseEvents()' tuples ask of the drag: ("grab", x, y) on a left
    press, ("drag", x, y) for the last move while the button is held (or
    ``dragging``), ("release",) when it is let go; other buttons are left to
    the viewer (the camera)."""
    from_pb = {"down": 1, "triggered": 2, "released": 4}  # KEY_IS_DOWN, _WAS_TRIGGERED, _RELEASED
    out: list[tuple] = []
    move = None
    for e in events:
        kind, x, y, button, state = e[:5]
        if kind == MOUSE_MOVE_EVENT:
            if dragging:
                move = ("drag", float(x), float(y))
        elif kind == MOUSE_BUTTON_EVENT and button == LEFT_BUTTON:
            if move is not None:
                out.append(move)
                move = None
            if state & from_pb["triggered"]:
                out.append(("grab", float(x), float(y)))
                dragging = True
            if state & from_pb["released"]:
                out.append(("release",))
                dragging = False
    if move is not None:
        out.append(move)
    return out


def jacobian_transpose_force(robot: Robot, q, force) -> np.ndarray:
    """The joint torque ``J_v(q)^T F`` (dof,) that a force ``F`` (3,) at the end effector,
    in the world frame, produces: what a torque-sensing arm reads as the human's u_H."""
    return robot.jacobian(np.asarray(q, float))[:3].T @ np.asarray(force, float)


@dataclass
class SceneObject:
    """A static object in the scene.

    ``position`` is the world position of the shape's centre. ``size`` depends
    on ``shape``:

    * ``"box"``: half-extents ``(hx, hy, hz)``;
    * ``"cylinder"``: ``(radius, height)``, the full height along world z (a
      third entry is ignored);
    * ``"sphere"``: ``(radius,)`` (further entries are ignored).

    ``color`` is RGBA in [0, 1]. With ``collision=False`` the object is only
    drawn and the arm passes through it.
    """

    name: str
    shape: str = "box"
    position: Sequence[float] = (0.5, 0.0, 0.05)
    size: Sequence[float] = (0.05, 0.05, 0.05)
    color: Sequence[float] = (0.8, 0.3, 0.3, 1.0)
    collision: bool = True

    def __post_init__(self):
        if self.shape not in SHAPES:
            raise ParameterError(
                f"object '{self.name}': shape must be one of {SHAPES}, got '{self.shape}'"
            )
        self.position = tuple(_vector(self.position, 3, f"object '{self.name}' position"))
        size = np.asarray(self.size, float).ravel()
        need = {"box": 3, "cylinder": 2, "sphere": 1}[self.shape]
        if size.size < need or not np.all(np.isfinite(size[:need])) or np.any(size[:need] <= 0):
            raise ParameterError(
                f"object '{self.name}': a {self.shape} needs {need} positive "
                f"size entries, got {size.tolist()}"
            )
        self.size = tuple(size.tolist())
        color = np.asarray(self.color, float).ravel()
        if color.size == 3:
            color = np.append(color, 1.0)
        if color.size != 4:
            raise ShapeError(f"object '{self.name}': color must be RGB or RGBA")
        self.color = tuple(color.tolist())


@dataclass
class Push:
    """A scripted push: ``force`` (N, world frame, (3,)) on ``link`` (default: the end
    effector) at its frame origin, from the moment waypoint ``index`` is due, for
    ``duration`` seconds."""

    index: int
    force: Sequence[float]
    duration: float = 0.5
    link: str | None = None


@dataclass
class Drag:
    """The mouse's hold on the arm (Scene.grab): PyBullet ``link`` index, the grabbed
    point in that link's URDF frame (``local``, so it moves with the link), its
    distance from the camera at the grab (``depth``: the target stays at that
    depth along the mouse ray), the spring's world ``target``, and the capped
    force (N) and world point it was applied at in the last step."""

    link: int
    local: np.ndarray
    depth: float
    target: np.ndarray
    force: np.ndarray = field(default_factory=lambda: np.zeros(3))
    point: np.ndarray | None = None


@dataclass
class StepInfo:
    """What ``on_step`` sees after every simulation step of :meth:`Scene.execute`."""

    step: int
    time: float  # seconds since the plan started, at the end of this step
    q: np.ndarray  # (dof,) measured configuration
    qd: np.ndarray  # (dof,) measured velocities
    ee: np.ndarray  # (3,) end-effector position
    tau_ext: np.ndarray  # (dof,) torque estimate after the dead band
    tau_raw: np.ndarray  # (dof,) torque estimate before the dead band, contacts removed
    pushing: bool  # a scripted push was applied during this step
    segment: int  # the waypoint most recently passed (index into the plan)
    #: [(obstacle, link, normal force N)] of the arm's contacts in this step.
    contacts: list = field(default_factory=list)
    #: Chain joints within LIMIT_BAND of a limit after this step.
    joints_at_limit: list = field(default_factory=list)
    #: (dof,) the configuration the torque estimate was made at (the step's
    #: start; None: take ``q``).
    sensed_q: np.ndarray | None = None


def estimate_force(robot: Robot, qs, torques) -> np.ndarray:
    """The end-effector force F (3,) that best explains sensed joint torques
    ``torques[t] ~ J_v(qs[t])^T F`` (least squares over the steps): the
    external force a torque-sensing arm reads, free of where it was when."""
    qs, torques = np.asarray(qs, float), np.asarray(torques, float)
    if qs.ndim != 2 or torques.shape != qs.shape or len(qs) == 0:
        raise ShapeError(
            f"qs and torques must have one shape (N, dof), got {qs.shape} and {torques.shape}"
        )
    if not (np.all(np.isfinite(qs)) and np.all(np.isfinite(torques))):
        raise ParameterError("qs and torques must be finite")
    a = np.concatenate([robot.jacobian(q)[:3].T for q in qs])  # (N dof, 3)
    return np.linalg.lstsq(a, torques.reshape(-1), rcond=None)[0]


@dataclass
class Execution:
    """The log of :meth:`Scene.execute`: one row per simulation step.

    ``u_h`` is the **mean** of the raw (no dead band) torque estimate, less the
    torque of the arm's contacts with the table and the objects, over the steps
    the push was applied (``sensing`` says what was removed, and whether a joint
    was at a limit, in which case the push is not ``usable``), ``u_h_peak`` the
    single step's estimate of largest norm; ``u_h_model`` is the mean of
    ``J_v(q)^T F`` over the same steps, at the measured q each step started
    from (what a perfect sensor reads). All three are None without a push.

    The arm keeps moving along the plan while the human pushes (a 0.25 s push
    spans 2.5 segments at 0.1 s each), so ``u_h`` averages ``J_v(q)^T F`` over
    configurations that differ from the correction waypoint's: on generated
    scenes it was 9 to 51 degrees off ``J_v(xi[index])^T F``. For a push at the
    end effector, ``force`` is the least-squares force behind the sensed
    torques at the sensed configurations, and ``u_h_at_waypoint`` is
    ``J_v(xi[index])^T force``: the correction u_H at the waypoint it is
    about, which Algorithm 1 and 2 take it to be.
    ``waypoint_steps[k]`` is the step at whose end waypoint k was due, so
    ``ee_path[waypoint_steps]`` compares with ``robot.fk(xi[k])``.
    """

    times: np.ndarray  # (N,)
    joint_path: np.ndarray  # (N, dof)
    ee_path: np.ndarray  # (N, 3)
    tau_ext: np.ndarray  # (N, dof) after the dead band
    tau_raw: np.ndarray  # (N, dof)
    targets: np.ndarray  # (N, dof) commanded positions
    waypoint_steps: np.ndarray  # (T,) int
    push_mask: np.ndarray  # (N,) bool
    push: Push | None = None
    index: int | None = None
    u_h: np.ndarray | None = None
    u_h_peak: np.ndarray | None = None
    u_h_model: np.ndarray | None = None
    force: np.ndarray | None = None
    u_h_at_waypoint: np.ndarray | None = None
    stopped: bool = False  # on_step asked to stop before the end
    extra: dict = field(default_factory=dict)
    #: (N, dof): the part of tau_raw the arm's contacts with the world account for.
    tau_contact: np.ndarray | None = None
    #: With a push: how u_h was separated from the world (see `_sensing`).
    sensing: dict | None = None

    @property
    def ee_at_waypoints(self) -> np.ndarray:
        """(T, 3) end-effector positions when each waypoint was due (NaN rows for
        waypoints not reached because execution stopped early)."""
        out = np.full((len(self.waypoint_steps), 3), np.nan)
        ok = self.waypoint_steps < len(self.ee_path)
        out[ok] = self.ee_path[self.waypoint_steps[ok]]
        return out


def _vector(x, n: int, what: str) -> np.ndarray:
    a = np.asarray(x, float)
    if a.shape != (n,):
        raise ShapeError(f"{what} must have shape ({n},), got {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ParameterError(f"{what} must be finite")
    return a


def _sensing(scene, raw_mean, world, touched: dict, limited: set, qs=None) -> dict:
    """What separating the human from the world did during a push: the contacts
    whose torque was removed from u_h, the joints at a limit, and whether the
    push can be learned from. Not with a joint at a limit (its reaction is in
    the estimate and cannot be removed), and not after a contact: the removal
    uses PyBullet's reported contact forces, which came out 1-9 % off J^T F at
    1 mm of penetration and 30-80 % at 5 mm (tests/test_sensing.py), so the
    estimate is better than the raw one but not the human's push.

    ``qs``: for a push read as an end-effector force (:func:`estimate_force`),
    the configurations it was sensed at. A limit's reaction acts on its own
    joint only, so a joint whose J_v column is zero at all of them (the iiwa's
    last joint turns about the end effector's own axis) cannot bend the force
    estimate: it is reported, and the push stays usable."""
    names = scene.robot.joint_names
    felt = set(limited)
    if qs is not None and len(qs):
        cols = np.array([np.linalg.norm(scene.robot.jacobian(q)[:3], axis=0) for q in qs])
        blind = cols.max(axis=0) <= 1e-9 * max(cols.max(), 1e-300)
        felt = {j for j in limited if not blind[j]}
    reasons = []
    for (obstacle, link), f in sorted(touched.items()):
        reasons.append(
            f"{link} touched {obstacle} during the push (normal force up to {f:.1f} N): "
            "its torque was removed from u_h only approximately"
        )
    if felt:
        reasons.append(
            "joint at its limit during the push ("
            + ", ".join(names[j] for j in sorted(felt))
            + "): its reaction is in the torque estimate"
        )
    return {
        "usable": not felt and not touched,
        "reasons": reasons,
        "u_h_raw_norm": float(np.linalg.norm(raw_mean)),
        "contact_torque_norm": float(np.linalg.norm(world.mean(axis=0))),
        "contacts": [
            {"obstacle": o, "link": link, "max_normal_force": f}
            for (o, link), f in sorted(touched.items())
        ],
        "joints_at_limit": [names[j] for j in sorted(limited)],
    }


def _as_push(push) -> Push | None:
    if push is None or isinstance(push, Push):
        return push
    return Push(*push)


class _Plan:
    """Joint reference through the waypoints, each due seconds_per_segment after the last.

    ``cubic``: a C1 cubic Hermite spline with Catmull-Rom tangents and zero velocity
    at both ends (the arm starts and stops at rest); ``linear``: straight segments at
    constant velocity.
    """

    def __init__(self, xi: np.ndarray, seconds_per_segment: float, interpolation: str):
        self.xi = xi
        self.h = float(seconds_per_segment)
        self.cubic = interpolation == "cubic"
        n = len(xi)
        slope = np.zeros_like(xi)
        if self.cubic and n > 2:
            slope[1:-1] = (xi[2:] - xi[:-2]) / (2.0 * self.h)
        self.slope = slope
        self.duration = self.h * (n - 1)

    def __call__(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """(position, velocity) at time t, held at the ends."""
        n = len(self.xi)
        if n == 1 or t <= 0.0:
            return self.xi[0], np.zeros(self.xi.shape[1])
        if t >= self.duration:
            return self.xi[-1], np.zeros(self.xi.shape[1])
        k = min(int(t / self.h), n - 2)
        s = (t - k * self.h) / self.h
        a, b = self.xi[k], self.xi[k + 1]
        if not self.cubic:
            return a + s * (b - a), (b - a) / self.h
        ma, mb = self.slope[k] * self.h, self.slope[k + 1] * self.h
        s2, s3 = s * s, s * s * s
        pos = (
            (2 * s3 - 3 * s2 + 1) * a
            + (s3 - 2 * s2 + s) * ma
            + (-2 * s3 + 3 * s2) * b
            + (s3 - s2) * mb
        )
        vel = (
            (6 * s2 - 6 * s) * a
            + (3 * s2 - 4 * s + 1) * ma
            + (-6 * s2 + 6 * s) * b
            + (3 * s2 - 2 * s) * mb
        ) / self.h
        return pos, vel


class Scene:
    """A PyBullet world: the arm (fixed base at the origin), a table whose top is at
    z = table_height, named objects. DIRECT (headless) by default, GUI on request.

    ``robot`` is corrigible's kinematic model of the same URDF
    (:meth:`Robot.from_urdf`); its ``joint_names`` are mapped to PyBullet joint
    indices by name. Other movable joints (the Panda's fingers) are held at
    their reset position (0 clipped into their limits) under position control.

    ``dead_band`` (Nm, a scalar or one per joint): estimates with
    ``|tau_i| < band_i`` read 0. ``max_forces`` (one per chain joint) overrides
    the URDF effort limits the motors may use. ``torque_noise`` (Nm, standard
    deviation) adds Gaussian noise from ``np.random.default_rng(seed)`` to every
    torque estimate, to exercise the dead band; it is 0 by default and nothing
    else in the scene is random.
    """

    def __init__(
        self,
        urdf: str | os.PathLike = "franka_panda/panda.urdf",
        ee_link: str = "panda_grasptarget",
        objects: Sequence[SceneObject] = (),
        gui: bool = False,
        table_height: float | None = 0.0,
        time_step: float = 1.0 / 240.0,
        dead_band: float | Sequence[float] = 2.0,
        seed: int = 0,
        *,
        gravity: float = -9.81,
        max_forces: Sequence[float] | None = None,
        position_gain: float = POSITION_GAIN,
        velocity_gain: float = VELOCITY_GAIN,
        torque_noise: float = 0.0,
        solver_iterations: int = 200,
    ):
        path = resolve_urdf(urdf)  # UrdfError before anything is connected
        if not (np.isfinite(time_step) and time_step > 0):
            raise ParameterError(f"time_step must be positive, got {time_step}")
        self.robot = Robot.from_urdf(path, ee_link)
        self.urdf = path
        self.ee_link = ee_link
        self.dof = self.robot.dof
        self.gui = bool(gui)
        self.time_step = float(time_step)
        self.table_height = table_height
        self.dead_band = self._band(dead_band)
        self.position_gain = float(position_gain)
        self.velocity_gain = float(velocity_gain)
        self.torque_noise = float(torque_noise)
        self.solver_iterations = int(solver_iterations)
        self.rng = np.random.default_rng(seed)
        self._p = pb = _pybullet()
        self._objects: dict[str, tuple[int, SceneObject]] = {}
        self._drag: Drag | None = None
        #: Execution.sensing of the last push gui_loop handed to on_push.
        self.last_push_sensing: dict | None = None
        with _stdout_to_stderr():
            self.client = pb.connect(pb.GUI if self.gui else pb.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not connect to PyBullet" + (" (GUI)" if gui else ""))
        try:
            self._setup(path, gravity, max_forces)
            for obj in objects:
                self.add_object(obj)
        except BaseException:
            self.close()
            raise

    # ------------------------------------------------------------------ setup

    def _band(self, dead_band) -> np.ndarray:
        band = np.broadcast_to(np.asarray(dead_band, float), (self.dof,)).copy()
        if not np.all(np.isfinite(band)) or np.any(band < 0):
            raise ParameterError(f"dead_band must be finite and >= 0, got {dead_band}")
        return band

    def _call(self, fn, *args, **kw):
        return fn(*args, physicsClientId=self.client, **kw)

    def _setup(self, path: str, gravity: float, max_forces) -> None:
        pb = self._p
        data = pybullet_data_path()
        if data is not None:
            self._call(pb.setAdditionalSearchPath, str(data))
        self._call(pb.setGravity, 0.0, 0.0, float(gravity))
        self._call(pb.setTimeStep, self.time_step)
        # More solver iterations than PyBullet's 50: the nine coupled motor constraints
        # of the Panda then track to ~1e-4 m instead of ~5e-4 m (the torque estimate
        # is exact either way, the motor torque being read back, not assumed).
        self._call(pb.setPhysicsEngineParameter, numSolverIterations=self.solver_iterations)
        if self.gui:
            self._call(pb.configureDebugVisualizer, pb.COV_ENABLE_GUI, 0)
            # PyBullet's picking holds a link with a constraint of unknown, large
            # force (~115 Nm felt at the joints): gui_loop's capped drag replaces it.
            self._call(pb.configureDebugVisualizer, pb.COV_ENABLE_MOUSE_PICKING, 0)
            self._call(pb.resetDebugVisualizerCamera, 1.6, 50.0, -30.0, [0.4, 0.0, 0.3])
        try:
            self.body = self._call(pb.loadURDF, path, [0, 0, 0], [0, 0, 0, 1], useFixedBase=True)
        except pb.error as e:
            raise UrdfError(f"PyBullet could not load '{path}': {e}") from e
        joint_by_name, self.link_index, movable, limits, efforts = {}, {}, [], [], []
        for i in range(self._call(pb.getNumJoints, self.body)):
            info = self._call(pb.getJointInfo, self.body, i)
            joint_by_name[info[1].decode()] = i
            self.link_index[info[12].decode()] = i
            # No damping anywhere: the inverse-dynamics model is then the simulated one.
            self._call(
                pb.changeDynamics,
                self.body,
                i,
                linearDamping=0.0,
                angularDamping=0.0,
                jointDamping=0.0,
            )
            if info[2] != pb.JOINT_FIXED:
                movable.append(i)
                limits.append((info[8], info[9]))
                efforts.append(info[10] if info[10] > 0 else DEFAULT_MAX_FORCE)
        self._call(pb.changeDynamics, self.body, -1, linearDamping=0.0, angularDamping=0.0)
        missing = [n for n in self.robot.joint_names if n not in joint_by_name]
        if missing:
            raise UrdfError(f"joints {missing} of the chain are not in PyBullet's model")
        if self.ee_link not in self.link_index:
            raise UnknownNameError(f"link '{self.ee_link}' is not a PyBullet link of {path}")
        self.ee_index = self.link_index[self.ee_link]
        self.movable = movable
        self.joint_index = [joint_by_name[n] for n in self.robot.joint_names]
        self._chain = np.array([movable.index(j) for j in self.joint_index])
        others = [k for k in range(len(movable)) if k not in set(self._chain.tolist())]
        self._others = np.array(others, dtype=int)
        lo, hi = np.array(limits, float).T if limits else (np.zeros(0), np.zeros(0))
        # Joints without limits report lower > upper in PyBullet; clip only real limits.
        self._hold_others = np.array(
            [np.clip(0.0, lo[k], hi[k]) if lo[k] <= hi[k] else 0.0 for k in others]
        )
        forces = np.array(efforts, float)
        if max_forces is not None:
            forces[self._chain] = _vector(max_forces, self.dof, "max_forces")
        self.max_forces = forces  # per movable joint
        if self.table_height is not None:
            self._add_table(float(self.table_height))
        self.reset(np.clip(np.zeros(self.dof), *self.robot.joint_limits().T))

    def _add_table(self, z: float) -> None:
        pb = self._p
        half = [(TABLE_X[1] - TABLE_X[0]) / 2, TABLE_HALF_Y, TABLE_THICKNESS / 2]
        centre = [(TABLE_X[0] + TABLE_X[1]) / 2, 0.0, z - TABLE_THICKNESS / 2]
        col = self._call(pb.createCollisionShape, pb.GEOM_BOX, halfExtents=half)
        vis = self._call(pb.createVisualShape, pb.GEOM_BOX, halfExtents=half, rgbaColor=TABLE_COLOR)
        self.table = self._call(pb.createMultiBody, 0.0, col, vis, centre)

    def add_object(self, obj: SceneObject) -> int:
        """Add a static object; returns its PyBullet body id."""
        pb = self._p
        if not isinstance(obj, SceneObject):
            raise ParameterError(f"objects must be SceneObject, got {type(obj).__name__}")
        if obj.name in self._objects:
            raise ParameterError(f"an object named '{obj.name}' is already in the scene")
        s = obj.size
        if obj.shape == "box":
            geom, kw = pb.GEOM_BOX, {"halfExtents": list(s[:3])}
            vkw = kw
        elif obj.shape == "cylinder":
            geom, kw = pb.GEOM_CYLINDER, {"radius": s[0], "height": s[1]}
            vkw = {"radius": s[0], "length": s[1]}
        else:
            geom, kw = pb.GEOM_SPHERE, {"radius": s[0]}
            vkw = kw
        col = self._call(pb.createCollisionShape, geom, **kw) if obj.collision else -1
        vis = self._call(pb.createVisualShape, geom, rgbaColor=list(obj.color), **vkw)
        body = self._call(pb.createMultiBody, 0.0, col, vis, list(obj.position))
        self._objects[obj.name] = (body, obj)
        if self.gui:
            half = {"box": s[2], "cylinder": s[1] / 2, "sphere": s[0]}[obj.shape]
            top = np.array(obj.position) + [0.0, 0.0, half + 0.03]
            self._call(pb.addUserDebugText, obj.name, top.tolist(), list(obj.color[:3]), 1.2)
        return body

    # ------------------------------------------------------------------ drawing

    def draw_path(self, xi, color=(0.1, 0.7, 0.1), width: float = 3.0, label: str | None = None):
        """Draw the end-effector path of the plan xi (T, dof) as lines (GUI only;
        nothing in DIRECT mode). Returns the debug item ids."""
        if not self.gui:
            return []
        xi = np.asarray(xi, float)
        pts = [self.robot.fk(q) for q in xi]
        ids = [
            self._call(self._p.addUserDebugLine, a.tolist(), b.tolist(), list(color), width)
            for a, b in zip(pts[:-1], pts[1:])
        ]
        if label:
            at = (pts[len(pts) // 2] + [0.0, 0.0, 0.04]).tolist()
            ids.append(self._call(self._p.addUserDebugText, label, at, list(color), 1.0))
        return ids

    def wait_for_close(self, seconds: float | None = None) -> None:
        """GUI only: return when the window is closed, or after ``seconds``."""
        if not self.gui:
            return
        end = None if seconds is None else time.monotonic() + float(seconds)
        while self._p.isConnected(physicsClientId=self.client):
            if end is not None and time.monotonic() >= end:
                return
            time.sleep(0.05)

    # ------------------------------------------------------------------ state

    @property
    def object_names(self) -> list[str]:
        return list(self._objects)

    def object_body(self, name: str) -> int:
        """The PyBullet body id of an object."""
        try:
            return self._objects[name][0]
        except KeyError:
            raise UnknownNameError(
                f"no object named '{name}' (objects: {self.object_names})"
            ) from None

    def object_position(self, name: str) -> np.ndarray:
        pos, _ = self._call(self._p.getBasePositionAndOrientation, self.object_body(name))
        return np.array(pos)

    def object_positions(self) -> dict[str, np.ndarray]:
        """{name: position}: the ``objects`` argument of a corrigible.FeatureSet."""
        return {n: self.object_position(n) for n in self._objects}

    def move_object(self, name: str, position) -> None:
        """Teleport an object (its centre) to ``position``, keeping its orientation."""
        body = self.object_body(name)
        pos = _vector(position, 3, "position")
        _, orn = self._call(self._p.getBasePositionAndOrientation, body)
        self._call(self._p.resetBasePositionAndOrientation, body, pos.tolist(), orn)

    def _link(self, name: str | None) -> int:
        if name is None:
            return self.ee_index
        try:
            return self.link_index[name]
        except KeyError:
            raise UnknownNameError(f"no link named '{name}'") from None

    def _states(self):
        s = self._call(self._p.getJointStates, self.body, self.movable)
        q = np.array([x[0] for x in s])
        qd = np.array([x[1] for x in s])
        tau = np.array([x[3] for x in s])
        return q, qd, tau

    def _command(self, q, qd=None) -> None:
        """Position-control targets for the chain (others held)."""
        n = len(self.movable)
        target, vel = np.empty(n), np.zeros(n)
        target[self._chain] = q
        target[self._others] = self._hold_others
        if qd is not None:
            vel[self._chain] = qd
        self._call(
            self._p.setJointMotorControlArray,
            self.body,
            self.movable,
            self._p.POSITION_CONTROL,
            targetPositions=target.tolist(),
            targetVelocities=vel.tolist(),
            forces=self.max_forces.tolist(),
            positionGains=[self.position_gain] * n,
            velocityGains=[self.velocity_gain] * n,
        )

    def reset(self, q) -> None:
        """Teleport the arm to ``q`` at rest (fingers to their hold position) and hold it."""
        q = _vector(q, self.dof, "q")
        for j, v in zip(self.joint_index, q):
            self._call(self._p.resetJointState, self.body, j, float(v), 0.0)
        for k, v in zip(self._others, self._hold_others):
            self._call(self._p.resetJointState, self.body, self.movable[k], float(v), 0.0)
        self._command(q)
        self._raw = np.zeros(self.dof)
        self._world = np.zeros(self.dof)
        self._touching: list = []
        self._at_limit: list = []
        self._sensed_q = q.copy()

    def configuration(self) -> np.ndarray:
        """Measured joint positions (dof,), in robot.joint_names order."""
        return self._states()[0][self._chain]

    def velocities(self) -> np.ndarray:
        """Measured joint velocities (dof,)."""
        return self._states()[1][self._chain]

    def ee_position(self) -> np.ndarray:
        """World position of the end-effector link's frame (what robot.fk returns)."""
        return self.link_position(None)

    def link_position(self, link: str | None) -> np.ndarray:
        s = self._call(
            self._p.getLinkState, self.body, self._link(link), computeForwardKinematics=True
        )
        return np.array(s[4])

    def closest(self, q=None, max_distance: float = 1.0) -> dict[str, tuple[float, str]]:
        """{obstacle: (distance, link)}: PyBullet's own closest distance
        (``getClosestPoints`` on the loaded collision shapes; negative when
        penetrating) between the arm and the table (``"table"``) and each
        object, with the arm's link that comes closest. With ``q`` the arm is
        first teleported there (``reset``). Obstacles farther than
        ``max_distance`` read (inf, "")."""
        if q is not None:
            self.reset(q)
        bodies = dict(self._bodies_by_name())
        names = {i: n for n, i in self.link_index.items()}
        names[-1] = self._call(self._p.getBodyInfo, self.body)[0].decode()
        out = {}
        for name, body in bodies.items():
            pts = self._call(self._p.getClosestPoints, self.body, body, float(max_distance))
            if not pts:
                out[name] = (float("inf"), "")
                continue
            best = min(pts, key=lambda c: c[8])
            out[name] = (float(best[8]), names.get(best[3], str(best[3])))
        return out

    def _bodies_by_name(self):
        if getattr(self, "table", None) is not None:
            yield "table", self.table
        for n, (body, obj) in self._objects.items():
            if obj.collision:
                yield n, body

    # ---------------------------------------------------------------- sensing

    def step(self, force=None, link: str | None = None) -> np.ndarray:
        """One simulation step, with ``force`` (3,) N in the world frame on ``link``
        (default the EE) at its frame origin during it; returns :meth:`external_torque`."""
        q0, qd0, _ = self._states()
        if force is not None:
            index = self._link(link)
            self._apply_force(index, force, self._frame(index)[0])
        if self._drag is not None:
            # The mouse's spring, capped, at the grabbed point: a force of known
            # size that the estimate below feels as J^T F.
            d = self._drag
            d.point = self.drag_point()
            d.force = drag_force(d.point, d.target)
            self._apply_force(d.link, d.force, d.point)
        self._call(self._p.stepSimulation)
        _, qd, tau_motor = self._states()
        qdd = (qd - qd0) / self.time_step
        # ID at the state the step started from: PyBullet integrates semi-implicitly
        # (qd += dt * qdd(q0, qd0, tau); q += dt * qd), so with that state and this qdd
        # the model is the simulated one exactly and a free arm reads 0 to ~1e-10 Nm.
        tau_id = np.array(
            self._call(
                self._p.calculateInverseDynamics, self.body, q0.tolist(), qd0.tolist(), qdd.tolist()
            )
        )
        raw = (tau_id - tau_motor)[self._chain]
        if self.torque_noise > 0:
            raw = raw + self.rng.normal(0.0, self.torque_noise, self.dof)
        self._raw = raw
        self._sensed_q = q0[self._chain]
        self._world, self._touching = self._contact_torque()
        lo, hi = self.robot.joint_limits().T
        q = self._states()[0][self._chain]
        self._at_limit = [
            int(j) for j in np.nonzero((q <= lo + LIMIT_BAND) | (q >= hi - LIMIT_BAND))[0]
        ]
        return self.external_torque()

    def _apply_force(self, link: int, force, point) -> None:
        """applyExternalForce of `force` (3,) N at the world `point` on PyBullet
        `link`, for the next step."""
        self._call(
            self._p.applyExternalForce,
            self.body,
            link,
            [float(f) for f in force],
            [float(x) for x in point],
            self._p.WORLD_FRAME,
        )

    def _contact_torque(self) -> tuple[np.ndarray, list]:
        """The chain torque of the table's and objects' contact forces on the arm
        in the last step (PyBullet's contact points: normal force and both
        friction forces at each point, through the point's Jacobian), and
        [(obstacle, link, normal force N)] of the contacts."""
        pb = self._p
        tau = np.zeros(self.dof)
        touching = []
        bodies = list(self._bodies_by_name())
        if not bodies:
            return tau, touching
        q, _, _ = self._states()
        zeros = [0.0] * len(q)
        names = {i: n for n, i in self.link_index.items()}
        for name, body in bodies:
            for c in self._call(pb.getContactPoints, self.body, body):
                link, pos = c[3], np.array(c[5])
                force = c[9] * np.array(c[7]) + c[10] * np.array(c[11]) + c[12] * np.array(c[13])
                tau += self._point_jacobian(link, pos, q, zeros).T @ force
                touching.append((name, names.get(link, "base"), float(c[9])))
        return tau, touching

    def _point_jacobian(self, link: int, pos, q, zeros) -> np.ndarray:
        """(3, dof): the chain's positional Jacobian of the world point `pos` fixed
        to PyBullet `link` (-1: the base), at the movable joints' positions q.
        calculateJacobian takes the point in the link's URDF frame (its docs say
        the centre of mass frame, but a force at the iiwa's link 7 origin, 2 cm
        from its COM, is sensed as J^T F only with the URDF frame)."""
        pb = self._p
        if link >= 0:
            s = self._call(pb.getLinkState, self.body, link, computeForwardKinematics=True)
            com, orn = s[4], s[5]
        else:
            com, orn = self._call(pb.getBasePositionAndOrientation, self.body)
        rot = np.array(self._call(pb.getMatrixFromQuaternion, orn)).reshape(3, 3)
        local = rot.T @ (np.asarray(pos, float) - np.array(com))
        jac, _ = self._call(
            pb.calculateJacobian, self.body, link, local.tolist(), q.tolist(), zeros, zeros
        )
        return np.array(jac)[:, self._chain]

    def point_torque(self, force, point, link: str | None = None) -> np.ndarray:
        """(dof,) Nm: ``J_p(q)^T F``, the chain torque of the force ``F`` (3,) N at
        the world ``point`` on ``link`` (default the EE), at the arm's current
        configuration: what a perfect sensor reads of that force (the drag's
        reference, as :func:`jacobian_transpose_force` is at the EE's origin)."""
        q = self._states()[0]
        index = self._link(link)
        jac = self._point_jacobian(index, _vector(point, 3, "point"), q, [0.0] * len(q))
        return jac.T @ _vector(force, 3, "force")

    def external_torque(self, dead_band: bool = True) -> np.ndarray:
        """The torque-sensing estimate of the human's push in the last step, (dof,) Nm:
        ``tau_ext = ID(q, qd, qdd) - tau_motor`` less the torque of the arm's
        contacts with the table and the objects (:meth:`contact_torque`), with the
        per-joint dead band (``|tau_i| < band_i`` -> 0) unless ``dead_band=False``.
        Zero before any step. Joint-limit reactions are not removed (they cannot
        be told apart); :attr:`joints_at_limit` says when one may be in it.

        ``ID`` is evaluated at (q, qd) at the start of the last step, with ``qdd``
        the velocity change over the step divided by the time step; ``tau_motor``
        is the torque the motor applied during the step. Positive along a joint's
        axis means the world (the human) pushes the joint that way: J_v^T F for a
        force F at the EE.
        """
        raw = self._raw - self._world
        if dead_band:
            raw[np.abs(raw) < self.dead_band] = 0.0
        return raw

    def contact_torque(self) -> np.ndarray:
        """(dof,) Nm: the part of the last step's estimate that the arm's contacts
        with the table and the objects account for."""
        return self._world.copy()

    @property
    def contacts(self) -> list[tuple[str, str, float]]:
        """[(obstacle, arm link, normal force N)] of the last step's contacts."""
        return list(self._touching)

    @property
    def joints_at_limit(self) -> list[int]:
        """Chain joints within LIMIT_BAND of a limit after the last step."""
        return list(self._at_limit)

    def hold_and_push(
        self,
        q,
        force,
        settle_steps: int = 120,
        push_steps: int = 240,
        average_steps: int = 20,
        link: str | None = None,
        dead_band: bool = True,
    ) -> np.ndarray:
        """Reset to ``q``, hold it under position control for ``settle_steps``, then
        apply the constant world-frame ``force`` (3,) on the EE (or ``link``) for
        ``push_steps``; returns the mean raw estimate over the last
        ``average_steps`` steps, then the dead band unless ``dead_band=False``."""
        if push_steps < 1 or not 1 <= average_steps <= push_steps or settle_steps < 0:
            raise ParameterError("need push_steps >= average_steps >= 1 and settle_steps >= 0")
        q = _vector(q, self.dof, "q")
        force = _vector(force, 3, "force")
        self.reset(q)
        for _ in range(settle_steps):
            self.step()
        acc = np.zeros(self.dof)
        for k in range(push_steps):
            self.step(force, link)
            if k >= push_steps - average_steps:
                acc += self._raw - self._world
        est = acc / average_steps
        if dead_band:
            est[np.abs(est) < self.dead_band] = 0.0
        return est

    # -------------------------------------------------------------- execution

    def execute(
        self,
        xi,
        seconds_per_segment: float = 0.1,
        push: Push | tuple | None = None,
        on_step: Callable[[StepInfo], Any] | None = None,
        *,
        reset: bool = True,
        hold_seconds: float = 0.0,
        interpolation: str = "cubic",
        real_time: bool | None = None,
    ) -> Execution:
        """Drive the plan ``xi`` (T, dof) under position control and log it.

        Waypoint k is due ``k * seconds_per_segment`` after the start; between
        waypoints the reference is interpolated (``interpolation="cubic"``: a C1
        spline with zero velocity at both ends, ``"linear"``: straight segments)
        and the motors get its position and velocity as targets. With
        ``reset=True`` the arm is first teleported to ``xi[0]``; otherwise it
        starts where it is and the reference begins at ``xi[0]``.

        ``push``: a :class:`Push` or a tuple ``(index, force, duration[, link])``.
        The force is applied each step while active (if it outlasts the plan the
        arm holds the last waypoint until it ends) and sensed through
        :meth:`external_torque`; the result carries ``u_h`` (mean over the push),
        ``u_h_peak`` and ``u_h_model``. ``hold_seconds`` holds the last waypoint
        after the plan. ``on_step(info: StepInfo)`` is called after every step;
        a truthy return value stops the execution (``Execution.stopped``).
        ``real_time`` (default: in GUI mode) sleeps so that a step takes
        ``time_step`` of wall time.
        """
        xi = np.asarray(xi, float)
        if xi.ndim != 2 or xi.shape[1] != self.dof or len(xi) < 1:
            raise ShapeError(f"xi must have shape (T, {self.dof}), got {xi.shape}")
        if not np.all(np.isfinite(xi)):
            raise ParameterError("xi must be finite")
        if not (np.isfinite(seconds_per_segment) and seconds_per_segment > 0):
            raise ParameterError("seconds_per_segment must be positive")
        if interpolation not in ("cubic", "linear"):
            raise ParameterError("interpolation must be 'cubic' or 'linear'")
        push = _as_push(push)
        seconds_per_segment, hold_seconds = float(seconds_per_segment), float(hold_seconds)
        dt = self.time_step
        plan = _Plan(xi, seconds_per_segment, interpolation)
        waypoint_steps = np.array(
            [max(round(k * seconds_per_segment / dt) - 1, 0) for k in range(len(xi))]
        )
        n_steps = round(plan.duration / dt) + round(hold_seconds / dt)
        n_steps = max(n_steps, 1)
        push_on = push_off = -1
        force = None
        if push is not None:
            if not 0 <= push.index < len(xi):
                raise ParameterError(f"push index {push.index} outside the plan (T = {len(xi)})")
            force = _vector(push.force, 3, "push force")
            self._link(push.link)  # UnknownNameError now rather than mid-run
            push_on = round(int(push.index) * seconds_per_segment / dt)
            push_off = push_on + max(round(float(push.duration) / dt), 1)
            n_steps = max(n_steps, push_off)
        if real_time is None:
            real_time = self.gui
        if reset:
            self.reset(xi[0])
        log_q, log_ee, log_tau, log_raw, log_target, mask, log_qs = [], [], [], [], [], [], []
        log_world, touched, limited = [], {}, set()
        stopped = False
        wall = time.perf_counter()
        for s in range(n_steps):
            # Target velocity: the reference's secant over this step, so that an arm
            # on the reference stays on it exactly (the motor aims at target_velocity
            # + position_gain * (target - q) / dt for the velocity after the step).
            target = plan(s * dt)[0]
            self._command(target, (plan((s + 1) * dt)[0] - target) / dt)
            active = push_on <= s < push_off
            tau = self.step(force if active else None, push.link if push else None)
            q = self.configuration()
            ee = self.ee_position()
            log_q.append(q)
            log_ee.append(ee)
            log_tau.append(tau)
            log_raw.append(self._raw)
            log_world.append(self._world)
            if active:
                for obstacle, link, normal in self._touching:
                    key = (obstacle, link)
                    touched[key] = max(touched.get(key, 0.0), normal)
                limited.update(self._at_limit)
            log_qs.append(self._sensed_q)
            log_target.append(target)
            mask.append(active)
            if real_time:
                wall += dt
                time.sleep(max(0.0, wall - time.perf_counter()))
            if on_step is not None:
                t = (s + 1) * dt
                info = StepInfo(
                    s,
                    t,
                    q,
                    self.velocities(),
                    ee,
                    tau,
                    self._raw - self._world,
                    active,
                    min(int(t / seconds_per_segment + 1e-9), len(xi) - 1),
                    list(self._touching),
                    list(self._at_limit),
                    self._sensed_q.copy(),
                )
                if on_step(info):
                    stopped = True
                    break
        ex = Execution(
            times=(np.arange(len(log_q)) + 1) * dt,
            joint_path=np.array(log_q).reshape(-1, self.dof),
            ee_path=np.array(log_ee).reshape(-1, 3),
            tau_ext=np.array(log_tau).reshape(-1, self.dof),
            tau_raw=np.array(log_raw).reshape(-1, self.dof),
            targets=np.array(log_target).reshape(-1, self.dof),
            waypoint_steps=waypoint_steps,
            push_mask=np.array(mask, bool),
            push=push,
            stopped=stopped,
        )
        ex.tau_contact = np.array(log_world).reshape(-1, self.dof)
        if push is not None and ex.push_mask.any():
            world = ex.tau_contact[ex.push_mask]
            raw = ex.tau_raw[ex.push_mask] - world
            ex.index = push.index
            ex.u_h = raw.mean(axis=0)
            ex.u_h_peak = raw[int(np.argmax(np.linalg.norm(raw, axis=1)))]
            raw_mean = ex.tau_raw[ex.push_mask].mean(axis=0)
            qs = np.array(log_qs)[ex.push_mask] if push.link is None else None
            ex.sensing = _sensing(self, raw_mean, world, touched, limited, qs)
            if push.link is None:
                ex.u_h_model = np.mean(
                    [jacobian_transpose_force(self.robot, q, force) for q in qs], axis=0
                )
                ex.force = estimate_force(self.robot, qs, raw)
                ex.u_h_at_waypoint = jacobian_transpose_force(self.robot, xi[push.index], ex.force)
        return ex

    def move_to(self, q, seconds: float = 1.0, **kw) -> Execution:
        """Drive smoothly from the current configuration to ``q`` (no teleport)."""
        xi = np.array([self.configuration(), _vector(q, self.dof, "q")])
        return self.execute(xi, seconds, reset=False, **kw)

    # -------------------------------------------------------------------- GUI

    @property
    def drag(self) -> Drag | None:
        """The mouse's current hold on the arm (None when not dragging)."""
        return self._drag

    def _frame(self, link: int) -> tuple[np.ndarray, np.ndarray]:
        s = self._call(self._p.getLinkState, self.body, link, computeForwardKinematics=True)
        rot = np.array(self._call(self._p.getMatrixFromQuaternion, s[5])).reshape(3, 3)
        return np.array(s[4]), rot

    def grab(self, ray_from, ray_to) -> str | None:
        """Start a drag where the ray from ``ray_from`` to ``ray_to`` first hits the
        arm (PyBullet's rayTest); returns the link's name, or None (and no drag)
        when the ray hits something else, nothing, or the fixed base (a force on
        it moves nothing). The spring's target starts at the hit point."""
        a, b = _vector(ray_from, 3, "ray_from"), _vector(ray_to, 3, "ray_to")
        hit = self._call(self._p.rayTest, a.tolist(), b.tolist())[0]
        body, link, pos = hit[0], hit[1], np.array(hit[3])
        if body != self.body or link < 0:
            self._drag = None
            return None
        frame, rot = self._frame(link)
        self._drag = Drag(link, rot.T @ (pos - frame), float(np.linalg.norm(pos - a)), pos)
        return {i: n for n, i in self.link_index.items()}[link]

    def drag_to(self, ray_from, ray_to) -> None:
        """Move the spring's target to the ray's point at the grab's depth (no-op
        without a drag)."""
        if self._drag is None:
            return
        a, b = _vector(ray_from, 3, "ray_from"), _vector(ray_to, 3, "ray_to")
        d = b - a
        self._drag.target = a + self._drag.depth * d / np.linalg.norm(d)

    def release(self) -> None:
        """End the drag: no force from the next step on."""
        self._drag = None

    def drag_point(self) -> np.ndarray:
        """World position of the grabbed point now."""
        if self._drag is None:
            raise ParameterError("drag_point: nothing is grabbed")
        frame, rot = self._frame(self._drag.link)
        return frame + rot @ self._drag.local

    def handle_mouse(self, events, camera=None) -> list[tuple]:
        """Turn getMouseEvents() tuples into grab / drag_to / release (see
        :func:`mouse_actions`), the rays through ``camera`` (default: the
        viewer's, getDebugVisualizerCamera); returns the actions taken."""
        actions = mouse_actions(events, self._drag is not None)
        if actions and camera is None:
            camera = self.camera()
        for a in actions:
            if a[0] == "grab":
                self.grab(*mouse_ray(camera, a[1], a[2]))
            elif a[0] == "drag":
                self.drag_to(*mouse_ray(camera, a[1], a[2]))
            else:
                self.release()
        return actions

    def camera(self) -> tuple:
        """The viewer's camera, ``getDebugVisualizerCamera()`` (all zeros in DIRECT
        mode): what :func:`mouse_ray` turns a pixel into a ray with."""
        return self._call(self._p.getDebugVisualizerCamera)

    def _events(self):
        """The viewer's (keyboard, mouse) events since the last call."""
        return (
            self._call(self._p.getKeyboardEvents),
            self._call(self._p.getMouseEvents),
        )

    def gui_loop(
        self,
        xi,
        on_push: Callable[[int, np.ndarray], np.ndarray | None],
        seconds_per_segment: float = 0.1,
        *,
        min_push_steps: int = 12,
        release_steps: int = 24,
        max_loops: int | None = None,
        on_keys: Callable[[dict], Any] | None = None,
        events: Callable[[], tuple[dict, list]] | None = None,
        push: str = "force",
    ) -> np.ndarray:
        """Repeat the plan ``xi`` until the window is closed (or ``max_loops`` passes,
        or ``on_keys`` says "quit"); drag the arm with the mouse to correct it.

        Every step, ``events()`` gives (getKeyboardEvents(), getMouseEvents())
        (default: the viewer's in GUI mode, none in DIRECT mode). The mouse
        drives :meth:`handle_mouse`: a left press on the arm grabs it, and while
        the button is held a spring pulls the grabbed point towards the mouse,
        capped at MAX_DRAG_FORCE (Ctrl or Alt held: the press is the viewer's,
        to turn the camera). The keys go to ``on_keys(keys)``, which returns
        None, "quit" (gui_loop returns), or a plan (T', dof) that replaces the
        current one (the arm drives to its start and repeats it).

        A push starts when the dead-banded estimate is non-zero for
        ``min_push_steps`` consecutive steps and ends after ``release_steps``
        steps of zeros. Then ``on_push(index, u_h)`` is called with the waypoint
        passed when the push started and u_h read at that waypoint: with
        ``push="force"`` (a push at the end effector, as the diagnosis takes it),
        the least-squares force behind the raw estimates at the configurations
        they were felt in (:func:`estimate_force`) mapped to J_v(xi[index])^T F,
        since the arm moves on while it is dragged; with ``push="torque"`` the
        mean raw estimate over the push. If it returns a plan (T', dof), the arm
        continues along it from the next waypoint and repeats it from then on.
        Between passes the arm drives back to the plan's start. Returns the last
        plan. In DIRECT mode it runs the same way, with scripted forces or
        ``events`` the only input.
        """
        full = np.asarray(xi, float)
        if full.ndim != 2 or full.shape[1] != self.dof or len(full) < 2:
            raise ShapeError(f"xi must have shape (T >= 2, {self.dof}), got {full.shape}")
        if push not in ("force", "torque"):
            raise ParameterError(f"push: must be 'force' or 'torque', got {push!r}")
        if events is None and self.gui:
            events = self._events
        if self.gui and on_keys is not None:
            # Our keys, not the viewer's shortcuts (w: wireframe, g: its GUI, ...).
            self._call(self._p.configureDebugVisualizer, self._p.COV_ENABLE_KEYBOARD_SHORTCUTS, 0)
        try:
            return self._gui_loop(
                full,
                on_push,
                seconds_per_segment,
                min_push_steps,
                release_steps,
                max_loops,
                on_keys,
                events,
                push,
            )
        except self._p.error:
            if self._p.isConnected(physicsClientId=self.client):
                raise
            return full  # the window was closed mid-step
        finally:
            self._drag = None

    def _plan_from(self, new, what: str) -> np.ndarray:
        new = np.asarray(new, float)
        if new.ndim != 2 or new.shape[1] != self.dof or len(new) < 2:
            raise ShapeError(f"{what} must return (T >= 2, {self.dof}), got {new.shape}")
        return new

    def _gui_loop(
        self,
        full,
        on_push,
        seconds_per_segment,
        min_push_steps,
        release_steps,
        max_loops,
        on_keys,
        events,
        push,
    ):
        pb = self._p
        command: dict = {}

        def poll(info=None) -> bool:
            """Read the events; True (stop this execution) when a key asked for
            something the loop must act on."""
            if events is None:
                return False
            keys, mouse = events()
            camera_keys = (pb.B3G_CONTROL, pb.B3G_ALT)
            turning = any(keys.get(k, 0) & pb.KEY_IS_DOWN for k in camera_keys)
            if turning:  # the viewer turns the camera: no grab
                mouse = [
                    m for m in mouse if m[0] != MOUSE_BUTTON_EVENT or m[4] & pb.KEY_WAS_RELEASED
                ]
            self.handle_mouse(mouse)
            if on_keys is not None and keys:
                result = on_keys(keys)
                if result is not None:
                    command["result"] = result
                    return True
            return False

        def act() -> bool:
            """Apply a key's command; True when the loop must end."""
            result = command.pop("result", None)
            if isinstance(result, str):
                if result != "quit":
                    raise ParameterError(f"on_keys returned '{result}'; only 'quit' is known")
                return True
            nonlocal full
            full = self._plan_from(result, "on_keys")
            return False

        loops = 0
        while max_loops is None or loops < max_loops:
            if not self._p.isConnected(physicsClientId=self.client):
                break
            if np.linalg.norm(self.configuration() - full[0]) > 1e-3:
                self.move_to(full[0], 1.0, real_time=self.gui, on_step=poll)
                if command:
                    if act():
                        return full
                    continue
            # seg[j] stands for full[offset + j] (seg[0] may be the current state instead).
            seg, offset = full, 0
            restart = False
            while True:
                det = _PushDetector(min_push_steps, release_steps)

                def on_step(info, det=det):
                    return poll(info) or det(info)

                self.execute(
                    seg,
                    seconds_per_segment,
                    on_step=on_step,
                    reset=False,
                    hold_seconds=release_steps * self.time_step,
                    real_time=self.gui,
                )
                # A push still going on when the plan ends: hold the end until released.
                while det.active and not det.done and not command:
                    self.execute(
                        seg[-1:],
                        seconds_per_segment,
                        on_step=on_step,
                        reset=False,
                        hold_seconds=1.0,
                        real_time=self.gui,
                    )
                if command:
                    # A key (reset, a moved object, quit): any push under way is dropped.
                    if act():
                        return full
                    restart = True
                    break
                if not det.done:
                    break
                index = min(offset + det.index, len(full) - 1)
                # How the push was told from the world, for on_push to read.
                self.last_push_sensing = det.sensing(self, force=push == "force")
                u_h = det.u_h
                if push == "force":
                    force = estimate_force(self.robot, det.configurations, det.samples)
                    u_h = jacobian_transpose_force(self.robot, full[index], force)
                new = on_push(index, u_h)
                if new is not None:
                    full = self._plan_from(new, "on_push")
                # Go on from the current state towards the waypoint after the push.
                nxt = index + 1
                if nxt >= len(full):
                    break
                seg, offset = np.vstack([self.configuration(), full[nxt:]]), nxt - 1
            if not restart:
                loops += 1
        return full

    # -------------------------------------------------------------- lifecycle

    def close(self) -> None:
        """Disconnect from PyBullet (idempotent)."""
        if getattr(self, "client", -1) >= 0:
            try:
                if self._p.isConnected(physicsClientId=self.client):
                    self._p.disconnect(physicsClientId=self.client)
            except self._p.error:  # pragma: no cover - already gone
                pass
            self.client = -1

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _PushDetector:
    """on_step callback for gui_loop: stops execution when a push has come and gone."""

    def __init__(self, min_steps: int, release_steps: int):
        self.min_steps, self.release_steps = min_steps, release_steps
        self.run = self.quiet = 0
        self.samples: list[np.ndarray] = []
        self.configurations: list[np.ndarray] = []  # where each sample was felt
        self.touched: dict = {}
        self.limited: set = set()
        self.index = 0
        self.active = self.done = False
        self.u_h: np.ndarray | None = None

    def __call__(self, info: StepInfo) -> bool:
        felt = bool(np.any(info.tau_ext != 0.0))
        if not self.active:
            if felt:
                if self.run == 0:
                    self.index, self.samples, self.configurations = info.segment, [], []
                    self.touched, self.limited = {}, set()
                self.run += 1
                self._note(info)
                if self.run >= self.min_steps:
                    self.active = True
            else:
                self.run = 0
            return False
        if felt:
            self.quiet = 0
            self._note(info)
            return False
        self.quiet += 1
        if self.quiet >= self.release_steps:
            self.u_h = np.mean(self.samples, axis=0)
            self.done = True
            return True
        return False

    def _note(self, info: StepInfo) -> None:
        self.samples.append(info.tau_raw)
        self.configurations.append(info.q if info.sensed_q is None else info.sensed_q)
        for obstacle, link, normal in info.contacts:
            self.touched[(obstacle, link)] = max(self.touched.get((obstacle, link), 0.0), normal)
        self.limited.update(info.joints_at_limit)

    def sensing(self, scene, force: bool = False) -> dict:
        """Execution.sensing for the push this detector saw; ``force``: it is
        read as an end-effector force (at :attr:`configurations`)."""
        raw = np.mean(self.samples, axis=0) if self.samples else np.zeros(scene.dof)
        zero = np.zeros((1, scene.dof))
        qs = self.configurations if force else None
        return _sensing(scene, raw, zero, self.touched, self.limited, qs)


def _demo() -> None:  # pragma: no cover - needs a display
    """``python -m corrigible.sim``: the bundled vase scenario in the GUI; drag the
    arm and each push is learned from (corrigible.interactive.Session)."""
    from .interactive import Session
    from .runner import make_scene
    from .scenario import load

    scenario = load("vase")
    with make_scene(scenario, gui=True) as scene:
        Session(scenario, scene).run()


if __name__ == "__main__":  # pragma: no cover
    _demo()
