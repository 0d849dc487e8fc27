"""Exceptions raised by corrigible. Every one derives from :class:`Error`.

Most also derive from the builtin a caller would expect (``ValueError`` for a
bad argument, ``LookupError`` for an unknown name), so ``except ValueError``
keeps working.
"""

from __future__ import annotations


class Error(Exception):
    """Base class of every corrigible error."""


class ShapeError(Error, ValueError):
    """An array argument has the wrong number of dimensions or the wrong length."""


class NonFiniteError(Error, ValueError):
    """An argument contains NaN or infinity."""


class ParameterError(Error, ValueError):
    """A parameter is outside its allowed range (e.g. a negative sigma)."""


class UnknownNameError(Error, LookupError):
    """A link, joint, object or feature name that does not exist."""


class UrdfError(Error, ValueError):
    """A URDF file is missing, cannot be parsed, or has no chain to the EE link."""


class UnreachableError(Error):
    """Inverse kinematics could not reach the target pose."""


class ScenarioError(Error, ValueError):
    """A scenario file is malformed: bad TOML, an unknown field, a missing object,
    an unknown feature kind, an unreachable pose. The message names the field."""


class ConvergenceError(Error):
    """A solver stopped without converging; its result is not an answer."""


__all__ = [
    "ConvergenceError",
    "Error",
    "NonFiniteError",
    "ParameterError",
    "ShapeError",
    "UnknownNameError",
    "UnreachableError",
    "UrdfError",
]
