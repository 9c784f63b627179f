"""Robots as Pinocchio models: URDF files, URDF text, shipped names, the library's own two-link arm.

Nothing is downloaded. URDF files of `example-robot-data` are found, in
order, through the ``example_robot_data`` Python package when it is
importable, through the environment variable
``EXAMPLE_ROBOT_DATA_MODEL_DIR``, and through the ``cmeel.prefix`` tree that
the ``example-robot-data`` wheel installs next to Pinocchio
(``.../site-packages/cmeel.prefix/share/example-robot-data/robots``).
:func:`pinocchio.buildModelFromUrdf` needs no meshes.

Supported joints: one-degree-of-freedom revolute and prismatic joints
(``nq = nv = 1``: Pinocchio's RX, RY, RZ, RevoluteUnaligned, PX, PY, PZ,
PrismaticUnaligned). Floating bases, spherical, planar, continuous
(unbounded, ``nq = 2``) and composite joints are refused with an error that
names the joint; joints can be frozen with ``lock=`` (e.g. the Panda's
fingers).
"""

from __future__ import annotations

import os
import pathlib
import sys

import numpy as np

__all__ = [
    "SHIPPED",
    "SUPPORTED_JOINTS",
    "RobotModelError",
    "URDFNotFoundError",
    "UnsupportedJointError",
    "find_urdf",
    "load_pinocchio_model",
    "robots_dir",
    "two_link_arm",
]

#: Pinocchio joint types (``JointModel.shortname()``) accepted.
SUPPORTED_JOINTS = ("JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned",
                    "JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned")

#: Names accepted in place of a URDF: ``name -> (path under the robots directory, joints locked by default)``.
#: ``"two_link"`` is the arm of :mod:`powerbalance.examples.manipulator`, built in code (:func:`two_link_arm`).
SHIPPED = {
    "ur3": ("ur_description/urdf/ur3_robot.urdf", ()),
    "ur5": ("ur_description/urdf/ur5_robot.urdf", ()),
    "ur10": ("ur_description/urdf/ur10_robot.urdf", ()),
    "panda": ("panda_description/urdf/panda.urdf", ("panda_finger_joint1", "panda_finger_joint2")),
    "two_link": (None, ()),
}


class RobotModelError(ValueError):
    """A robot description or a request on it that cannot be used (the message names the argument)."""


class UnsupportedJointError(RobotModelError):
    """A joint type the robot models do not support (floating base, spherical, continuous, ...)."""


class URDFNotFoundError(RobotModelError, FileNotFoundError):
    """The URDF path (or shipped robot's file) does not exist."""


def _pin():
    try:
        import pinocchio
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("powerbalance.robots needs Pinocchio: pip install pin (and example-robot-data for the "
                          "shipped URDFs)") from exc
    return pinocchio


def robots_dir() -> pathlib.Path | None:
    """The ``robots`` directory of example-robot-data, or None when it is not installed (never downloads)."""
    try:  # the Python package, when present, knows its own data path
        from example_robot_data.path import EXAMPLE_ROBOT_DATA_MODEL_DIR as d  # type: ignore

        if pathlib.Path(d).is_dir():
            return pathlib.Path(d)
    except Exception:  # noqa: BLE001, S110 - not installed or a different layout: look elsewhere
        pass
    env = os.environ.get("EXAMPLE_ROBOT_DATA_MODEL_DIR")
    if env and pathlib.Path(env).is_dir():
        return pathlib.Path(env)
    tail = pathlib.Path("share", "example-robot-data", "robots")
    candidates = []
    for entry in sys.path:
        p = pathlib.Path(entry or ".")
        candidates += [p / "cmeel.prefix" / tail]
        for parent in p.parents:     # .../cmeel.prefix/lib/pythonX.Y/site-packages is itself on sys.path
            if parent.name == "cmeel.prefix":
                candidates.append(parent / tail)
                break
    candidates.append(pathlib.Path(sys.prefix) / tail)
    for c in candidates:
        if c.is_dir():
            return c
    return None


def find_urdf(name: str) -> pathlib.Path:
    """Path of a shipped robot's URDF (``"ur5"``, ``"panda"``, ...), see :data:`SHIPPED`."""
    if name not in SHIPPED or SHIPPED[name][0] is None:
        raise RobotModelError(f"robot: expected one of {sorted(k for k, v in SHIPPED.items() if v[0])} for a shipped "
                              f"URDF, got {name!r}")
    root = robots_dir()
    if root is None:
        raise URDFNotFoundError(f"robot: {name!r} is an example-robot-data URDF, but that package's data were not "
                                "found (pip install example-robot-data, or set EXAMPLE_ROBOT_DATA_MODEL_DIR)")
    path = root / SHIPPED[name][0]
    if not path.is_file():
        raise URDFNotFoundError(f"robot: expected the URDF of {name!r} at {path}, no such file")
    return path


def two_link_arm(m=1.0, l=0.5, b=0.5, gravity=9.81):
    """The two-link arm of :mod:`powerbalance.examples.manipulator` as a Pinocchio model.

    Vertical plane (x, y), gravity ``-g e_y``, revolute joints about ``z``
    (``joint1`` at the origin, ``joint2`` at ``l e_x`` of link 1), uniform rods
    of mass ``m`` and length ``l`` (centre of mass ``l/2 e_x``, inertia
    ``m l^2 / 12`` about ``y`` and ``z`` at the centre of mass, 0 about the rod),
    viscous friction ``b`` at both joints (``model.damping``). Angles are
    absolute-relative as in ``planar_arm_energy`` (``phi_1 = q_1``,
    ``phi_2 = q_1 + q_2``, measured from the horizontal). The potential of
    Pinocchio, ``V = sum m_i g y_i``, differs from the example's by the
    constant ``sum m_i g (L_i + c_i)`` (its zero below the lowest point).
    """
    pin = _pin()
    model = pin.Model()
    model.name = "two-link arm"
    model.gravity = pin.Motion(np.array([0.0, -gravity, 0.0]), np.zeros(3))
    rod = pin.Inertia(m, np.array([l / 2, 0.0, 0.0]), np.diag([0.0, m * l * l / 12, m * l * l / 12]))
    parent = 0
    place = pin.SE3.Identity()
    for k in (1, 2):
        j = model.addJoint(parent, pin.JointModelRZ(), place, f"joint{k}")
        model.appendBodyToJoint(j, rod, pin.SE3.Identity())
        fid = model.addJointFrame(j, 0)
        model.addBodyFrame(f"link{k}", j, pin.SE3.Identity(), fid)
        parent = j
        place = pin.SE3(np.eye(3), np.array([l, 0.0, 0.0]))
    model.damping = np.full(2, float(b))
    return model


def _parse_urdf(source: str, *, is_text: bool):
    pin = _pin()
    try:
        return pin.buildModelFromXML(source) if is_text else pin.buildModelFromUrdf(str(source))
    except Exception as exc:
        what = "the URDF text" if is_text else f"the URDF file {source}"
        raise RobotModelError(f"urdf_or_pinocchio_model: expected a parsable URDF, could not parse {what}: "
                              f"{exc}") from exc


def load_pinocchio_model(source, *, lock=None):
    """A fixed-base Pinocchio model with supported joints from a URDF path / text, a shipped name or a model.

    Parameters
    ----------
    source : pinocchio.Model, str or os.PathLike
        A model (copied), a URDF file path, URDF text (starts with ``<``),
        or a shipped name of :data:`SHIPPED`.
    lock : sequence of str, optional
        Joints to freeze at their neutral position (:func:`pinocchio.buildReducedModel`);
        default: the shipped robot's (the Panda's fingers), else none.

    Returns
    -------
    model : pinocchio.Model
    name : str
    """
    pin = _pin()
    default_lock = ()
    if isinstance(source, pin.Model):
        model, name = pin.Model(source), source.name or "robot"
    elif isinstance(source, (str, os.PathLike)):
        text = os.fspath(source)
        if isinstance(text, bytes):
            raise TypeError("urdf_or_pinocchio_model: expected str or a path, got bytes")
        if text.lstrip().startswith("<"):
            model = _parse_urdf(text, is_text=True)
            name = model.name or "robot"
        elif text in SHIPPED:
            name = text
            if text == "two_link":
                model = two_link_arm()
            else:
                model = _parse_urdf(str(find_urdf(text)), is_text=False)
                default_lock = SHIPPED[text][1]
        else:
            path = pathlib.Path(text)
            if not path.is_file():
                raise URDFNotFoundError(
                    f"urdf_or_pinocchio_model: expected an existing URDF file, URDF text or one of "
                    f"{sorted(SHIPPED)}, got {text!r} (no such file)")
            model = _parse_urdf(str(path), is_text=False)
            name = model.name or path.stem
    else:
        raise TypeError(f"urdf_or_pinocchio_model: expected a pinocchio.Model, a URDF path or text, or one of "
                        f"{sorted(SHIPPED)}, got {type(source).__name__}")
    lock = default_lock if lock is None else lock
    if isinstance(lock, str):
        lock = [lock]
    lock = list(lock)
    if lock:
        ids = []
        for jn in lock:
            if not isinstance(jn, str) or not model.existJointName(jn):
                movable = list(model.names)[1:]
                raise RobotModelError(f"lock: expected joint names of the model ({movable}), got {jn!r}")
            ids.append(model.getJointId(jn))
        model = pin.buildReducedModel(model, ids, pin.neutral(model))
    check_joints(model)
    return model, name


def check_joints(model) -> None:
    """Refuse joints other than 1-DOF revolute/prismatic ones, naming the joint and its type."""
    if model.njoints < 2:
        raise RobotModelError("urdf_or_pinocchio_model: expected a robot with at least one moving joint, got none")
    for j in range(1, model.njoints):
        jm = model.joints[j]
        kind = jm.shortname()
        if kind not in SUPPORTED_JOINTS or jm.nq != 1 or jm.nv != 1:
            hint = (" (a floating base: build the model without root_joint / a fixed base)"
                    if "FreeFlyer" in kind or "Planar" in kind else
                    " (a continuous joint has nq = 2: declare it revolute with limits)" if "Unbounded" in kind else "")
            raise UnsupportedJointError(
                f"urdf_or_pinocchio_model: joint {model.names[j]!r} has type {kind} (nq = {jm.nq}, nv = {jm.nv}); "
                f"expected a 1-DOF revolute or prismatic joint ({', '.join(SUPPORTED_JOINTS)}){hint}; "
                "lock it with lock=[...] to freeze it")
