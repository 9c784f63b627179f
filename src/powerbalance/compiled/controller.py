"""The controller's part of the generated model: ``theta_used``, ``u`` and, for a dynamic controller, ``xc'``.

A static certainty-equivalent controller (Proposition 3) gives
``th_used = recover(est)`` and ``u = beta(x, th_used, t)`` or ``u = law(t, x, th_used)``,
each called in the form the user gave it (``controller.form``); a
:class:`~powerbalance.control.DynamicController` (remark P1) gives
``u = h_c(t, x, xc, th_used)`` and the rows ``xc' = f_c(t, x, xc, th_used)``.
The controller states are smooth states of the Rosenbrock block: the model
lays them out right after the plant's, ``y = [x, xc, z, estimate]``, and the
driver treats the ``n + n_c`` rows as it treats plant rows (core columns of
the Jacobian by finite differences; neither row set depends on the filter
states, so the block structure of the G+D iteration matrix holds).
"""

from __future__ import annotations

import numpy as np

from ..control import DynamicController
from .codegen import _as_dispatcher, _Codegen, _probe, _probes
from .status import FastCompileError


def controller_key(controller) -> tuple:
    """The user functions and sizes that identify the controller's generated code (a cache key)."""
    if isinstance(controller, DynamicController):
        return ("dynamic", controller.f_c, controller.h_c, controller.n_c, controller.recover)
    return ("static", controller.function, controller.form, controller.recover)


class _ControllerCode:
    """Probes of the controller's functions at the initial point and the generated code that calls them.

    Parameters
    ----------
    controller : CertaintyEquivalentController or DynamicController
    m : int
        Number of controls (the plant's).
    x0 : ndarray (n,)
    est0 : ndarray
        The estimator's output at the start.

    Attributes
    ----------
    n_c : int
        Number of controller states (0 for a static controller).
    xc0 : ndarray (n_c,)
    th_used0, u0 : ndarray
        ``theta_used`` and ``u`` at the start.
    args : str
        The controller's arguments in the generated functions: ``"x, xc, est"`` or ``"x, est"``.

    Every function is compiled (with reference counting) by its probe here,
    before the model that calls it is compiled (see :meth:`_Codegen.compile`).
    """

    def __init__(self, controller, m: int, x0: np.ndarray, est0: np.ndarray):
        self.dynamic = isinstance(controller, DynamicController)
        self.n_c = controller.n_c if self.dynamic else 0
        self.xc0 = np.asarray(controller.xc0, dtype=float).copy() if self.dynamic else np.zeros(0)
        self.args = "x, xc, est" if self.dynamic else "x, est"
        self.m = m
        self.x0 = x0
        self.recover = None
        if controller.recover is not None:
            self.recover = _as_dispatcher("recover", controller.recover)
            self.r0 = _probe("recover", self.recover, (est0.copy(),))
            self.th_used0 = np.asarray(self.r0, dtype=float).ravel()
            self.rec_probes = _probes((est0.copy(),))
        else:
            self.th_used0 = est0.copy()
        self.n_est = est0.size
        if self.dynamic:
            self.law_name, self.law_call = "h_c", "t, x, xc, th_used"
            self.law = _as_dispatcher("h_c", controller.h_c)
            largs = (0.0, x0.copy(), self.xc0.copy(), self.th_used0.copy())
            self.f_c = _as_dispatcher("f_c", controller.f_c)
            self.dxc0 = _probe("f_c", self.f_c, largs)
            if self.dxc0.size != self.n_c:
                raise FastCompileError(f"engine='fast': f_c returned shape {self.dxc0.shape}; expected "
                                       f"({self.n_c},) (n_c)")
            self.dxc_shape = self.dxc0 if self.dxc0.ndim <= 1 else self.dxc0.reshape(self.n_c)
            self.fc_probes = _probes(largs)
        elif controller.form == "law":
            self.law_name, self.law_call = "law", "t, x, th_used"
            self.law = _as_dispatcher("law", controller.law)
            largs = (0.0, x0.copy(), self.th_used0.copy())
        else:
            self.law_name, self.law_call = "beta", "x, th_used, t"
            self.law = _as_dispatcher("beta", controller.beta)
            largs = (x0.copy(), self.th_used0.copy(), 0.0)
        u0 = _probe(self.law_name, self.law, largs)
        if u0.size != m:
            raise FastCompileError(f"engine='fast': {self.law_name} returned shape {u0.shape}; expected ({m},)")
        self.u0_shape = u0 if u0.ndim <= 1 else u0.reshape(m)
        self.law_probes = _probes(largs)
        self.u0 = np.asarray(u0, dtype=float).reshape(m)

    def emit_control(self, cg: _Codegen):
        """``th_used = recover(est)`` (or a copy of ``est``) and ``u = beta(...)`` / ``law(...)`` / ``h_c(...)``."""
        if self.recover is not None:
            cg.value("_r", "recover", self.recover, "est", self.rec_probes, self.r0)
            cg.copy("th_used", 0, "_r", self.r0 if self.r0.ndim <= 1 else self.r0.ravel())
        else:
            cg.emit(f"for _i in range({self.n_est}):")
            cg.emit("th_used[_i] = est[_i]", 2)
        cg.value("_b", self.law_name, self.law, self.law_call, self.law_probes, self.u0_shape)
        cg.copy("u", 0, "_b", self.u0_shape)

    def emit_field(self, cg: _Codegen, n: int):
        """``dx[n + i] = f_c(t, x, xc, th_used)[i]`` (nothing for a static controller)."""
        if self.dynamic:
            cg.value("_fc", "f_c", self.f_c, self.law_call, self.fc_probes, self.dxc_shape)
            cg.copy("dx", n, "_fc", self.dxc_shape)

    def time_invariant(self, sources) -> bool:
        """Whether the controller's functions (and compiled ``sources``) take the same value at a few
        unrelated times.

        Used only to skip the time column of the Jacobian (``d/dt`` of the model's
        rows is then taken as zero); a model whose explicit time dependence escapes
        this probe keeps full accuracy, the step control just works a little harder.
        """
        x0, th0, xc0 = self.x0, self.th_used0, self.xc0
        if self.dynamic:
            calls = [lambda t, fn=fn: fn(t, x0.copy(), xc0.copy(), th0.copy()) for fn in (self.law, self.f_c)]
        elif self.law_name == "law":
            calls = [lambda t: self.law(t, x0.copy(), th0.copy())]
        else:
            calls = [lambda t: self.law(x0.copy(), th0.copy(), t)]
        if sources is not None:
            calls.append(sources)
        times = (0.0, 0.3183098861837907, 1.7071067811865475, 7.38905609893065, 23.140692632779267)
        try:
            for call in calls:
                ref = np.asarray(call(times[0]), dtype=float)
                if not all(np.array_equal(np.asarray(call(t), dtype=float), ref) for t in times[1:]):
                    return False
        except Exception:
            return False
        return True
