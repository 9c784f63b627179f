"""Real robots (issue 13): serial manipulators from URDF / Pinocchio as separable power balances (A3).

* :func:`robot_model` -- a :class:`RobotModel`: storage ``S = T + V`` (Pinocchio's
  energy regressors), dissipation ``d = sum f_v,i qdot_i^2``, supply ``s = qdot^T tau``,
  so ``dS/dt = -d + s`` (eq. (powbal)); ``G(theta)`` carries the chosen unknowns
  (payload mass and centre of mass, link parameters, friction).
* :mod:`.loading` -- URDF files (example-robot-data found locally, never downloaded),
  URDF text, shipped names, the library's two-link arm as a Pinocchio model.
* :mod:`.simulation` -- computed torque and fixed-step RK4 with Pinocchio's ABA.

Pinocchio (``pip install pin``) is imported on first use.
"""

from .loading import (
                      SHIPPED,
                      RobotModelError,
                      UnsupportedJointError,
                      URDFNotFoundError,
                      find_urdf,
                      load_pinocchio_model,
                      robots_dir,
                      two_link_arm,
)
from .model import RobotModel, robot_model
from .simulation import (
                      closed_loop_stiffness,
                      computed_torque,
                      simulate,
                      sinusoid_reference,
)

__all__ = [
                      "SHIPPED",
                      "RobotModel",
                      "RobotModelError",
                      "URDFNotFoundError",
                      "UnsupportedJointError",
                      "closed_loop_stiffness",
                      "computed_torque",
                      "find_urdf",
                      "load_pinocchio_model",
                      "robot_model",
                      "robots_dir",
                      "simulate",
                      "sinusoid_reference",
                      "two_link_arm",
]
