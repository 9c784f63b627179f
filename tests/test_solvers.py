"""simulate(..., solver=...): the scipy, compiled and automatic solvers behind one interface (powerbalance.solvers)."""

import json

import numpy as np
import pytest

import powerbalance as pb
from powerbalance.compiled import warm
from powerbalance.examples import circuit, integral
from powerbalance.solvers import AutoSolver, CompiledSolver, Problem, ScipySolver, Solver, auto

_ARRAYS = ("t", "x", "u", "theta_hat", "theta_used", "y", "omega")


def _same(a, b):
    for key in _ARRAYS:
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key), err_msg=key)
    assert (a.status, a.nfev, a.engine) == (b.status, b.nfev, b.engine)


@pytest.mark.parametrize("solver, engine, options", [
    (ScipySolver(method="Radau", rtol=1e-8), "scipy", dict(method="Radau", rtol=1e-8)),
    (ScipySolver(), "scipy", {}),
    (CompiledSolver(rtol=1e-7, method="rodas4"), "fast", dict(rtol=1e-7, method="rodas4")),
    (CompiledSolver(dt=2e-3), "fast", dict(dt=2e-3)),
])
def test_a_solver_object_runs_exactly_what_the_engine_name_and_options_run(solver, engine, options):
    by_object = circuit.simulate("gd", t_final=1.0, n_points=51, solver=solver, stall=None)
    by_name = circuit.simulate("gd", t_final=1.0, n_points=51, engine=engine, stall=None, **options)
    _same(by_object, by_name)
    assert by_object.settings["engine"] == solver.name
    assert by_object.settings["solver"] == repr(solver)
    json.dumps(by_object.settings["solver"])


def test_pb_simulate_takes_a_solver_and_attaches_the_stall_report():
    reg = integral.pbep()
    est = pb.GDEstimator(G=integral.G, **integral.GD)
    kw = dict(theta=integral.THETA, x0=[0.0], t_final=1.0, sources=[integral.E_LOAD], n_points=21)
    for solver in (ScipySolver(), CompiledSolver(), "scipy", "fast"):
        res = pb.simulate(integral.plant, reg, est, integral.controller("pi"), solver=solver, **kw)
        assert res.success and res.stall is not None
        assert res.settings["engine"] == (solver if isinstance(solver, str) else solver.name)


@pytest.mark.parametrize("make, exc, match", [
    (lambda: ScipySolver(method="RK45"), ValueError, "method: 'RK45' is explicit"),
    (lambda: ScipySolver(method="Euler"), ValueError, "method: expected one of 'LSODA', 'Radau', 'BDF'"),
    (lambda: ScipySolver(method=3), TypeError, "method: expected one of .* or a scipy OdeSolver subclass, got int"),
    (lambda: ScipySolver(rtol=1e-20), ValueError, "rtol: expected a value >= "),
    (lambda: ScipySolver(atol=-1.0), ValueError, "atol"),
    (lambda: ScipySolver(max_step=0.0), ValueError, "max_step"),
    (lambda: ScipySolver(max_nfev=0), ValueError, "max_nfev"),
    (lambda: CompiledSolver(method="LSODA"), ValueError, r"method: expected one of \['rodas4', 'rodas5p', "),
    (lambda: CompiledSolver(scheme="mixed"), ValueError, "scheme: expected 'auto', 'partitioned' or 'block'"),
    (lambda: CompiledSolver(dt=-1.0), ValueError, "dt"),
    (lambda: CompiledSolver(max_steps=0), ValueError, "max_steps"),
    (lambda: CompiledSolver(first_step=np.nan), ValueError, "first_step"),
    (lambda: CompiledSolver(corr_tol="x"), (TypeError, ValueError), "corr_tol"),
    (lambda: AutoSolver(scipy=CompiledSolver()), TypeError, "scipy: expected a ScipySolver, got CompiledSolver"),
    (lambda: AutoSolver(compiled=ScipySolver()), TypeError, "compiled: expected a CompiledSolver, got ScipySolver"),
])
def test_a_bad_option_fails_when_the_solver_is_made(make, exc, match):
    with pytest.raises(exc, match=match):
        make()


@pytest.mark.parametrize("kwargs, exc, match", [
    (dict(solver=ScipySolver(), method="Radau"), ValueError, r"method: options of the solver, and a solver is given"),
    (dict(solver=ScipySolver(), engine="scipy"), ValueError, r"engine: options of the solver"),
    (dict(solver=CompiledSolver(), rtol=1e-6, dt=1e-3), ValueError, r"rtol, dt: options of the solver"),
    (dict(solver=42), TypeError, r"solver: expected a powerbalance.solvers.Solver .* got int"),
    (dict(solver="numba"), ValueError, r"engine: expected 'auto', 'scipy' or 'fast', got 'numba'"),
    (dict(engine="auto", method="Radau", dt=1e-3), ValueError, r"method \(scipy's\) and dt \(the compiled solver's\)"),
    (dict(engine="scipy", corr_tol=0.1), ValueError, r"corr_tol: options of engine='fast' only"),
    (dict(engine="fast", max_nfev=10), ValueError, r"allow_explicit, max_nfev: options of engine='scipy' only"),
    (dict(solver=CompiledSolver(), x_bound=100.0), ValueError, r"x_bound: options of engine='scipy' only"),
    (dict(gama=1.0), TypeError, r"unexpected keyword argument\(s\): gama"),
])
def test_conflicting_or_unknown_solver_options_are_named(kwargs, exc, match):
    reg = integral.pbep()
    est = pb.GDEstimator(G=integral.G, **integral.GD)
    with pytest.raises(exc, match=match):
        pb.simulate(integral.plant, reg, est, integral.controller("pi"), theta=integral.THETA, x0=[0.0],
                    t_final=0.5, sources=[integral.E_LOAD], **kwargs)


def test_solvers_compare_by_their_options_and_say_them_in_repr():
    assert ScipySolver(method="Radau") == ScipySolver(method="Radau") != ScipySolver()
    assert CompiledSolver(dt=1e-3) != ScipySolver()
    assert repr(CompiledSolver(dt=1e-3)).startswith("CompiledSolver(method=None, rtol=None, atol=None, dt=0.001")
    assert "ScipySolver(method='BDF'" in repr(AutoSolver(scipy=ScipySolver(method="BDF")))
    assert isinstance(AutoSolver(), Solver) and len({ScipySolver(), ScipySolver()}) == 1


def test_the_compiled_methods_are_the_engines():
    from powerbalance.compiled.tableaus import _METHODS
    from powerbalance.solvers.compiled import COMPILED_METHODS

    assert sorted(COMPILED_METHODS) == sorted(_METHODS)


def _fresh_loop_state(monkeypatch, tmp_path):
    """This process forgets which loops it compiled or ran on scipy; markers go to an empty directory; the
    default engine is the users' (the test suite's conftest makes it scipy)."""
    monkeypatch.delenv("POWERBALANCE_ENGINE", raising=False)
    monkeypatch.setattr(warm, "_MODELS", set())
    monkeypatch.setattr(warm, "_KEYS", {})
    monkeypatch.setattr(auto, "_SCIPY_SECONDS", {})
    monkeypatch.setattr(auto, "_REFUSED", {})
    monkeypatch.setattr(auto, "_COMPILE_SECONDS", [4.0])
    monkeypatch.setattr(warm, "cache_root", lambda: str(tmp_path))


def test_auto_runs_a_new_loop_on_scipy_until_that_took_as_long_as_a_compilation(monkeypatch, tmp_path):
    circuit.simulate("lsd", t_final=0.1, engine="fast", stall=None)      # the driver is ready in this process
    _fresh_loop_state(monkeypatch, tmp_path)
    first = circuit.simulate("lsd", t_final=0.5, stall=None)
    assert first.settings["engine"] == "scipy" and first.settings["engine_requested"] == "auto"
    assert "not compiled on this machine yet (~4 s" in first.settings["engine_reason"]
    assert "(0 s so far)" in first.settings["engine_reason"]
    (key, spent), = auto._SCIPY_SECONDS.items()
    assert 0.0 < spent < 4.0                                             # the run's time is on the loop's account
    second = circuit.simulate("lsd", t_final=0.5, stall=None)
    assert second.settings["engine"] == "scipy" and auto._SCIPY_SECONDS[key] > spent
    monkeypatch.setattr(auto, "_COMPILE_SECONDS", [auto._SCIPY_SECONDS[key]])   # a compilation as cheap as that
    third = circuit.simulate("lsd", t_final=0.5, stall=None)
    assert third.settings["engine"] == "fast"
    assert "as long as compiling its model" in third.settings["engine_reason"]
    markers = list(tmp_path.glob("model-*.ok"))
    assert len(markers) == 1                                              # a later process knows it
    monkeypatch.setattr(warm, "_MODELS", set())                          # as a new process would
    monkeypatch.setattr(auto, "_SCIPY_SECONDS", {})
    fourth = circuit.simulate("lsd", t_final=0.5, stall=None)
    assert fourth.settings["engine"] == "fast" and fourth.settings["engine_reason"] == "the compiled driver is ready"
    _same(third, fourth)
    np.testing.assert_allclose(first.theta_hat[-1], third.theta_hat[-1], rtol=0, atol=1e-5)


def test_a_compilation_measured_in_the_process_sets_the_expected_cost(monkeypatch, tmp_path):
    circuit.simulate("lsd", t_final=0.1, engine="fast", stall=None)
    _fresh_loop_state(monkeypatch, tmp_path)
    monkeypatch.setattr(auto, "_COMPILE_SECONDS", [0.0])                 # compile at the first run
    monkeypatch.setattr(auto, "_BUILD_COMPILED", -1.0)                   # count this (cached) build as one
    r = circuit.simulate("lsd", t_final=0.2, stall=None)
    assert r.settings["engine"] == "fast"
    assert auto._COMPILE_SECONDS[0] == r.settings["build_seconds"]


def test_the_loop_key_follows_the_code_not_the_objects():
    est = pb.GDEstimator(G=integral.G, **integral.GD)
    k1 = warm.loop_key(integral.plant, integral.pbep(), est, integral.controller("pi"), [integral.E_LOAD])
    k2 = warm.loop_key(integral.plant, integral.pbep(lam=3.0), pb.GDEstimator(G=integral.G, **integral.GD),
                       integral.controller("pi"), [2.0])
    assert k1 == k2                                         # new objects, same code and sizes: the same model
    k3 = warm.loop_key(integral.plant, integral.pbep(), est, integral.controller("static"), [integral.E_LOAD])
    assert k3 != k1                                         # another controller function: another model
    lsd = pb.LSDEstimator(G=integral.G, T=np.eye(2), P=np.eye(2), f0=1e4, gamma=50.0, theta0=[1.0, 2.0])
    assert warm.loop_key(integral.plant, integral.pbep(), lsd, integral.controller("pi"), [1.5]) != k1


def test_auto_sends_what_the_compiled_engine_cannot_run_to_scipy_without_trying():
    open_loop = pb.multisine(2.0, band=(0.5, 2.0), amplitude=1.0)
    problem = Problem(integral.plant, integral.pbep(), pb.GDEstimator(G=integral.G, **integral.GD), open_loop,
                      theta=integral.THETA, x0=[0.0], t_final=1.0, sources=[integral.E_LOAD])
    solver, why = AutoSolver().choose(problem)
    assert isinstance(solver, ScipySolver)
    assert why.startswith("the compiled engine cannot run this loop: controller: an input of type")
    noisy = Problem(**{**problem.__dict__, "controller": integral.controller("pi"), "x_bound": 10.0})
    solver, why = AutoSolver().choose(noisy)
    assert isinstance(solver, ScipySolver) and why == "option 'x_bound' is the scipy engine's"
    assert CompiledSolver().refusal(noisy) == "x_bound: options of the scipy solver only"


def test_the_same_engine_options_give_the_same_solver_object_and_bad_ones_still_fail():
    from powerbalance.solvers import solver_for

    assert solver_for("scipy", rtol=1e-8) is solver_for("scipy", rtol=1e-8)
    assert solver_for("scipy", rtol=1e-8) is not solver_for("scipy", rtol=1e-7)
    assert solver_for("auto") is solver_for("auto") and isinstance(solver_for("auto"), AutoSolver)
    assert solver_for("scipy", max_nfev=1) != solver_for("scipy", max_nfev=2)
    with pytest.raises(TypeError, match="max_nfev"):
        solver_for("scipy", max_nfev=True)          # True == 1, but not an integer: the memo keys on the type
    with pytest.raises(ValueError, match="rtol"):
        solver_for("scipy", rtol=np.array([1e-8, 1e-9]))   # unhashable: checked (and refused) without the memo
