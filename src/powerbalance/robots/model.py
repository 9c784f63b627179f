"""Serial robots with unknown inertial parameters as separable power balances (A3), from Pinocchio.

For a fixed-base robot with joint positions ``q``, velocities ``v = q'`` and
joint torques ``tau`` (state ``x = (q, v)``, ports ``u_p = tau``):

* storage   ``S = T + V = phi_S(x)^T pi``: kinetic plus potential energy,
  linear in the standard inertial parameters ``pi`` (10 per body, Pinocchio's
  order ``m, mc_x, mc_y, mc_z, Ixx, Ixy, Iyy, Ixz, Iyz, Izz``, inertia about
  the joint frame's origin); ``phi_S = computeKineticEnergyRegressor +
  computePotentialEnergyRegressor`` (Pinocchio >= 3);
* dissipation ``d = sum_i f_v,i v_i^2`` (viscous joint friction);
* supply     ``s = v^T tau``;

so that ``dS/dt = -d + s`` (eq. (powbal)) holds along every motion. The
unknowns ``theta`` are chosen by name; each standard parameter is a
polynomial in them (``pi = (m, m c, I_c + m (|c|^2 1 - c c^T))``, see
:mod:`._poly`), and the separation of A3 (eqs. (linparS), (linpard)) is
``S = (A^T phi_S)^T mu(theta) + pi_0^T phi_S``, ``G_S = mu`` the non-constant
monomials, ``G_d`` the unknown friction coefficients; ``G = col(G_S, G_d)``
(eq. (calg); no supply term is parameterised: ``b_s = v^T tau``).
"""

from __future__ import annotations

import numpy as np

from .._validation import as_vector, real_array
from . import _poly
from .face import LibraryFace
from .loading import RobotModelError, load_pinocchio_model

__all__ = ["COM_AXES", "INERTIA_ENTRIES", "STANDARD_NAMES", "RobotModel", "robot_model"]

#: Suffixes of the 10 standard parameters (``<body>.pi.<suffix>``), Pinocchio's order.
STANDARD_NAMES = ("m", "mc_x", "mc_y", "mc_z", "Ixx", "Ixy", "Iyy", "Ixz", "Iyz", "Izz")
COM_AXES = ("x", "y", "z")
#: Entries of the inertia about the centre of mass (``<body>.inertia.<entry>``), Pinocchio's order.
INERTIA_ENTRIES = ("xx", "xy", "yy", "xz", "yz", "zz")
_GROUPS = {"com": [f"com.{a}" for a in COM_AXES], "inertia": [f"inertia.{e}" for e in INERTIA_ENTRIES],
           "pi": [f"pi.{s}" for s in STANDARD_NAMES]}
_ATTRS = {"mass", "friction", *(a for g in _GROUPS.values() for a in g)}


def _sym6(I):
    I = np.asarray(I, dtype=float)
    return np.array([I[0, 0], I[0, 1], I[1, 1], I[0, 2], I[1, 2], I[2, 2]])


def _monomial_functions(E):
    """``G(theta) = prod_j theta_j^E_kj`` and its Jacobian; compiled with numba when available."""
    E = np.ascontiguousarray(E, dtype=np.int64)
    p, q = E.shape

    def G(theta):
        out = np.empty(p)
        for k in range(p):
            v = 1.0
            for j in range(q):
                for _ in range(E[k, j]):
                    v *= theta[j]
            out[k] = v
        return out

    def G_jacobian(theta):
        J = np.zeros((p, q))
        for k in range(p):
            for j in range(q):
                e = E[k, j]
                if e == 0:
                    continue
                v = float(e)
                for i in range(q):
                    n = E[k, i] - 1 if i == j else E[k, i]
                    for _ in range(n):
                        v *= theta[i]
                J[k, j] = v
        return J

    try:
        from numba import njit

        return njit(cache=False)(G), njit(cache=False)(G_jacobian)
    except ImportError:  # pragma: no cover - numba is a dependency; fall back to Python
        return G, G_jacobian


class _Body:
    """One rigid body that carries unknowns: a moving link (joint index) or the payload."""

    def __init__(self, label, joint, mass, com, inertia, R=None, p=None):
        self.label, self.joint = label, joint
        self.mass, self.com, self.inertia = float(mass), np.asarray(com, float), _sym6(inertia)
        self.R, self.p = R, p
        self.mode = None          # "physical" or "standard"
        self.vars = {}            # attribute -> variable index


class RobotModel(LibraryFace):
    """A serial robot with unknown inertial parameters and its power balance ``dS/dt = -d + s`` (A3).

    Build it with :func:`robot_model`. With ``x = (q, v)``, ``u_p = tau``:
    ``S = phi_S(x)^T G_S(theta) + b_S(x)`` (kinetic + potential energy, eq.
    (linparS)), ``d = phi_d(x)^T G_d(theta) + b_d(x) = sum_i f_v,i v_i^2``
    (eq. (linpard)), ``s = b_s = v^T tau`` (eq. (linpars), known), stacked as
    ``G = col(G_S, G_d)`` (eq. (calg)).

    Attributes
    ----------
    params : tuple of str
        Names of the unknowns ``theta`` (the user's spelling, groups expanded:
        ``"payload.com"`` gives ``payload.com.x, .y, .z``).
    theta_nominal : ndarray (q,)
        Their URDF values (payload: the ``payload=`` values, default 0), same order.
    G_names : tuple of str
        The entries of ``G`` as monomials of the parameters (e.g. ``payload.mass*payload.com.x^2``).
    E : ndarray (p, q) of int
        Exponents: ``G_k(theta) = prod_j theta_j^E[k, j]``.
    A : ndarray (10 nb, p_S), pi0 : ndarray (10 nb,)
        ``pi(theta) = A G_S(theta) + pi0`` for the stacked standard parameters of the nb moving bodies.
    n, nv, q, p : int
        State size ``2 nv``, joints, unknowns, entries of ``G``.
    states, ports : tuple of str
        Column names for logs (``q_<joint>``, ``qdot_<joint>``; ``tau_<joint>``).
    power_balance : PowerBalance
        The separable power balance, usable by :class:`~powerbalance.PBEP`.
    plant : Plant
        ``x' = f(x, theta) + g(x, theta) tau`` by Pinocchio's ABA with the
        theta-dependent inertias (eq. (sys)); output ``y_p = v``.
    pinocchio_model : pinocchio.Model
        The robot's model as loaded (URDF inertias and damping, without the payload).
    """

    def __init__(self, model, name, *, unknown=None, payload=None, payload_frame=None, friction=None):
        import pinocchio as pin

        self._pin = pin
        self.name = name
        self._model = self.pinocchio_model = model
        self.nv = model.nv
        self.n = 2 * self.nv
        self.nb = model.njoints - 1
        self.joint_names = tuple(model.names[j] for j in range(1, model.njoints))
        self.link_names = tuple(self._link_name(j) for j in range(1, model.njoints))
        self.states = tuple(f"q_{j}" for j in self.joint_names) + tuple(f"qdot_{j}" for j in self.joint_names)
        self.ports = tuple(f"tau_{j}" for j in self.joint_names)
        self.friction_nominal = self._friction(friction)
        self._bodies = [self._link_body(j) for j in range(1, model.njoints)]
        self._payload = self._payload_body(payload, payload_frame)
        self._parse(unknown)
        self._separate()
        self._build_maps()
        self._check_moving_mass()

    # ------------------------------------------------------------------ building
    def _link_name(self, j):
        for f in self._model.frames:
            if f.parentJoint == j and f.type == self._pin.FrameType.BODY:
                return f.name
        return self._model.names[j]

    def _friction(self, friction):
        if friction is None:
            f = np.array(self._model.damping, dtype=float).reshape(-1)
            return f if f.size == self.nv else np.zeros(self.nv)
        if np.ndim(friction) == 0:
            return np.full(self.nv, float(as_vector("friction", friction, 1)[0]))
        return as_vector("friction", friction, self.nv)

    def _link_body(self, j):
        I = self._model.inertias[j]
        return _Body(self.link_names[j - 1], j, I.mass, I.lever, I.inertia)

    def _payload_body(self, payload, frame):
        payload = {} if payload is None else dict(payload)
        bad = set(payload) - {"mass", "com", "inertia"}
        if bad:
            raise RobotModelError(f"payload: expected keys among ['com', 'inertia', 'mass'], got {sorted(bad)}")
        mass = float(as_vector("payload['mass']", payload.get("mass", 0.0), 1)[0])
        com = as_vector("payload['com']", payload.get("com", np.zeros(3)), 3)
        inertia = real_array("payload['inertia']", payload.get("inertia", np.zeros((3, 3))))
        if inertia.shape == (6,):
            a = inertia
            inertia = np.array([[a[0], a[1], a[3]], [a[1], a[2], a[4]], [a[3], a[4], a[5]]])
        if inertia.shape != (3, 3):
            raise RobotModelError(f"payload['inertia']: expected a (3, 3) matrix or the 6 entries "
                                  f"{list(INERTIA_ENTRIES)}, got shape {inertia.shape}")
        joint, R, p = self.nb, None, None
        if frame is not None:
            if not isinstance(frame, str) or not self._model.existFrame(frame):
                raise RobotModelError(f"payload_frame: expected a frame name of the model "
                                      f"({[f.name for f in self._model.frames]}), got {frame!r}")
            fr = self._model.frames[self._model.getFrameId(frame)]
            joint, R, p = fr.parentJoint, np.array(fr.placement.rotation), np.array(fr.placement.translation)
            if joint == 0:
                raise RobotModelError(f"payload_frame: frame {frame!r} is fixed to the base, expected a moving frame")
        body = _Body("payload", joint, mass, com, inertia, R, p)
        body.frame = frame or self._model.names[joint]
        return body

    def _resolve(self, ref):
        """The body of a reference: ``payload``, a joint, a link (body frame), or ``link<k>`` / ``joint<k>``."""
        if ref == "payload":
            return self._payload
        m = self._model
        if ref in self.joint_names:
            return self._bodies[self.joint_names.index(ref)]
        for f in m.frames:
            if f.name == ref and f.type == self._pin.FrameType.BODY and f.parentJoint > 0:
                return self._bodies[f.parentJoint - 1]
        for prefix in ("link", "joint"):
            tail = ref[len(prefix):]
            if ref.startswith(prefix) and tail.isdigit() and 1 <= int(tail) <= self.nb:
                return self._bodies[int(tail) - 1]
        raise RobotModelError(
            f"unknown: {ref!r} is not a body of {self.name!r}; expected 'payload', a joint {list(self.joint_names)}, "
            f"a link {list(self.link_names)} or link<k>/joint<k> with k in 1..{self.nb}")

    def _parse(self, unknown):
        if unknown is None:
            unknown = [f"{lk}.pi" for lk in self.link_names]
        elif isinstance(unknown, str):
            unknown = [unknown]
        names, nominal, kinds = [], [], []
        self._friction_vars = []          # (joint index 0-based, variable index)
        seen = {}
        for item in unknown:
            if not isinstance(item, str):
                raise TypeError(f"unknown: expected parameter names (str), got {type(item).__name__} {item!r}")
            ref, dot, attr = item.partition(".")
            if not dot or attr not in _ATTRS | set(_GROUPS):
                raise RobotModelError(
                    f"unknown: expected '<body>.<attribute>' with attribute one of mass, com, com.x|y|z, inertia, "
                    f"inertia.xx|xy|yy|xz|yz|zz, pi, pi.<{'|'.join(STANDARD_NAMES)}>, friction; got {item!r}")
            body = self._resolve(ref)
            for a in _GROUPS.get(attr, [attr]):
                full = f"{ref}.{a}" if attr in _GROUPS else item
                key = (body.label, body.joint, a)
                if key in seen:
                    raise RobotModelError(f"unknown: {full!r} names the same parameter as {seen[key]!r}")
                seen[key] = full
                k = len(names)
                if a == "friction":
                    if body is self._payload:
                        raise RobotModelError(f"unknown: {item!r}: the payload has no joint friction")
                    self._friction_vars.append((body.joint - 1, k))
                    nominal.append(self.friction_nominal[body.joint - 1])
                else:
                    mode = "standard" if a.startswith("pi.") else "physical"
                    if body.mode not in (None, mode):
                        raise RobotModelError(f"unknown: {full!r} mixes standard (pi.*) and physical parameters "
                                              f"(mass, com, inertia) of body {ref!r}; choose one form per body")
                    body.mode = mode
                    body.vars[a] = k
                    nominal.append(self._nominal_of(body, a))
                names.append(full)
                kinds.append(a)
        if not names:
            raise RobotModelError("unknown: expected at least one parameter name, got an empty list")
        self.params = tuple(names)
        self.q = len(names)
        self.theta_nominal = np.array(nominal, dtype=float)

    def _nominal_of(self, body, a):
        if a == "mass":
            return body.mass
        if a.startswith("com."):
            return body.com[COM_AXES.index(a[4:])]
        if a.startswith("inertia."):
            return body.inertia[INERTIA_ENTRIES.index(a[8:])]
        pi = self._pin.Inertia(body.mass, body.com, _unsym(body.inertia)).toDynamicParameters()
        return float(np.asarray(pi)[STANDARD_NAMES.index(a[3:])])

    def _body_polys(self, body):
        q = self.q
        if body.mode == "standard":
            nom = [self._nominal_of(body, f"pi.{s}") for s in STANDARD_NAMES]
            return [_poly.var(body.vars[f"pi.{s}"], q) if f"pi.{s}" in body.vars else _poly.const(nom[i], q)
                    for i, s in enumerate(STANDARD_NAMES)]

        def val(attr, nominal):
            return _poly.var(body.vars[attr], q) if attr in body.vars else _poly.const(nominal, q)

        m = val("mass", body.mass)
        c = [val(f"com.{a}", body.com[i]) for i, a in enumerate(COM_AXES)]
        Ic = [val(f"inertia.{e}", body.inertia[i]) for i, e in enumerate(INERTIA_ENTRIES)]
        return _poly.standard_from_physical(m, c, Ic, q, body.R, body.p)

    def _separate(self):
        q = self.q
        polys = []
        for b in self._bodies:
            if b.mode is None:   # known body: its URDF parameters exactly
                pi = np.asarray(self._model.inertias[b.joint].toDynamicParameters(), dtype=float)
                polys += [_poly.const(v, q) for v in pi]
            else:
                polys += self._body_polys(b)
        pay = self._payload
        if pay.mode is not None or pay.mass != 0.0 or np.any(pay.inertia != 0.0):
            add = self._body_polys(pay)
            base = 10 * (pay.joint - 1)
            for i in range(10):
                polys[base + i] = _poly.add(polys[base + i], add[i])
        E_S, self.A, self.pi0 = _poly.monomial_split(polys, q)
        E_d = np.zeros((len(self._friction_vars), q), dtype=np.int64)
        for r, (_, k) in enumerate(self._friction_vars):
            E_d[r, k] = 1
        self.p_S, self.p_d = E_S.shape[0], E_d.shape[0]
        self.E = np.vstack([E_S, E_d]).astype(np.int64)
        self.p = self.E.shape[0]
        if self.p < self.q:
            unused = [self.params[j] for j in range(q) if not self.E[:, j].any()]
            raise RobotModelError(f"unknown: the parameter(s) {unused} do not enter the energy or the dissipation "
                                  f"of {self.name!r} (e.g. a massless body's centre of mass); remove them")
        self.G_names = tuple(self._monomial_name(e) for e in self.E)
        self._G, self._G_jac = _monomial_functions(self.E)
        self._fric_known = self.friction_nominal.copy()
        self._fric_idx = np.array([j for j, _ in self._friction_vars], dtype=int)
        self._fric_known[self._fric_idx] = 0.0
        self._fric_var = np.array([k for _, k in self._friction_vars], dtype=int)

    def _monomial_name(self, e):
        parts = [self.params[j] + (f"^{int(p)}" if p > 1 else "") for j, p in enumerate(e) if p]
        return "*".join(parts)

    def _check_moving_mass(self):
        """A joint whose subtree holds no mass or inertia about its axis (a mesh-only or virtual link at the end of
        a chain) makes the mass matrix singular and the forward dynamics undefined: refused, naming it."""
        M = self.mass_matrix(self._pin.neutral(self._model), self.theta_nominal)
        bad = [self.joint_names[k] for k in range(self.nv) if not M[k, k] > 1e-12 * max(1.0, float(np.max(np.diag(M))))]
        if bad:
            raise RobotModelError(f"{self.name}: joint(s) {bad} move no mass or inertia (their links have no <inertial>, "
                             "or its nominal value is 0): the mass matrix is singular and the forward dynamics "
                             "undefined; give the link an <inertial> (or a nominal payload), or lock the joint "
                             f"(lock={bad!r})")

    def _build_maps(self):
        from ..model import Plant, PowerBalance

        self._data = self._model.createData()
        self._key = None
        self._phi = None
        self._at_key = None
        nv, A, pi0 = self.nv, self.A, self.pi0
        kw = {}
        if self.p_S:
            kw.update(phi_S=self._map(lambda phi: A.T @ phi, self.p_S), G_S=lambda th: self.G(th)[: self.p_S])
        kw["b_S"] = self._map(lambda phi: pi0 @ phi, 0)
        if self.p_d:
            idx = self._fric_idx

            def phi_d(x):
                v = np.asarray(x, dtype=float)[nv:]
                return v[idx] ** 2

            kw.update(phi_d=phi_d, G_d=lambda th: self.G(th)[self.p_S:])
        if np.any(self._fric_known != 0.0):
            fk = self._fric_known

            def b_d(x):
                v = np.asarray(x, dtype=float)[nv:]
                return fk @ (v * v)

            kw["b_d"] = b_d

        def b_s(x, u_p, y_p):
            v = np.asarray(x, dtype=float)[nv:]
            u = np.asarray(u_p, dtype=float)
            return v @ u if v.ndim == 1 else np.sum(v * u, axis=0)

        kw["b_s"] = b_s
        self.power_balance = PowerBalance(q=self.q, n=self.n, n_p=nv, theta=self.theta_nominal, **kw)
        self.plant = Plant(self._f, self._g, n=self.n, m=nv, q=self.q, h=lambda x, th: np.asarray(x, float)[nv:],
                           theta=self.theta_nominal, state_names=self.states, param_names=self.params,
                           port_names=self.ports)

    def _map(self, reduce, size):
        """A map of x (or of the transposed columns x (n, N)) built on the energy regressor ``phi_S``."""
        def f(x):
            x = np.asarray(x, dtype=float)
            if x.ndim == 2:
                if x.shape[0] != self.n:
                    raise ValueError(f"x: expected {self.n} rows (columns transposed), got shape {x.shape}")
                return np.stack([reduce(self.energy_regressor(x[:, k])) for k in range(x.shape[1])], axis=-1)
            return reduce(self.energy_regressor(x))
        return f

    # ------------------------------------------------------------------ numerics
    def _split(self, x, name="x"):
        arr = real_array(name, x)
        if arr.shape != (self.n,):
            raise ValueError(f"{name}: expected {self.n} values (q then qdot of the {self.nv} joints of "
                             f"{self.name!r}), got shape {arr.shape}")
        return arr[: self.nv], arr[self.nv:]

    def energy_regressor(self, x) -> np.ndarray:
        """``phi(x)`` with ``T + V = phi(x)^T pi`` for the stacked standard parameters ``pi`` (10 nb,).

        Pinocchio's ``computeKineticEnergyRegressor(q, v) + computePotentialEnergyRegressor(q)``;
        the last value is cached (``phi_S`` and ``b_S`` are evaluated at the same ``x``).
        """
        x = np.asarray(x, dtype=float)
        key = x.tobytes()
        if key == self._key:
            return self._phi
        q, v = self._split(x)
        pin, m, d = self._pin, self._model, self._data
        phi = np.asarray(pin.computeKineticEnergyRegressor(m, d, q, v)).reshape(-1) \
            + np.asarray(pin.computePotentialEnergyRegressor(m, d, q)).reshape(-1)
        self._key, self._phi = key, phi
        return phi

    def energy_rate_regressor(self, x, a) -> np.ndarray:
        """``d phi / dt`` along a motion with accelerations ``a``, exact (10 nb,).

        With the body twist ``(v_i, w_i)`` and its derivative ``(a_i, alpha_i)`` in the
        body frame (Pinocchio's ``data.v``, ``data.a``), ``T_i = m |v|^2 / 2 + mc . (v x w)
        + w^T I_o w / 2`` gives ``dT_i/dt = m v.a + mc . (a x w + v x alpha) + w^T I_o alpha``;
        with ``g_b = R_i^T g``, ``V_i = -m g.p_i - g.(R_i mc)`` gives
        ``dV_i/dt = -m g_b . v + mc . (w x g_b)``.
        """
        q, v = self._split(x)
        acc = as_vector("a", a, self.nv)
        pin, m, d = self._pin, self._model, self._data
        pin.forwardKinematics(m, d, q, v, acc)
        g = np.asarray(m.gravity.linear)
        out = np.empty(10 * self.nb)
        for j in range(1, m.njoints):
            vl, w = np.asarray(d.v[j].linear), np.asarray(d.v[j].angular)
            al, al_w = np.asarray(d.a[j].linear), np.asarray(d.a[j].angular)
            gb = np.asarray(d.oMi[j].rotation).T @ g
            r = out[10 * (j - 1): 10 * j]
            r[0] = vl @ al - gb @ vl
            r[1:4] = np.cross(al, w) + np.cross(vl, al_w) + np.cross(w, gb)
            r[4:] = [w[0] * al_w[0], w[0] * al_w[1] + al_w[0] * w[1], w[1] * al_w[1],
                     w[0] * al_w[2] + al_w[0] * w[2], w[1] * al_w[2] + al_w[1] * w[2], w[2] * al_w[2]]
        self._key = None                  # data was overwritten
        return out

    def G(self, theta) -> np.ndarray:
        """``G(theta) = col(G_S, G_d)`` of eq. (calg): the monomials ``prod_j theta_j^E[k, j]``."""
        return self._G(as_vector("theta", theta, self.q))

    def G_jacobian(self, theta) -> np.ndarray:
        """``dG/dtheta`` (p, q), exact."""
        return self._G_jac(as_vector("theta", theta, self.q))

    @property
    def G_function(self):
        """The compiled ``G`` (numba dispatcher, for the estimators' compiled step)."""
        return self._G

    @property
    def G_jacobian_function(self):
        """The compiled ``dG/dtheta``."""
        return self._G_jac

    def inertial_parameters(self, theta) -> np.ndarray:
        """Stacked standard parameters ``pi(theta) = A G_S(theta) + pi0`` of the moving bodies (10 nb,)."""
        return self.A @ self.G(theta)[: self.p_S] + self.pi0

    def friction(self, theta) -> np.ndarray:
        """Viscous friction coefficients ``f_v`` of the joints at ``theta`` (nv,)."""
        f = self._fric_known.copy()
        if self.p_d:
            th = as_vector("theta", theta, self.q)
            f[self._fric_idx] = th[self._fric_var]
        return f

    def storage(self, x, theta) -> float:
        """``S(x) = phi_S(x)^T G_S(theta) + b_S(x)`` (eq. (linparS)): kinetic + potential energy."""
        return float(self.energy_regressor(x) @ self.inertial_parameters(theta))

    def storage_rate(self, x, a, theta) -> float:
        """``dS/dt`` along a motion through ``x`` with accelerations ``a``, from :meth:`energy_rate_regressor`."""
        return float(self.energy_rate_regressor(x, a) @ self.inertial_parameters(theta))

    def dissipation(self, x, theta) -> float:
        """``d = sum_i f_v,i v_i^2`` (eq. (linpard))."""
        _, v = self._split(x)
        return float(self.friction(theta) @ (v * v))

    def supply(self, x, tau) -> float:
        """``s = v^T tau`` (eq. (linpars), known)."""
        _, v = self._split(x)
        return float(v @ as_vector("tau", tau, self.nv))

    def at(self, theta):
        """``(model, data)``: a Pinocchio model whose inertias and damping are those at ``theta`` (cached)."""
        th = as_vector("theta", theta, self.q)
        key = th.tobytes()
        if key != self._at_key:
            pin = self._pin
            mdl = pin.Model(self._model)
            pi = self.inertial_parameters(th)
            for j in range(1, mdl.njoints):
                mdl.inertias[j] = _inertia(pin, pi[10 * (j - 1): 10 * j])
            mdl.damping = self.friction(th)
            self._at_model, self._at_data, self._at_key = mdl, mdl.createData(), key
        return self._at_model, self._at_data

    def forward_dynamics(self, x, tau, theta) -> np.ndarray:
        """``x' = (v, ABA(q, v, tau - f_v v))`` at ``theta`` (eq. (sys))."""
        q, v = self._split(x)
        mdl, dat = self.at(theta)
        acc = self._pin.aba(mdl, dat, q, v, as_vector("tau", tau, self.nv) - mdl.damping * v)
        return np.concatenate([v, acc])

    def inverse_dynamics(self, x, a, theta) -> np.ndarray:
        """``tau = RNEA(q, v, a) + f_v v`` at ``theta``: the torque that produces accelerations ``a``."""
        q, v = self._split(x)
        mdl, dat = self.at(theta)
        return np.asarray(self._pin.rnea(mdl, dat, q, v, as_vector("a", a, self.nv))) + mdl.damping * v

    def mass_matrix(self, q, theta) -> np.ndarray:
        """``M(q, theta)`` (CRBA, symmetrised)."""
        mdl, dat = self.at(theta)
        M = np.array(self._pin.crba(mdl, dat, as_vector("q", q, self.nv)))
        return np.triu(M) + np.triu(M, 1).T

    def _f(self, x, theta):
        return self.forward_dynamics(x, np.zeros(self.nv), theta)

    def _g(self, x, theta):
        q, _ = self._split(x)
        mdl, dat = self.at(theta)
        Mi = np.array(self._pin.computeMinverse(mdl, dat, q))
        Mi = np.triu(Mi) + np.triu(Mi, 1).T
        return np.vstack([np.zeros((self.nv, self.nv)), Mi])

    def __repr__(self):
        return (f"RobotModel({self.name!r}, nv={self.nv}, q={self.q} unknowns {list(self.params)[:4]}"
                f"{'...' if self.q > 4 else ''}, p={self.p})")


def _unsym(a):
    return np.array([[a[0], a[1], a[3]], [a[1], a[2], a[4]], [a[3], a[4], a[5]]])


def robot_model(urdf_or_pinocchio_model, unknown=None, *, payload=None, payload_frame=None, friction=None,
                lock=None) -> RobotModel:
    """A serial robot with unknown inertial parameters as a separable power balance ``dS/dt = -d + s`` (A3).

    ``S = T + V`` (kinetic + potential energy, linear in the standard
    inertial parameters through Pinocchio's energy regressors),
    ``d = sum_i f_v,i qdot_i^2``, ``s = qdot^T tau``; the unknowns' nonlinear
    parameterisation is carried by ``G(theta)`` (eq. (calg)).

    Parameters
    ----------
    urdf_or_pinocchio_model : pinocchio.Model, path, URDF text, or a shipped name
        ``"ur5"``, ``"ur3"``, ``"ur10"``, ``"panda"`` (example-robot-data; the
        Panda's fingers locked) or ``"two_link"`` (the arm of
        :mod:`powerbalance.examples.manipulator`). Fixed base; 1-DOF revolute or
        prismatic joints only (others raise :class:`UnsupportedJointError`).
    unknown : sequence of str, optional
        ``"<body>.<attribute>"``: body ``payload``, a joint or link name, or
        ``link<k>`` / ``joint<k>`` (k-th moving body, 1-based); attribute
        ``mass``, ``com`` (or ``com.x`` ...; the centre of mass in the body
        frame), ``inertia`` (or ``inertia.xx`` ...; about the centre of mass),
        ``pi`` (or ``pi.m``, ``pi.mc_x``, ..., ``pi.Izz``: standard parameters,
        linear) or ``friction`` (joints). Default: every standard parameter of
        every moving body (``<link>.pi.*``, linear ``G = theta``).
    payload : dict, optional
        Nominal payload ``{"mass", "com" (3,), "inertia" (3, 3) about its centre of mass}``, default 0,
        rigidly attached to ``payload_frame``.
    payload_frame : str, optional
        Frame in which the payload's ``com``/``inertia`` are given; default the last joint's frame.
    friction : float or array_like (nv,), optional
        Nominal viscous friction; default the URDF damping.
    lock : sequence of str, optional
        Joints to freeze at neutral (default: the shipped robot's, e.g. the Panda's fingers).

    Returns
    -------
    RobotModel

    Examples
    --------
    >>> import powerbalance as pb                                                  # doctest: +SKIP
    >>> ur5 = pb.robot_model("ur5", unknown=["payload.mass", "payload.com"],
    ...                      payload={"mass": 1.5, "com": [0.0, 0.05, 0.1]})       # doctest: +SKIP
    >>> ur5.params                                                                 # doctest: +SKIP
    ('payload.mass', 'payload.com.x', 'payload.com.y', 'payload.com.z')
    """
    model, name = load_pinocchio_model(urdf_or_pinocchio_model, lock=lock)
    return RobotModel(model, name, unknown=unknown, payload=payload, payload_frame=payload_frame,
                      friction=friction)


def _inertia(pin, pi) -> object:
    """``pin.Inertia`` of the dynamic parameters ``pi = (m, m c, I_o)``; a massless body (a mesh-only or virtual
    link: ``m = 0``, for which ``FromDynamicParameters`` divides by the mass) has no lever and ``I = I_o``."""
    if pi[0] != 0.0:
        return pin.Inertia.FromDynamicParameters(pi)
    I = np.array([[pi[4], pi[5], pi[7]], [pi[5], pi[6], pi[8]], [pi[7], pi[8], pi[9]]])
    return pin.Inertia(0.0, np.zeros(3), I)
