"""Real robots (issue 13): power balance of URDF robots against Pinocchio as the oracle, payload identification."""

from __future__ import annotations

import numpy as np
import pytest

pin = pytest.importorskip("pinocchio", reason="powerbalance.robots needs Pinocchio (pip install pin)")

import powerbalance as pb
from powerbalance.robots import (
    RobotModelError,
    UnsupportedJointError,
    URDFNotFoundError,
    computed_torque,
    robots_dir,
    simulate,
    sinusoid_reference,
)

needs_erd = pytest.mark.skipif(robots_dir() is None, reason="example-robot-data URDFs not installed")
PAYLOAD = {"mass": 1.5, "com": [0.02, -0.03, 0.08]}
TRUTH = np.array([1.5, 0.02, -0.03, 0.08])


def trajectory(nv, t, seed=0):
    """Smooth sinusoidal q(t), q'(t), q''(t) (analytic), two harmonics per joint."""
    rng = np.random.default_rng(seed)
    a = rng.uniform(0.2, 0.8, (nv, 2))
    w = rng.uniform(0.5, 3.0, (nv, 2))
    p = rng.uniform(0, 2 * np.pi, (nv, 2))
    q0 = rng.uniform(-1, 1, nv)
    arg = w[None] * t[:, None, None] + p[None]
    q = q0 + (a * np.sin(arg)).sum(-1)
    v = (a * w * np.cos(arg)).sum(-1)
    acc = -(a * w * w * np.sin(arg)).sum(-1)
    return q, v, acc


def oracle(robot_name, payload=None):
    """An independent Pinocchio model: the URDF with the payload's inertia added to the last body."""
    model, _ = pb.robots.load_pinocchio_model(robot_name)
    if payload is not None:
        j = model.njoints - 1
        model.inertias[j] = model.inertias[j] + pin.Inertia(payload["mass"], np.asarray(payload["com"], float),
                                                            np.zeros((3, 3)))
    return model, model.createData()


ROBOTS = [pytest.param("ur5", marks=needs_erd), pytest.param("panda", marks=needs_erd), "two_link"]


@pytest.mark.parametrize("name", ROBOTS)
@pytest.mark.parametrize("unknown", [None, ["payload.mass", "payload.com"]], ids=["all-standard", "payload"])
def test_storage_and_power_balance_against_pinocchio(name, unknown):
    """phi_S^T G equals Pinocchio's T + V to 1e-12 (relative) along a 10 s trajectory, and the power balance
    residual dS/dt + d - s, with dS/dt from the exact regressor rate and s = qdot^T tau, tau = RNEA + f qdot,
    is at rounding level."""
    payload = PAYLOAD if unknown else None
    robot = pb.robot_model(name, unknown, payload=payload, friction=0.3)
    model, data = oracle(name, payload)
    t = np.linspace(0.0, 10.0, 201)
    q, v, a = trajectory(robot.nv, t)
    th = robot.theta_nominal
    worst_S = worst_pb = 0.0
    for k in range(t.size):
        x = np.concatenate([q[k], v[k]])
        T = pin.computeKineticEnergy(model, data, q[k], v[k])
        V = pin.computePotentialEnergy(model, data, q[k])
        S = robot.storage(x, th)
        worst_S = max(worst_S, abs(S - (T + V)) / (abs(T) + abs(V)))
        tau = pin.rnea(model, data, q[k], v[k], a[k]) + 0.3 * v[k]
        s, d = robot.supply(x, tau), robot.dissipation(x, th)
        res = robot.storage_rate(x, a[k], th) + d - s
        worst_pb = max(worst_pb, abs(res) / (abs(s) + abs(d) + 1.0))
    assert worst_S <= 1e-12, worst_S
    assert worst_pb <= 1e-11, worst_pb


@needs_erd
def test_storage_rate_matches_finite_differences_of_pinocchio_regressor():
    robot = pb.robot_model("ur5", ["payload.mass", "payload.com"], payload=PAYLOAD)
    h, t0 = 1e-3, 1.3
    ts = t0 + h * np.arange(-2, 3)
    q, v, a = trajectory(6, ts)
    S = [robot.storage(np.concatenate([q[k], v[k]]), TRUTH) for k in range(5)]
    fd = (S[0] - 8 * S[1] + 8 * S[3] - S[4]) / (12 * h)
    exact = robot.storage_rate(np.concatenate([q[2], v[2]]), a[2], TRUTH)
    assert abs(fd - exact) <= 1e-8 * max(1.0, abs(exact))


def test_two_link_agrees_with_symbolic_euler_lagrange():
    """The Pinocchio two-link arm equals the symbolic model of examples/manipulator.py to rounding."""
    from powerbalance.examples import manipulator as man

    el = man.symbolic_model(numba=False)
    robot = pb.robot_model("two_link", ["payload.mass", "payload.com.x"], payload={"mass": 0.8, "com": [0.35, 0, 0]})
    assert robot.G_names == ("payload.mass", "payload.mass*payload.com.x", "payload.mass*payload.com.x^2")
    assert [str(g) for g in el.separation.G] == ["m_p", "m_p*r", "m_p*r**2"]
    th = man.THETA
    plant = el.plant()
    pbal = el.power_balance()
    rng = np.random.default_rng(1)
    offsets = []
    for _ in range(20):
        x, u = rng.uniform(-2, 2, 4), rng.uniform(-3, 3, 2)
        f_el, f_pin = plant.dynamics(0.0, x, u, th), robot.plant.dynamics(0.0, x, u, th)
        assert np.allclose(f_pin, f_el, rtol=1e-12, atol=1e-12)
        assert np.allclose(robot.G(th), np.asarray(pbal.G(th))[-3:], rtol=1e-14)
        offsets.append(pbal.evaluate(x, u, np.zeros(2), th)["storage"] - robot.storage(x, th))
    # the example's potential has its zero below the lowest point: a constant sum m_i g (L_i + c_i)
    g, m, l = man.GRAVITY, man.M_LINK, man.L_LINK
    const = m * g * (l / 2) + m * g * (l + l / 2) + th[0] * g * (l + th[1])
    assert np.allclose(offsets, const, rtol=1e-12, atol=1e-12)


@needs_erd
def test_params_nominal_and_sizes():
    ur5 = pb.robot_model("ur5")
    assert ur5.q == ur5.p == 60 and ur5.params[0] == "shoulder_link.pi.m"
    pi = np.concatenate([ur5.pinocchio_model.inertias[j].toDynamicParameters() for j in range(1, 7)])
    assert np.array_equal(ur5.theta_nominal, pi)
    panda = pb.robot_model("panda")
    assert panda.nv == 7 and panda.q == 70
    r = pb.robot_model("ur5", ["link3.mass", "elbow_joint.friction", "wrist_3_link.com"], friction=0.2)
    assert r.params == ("link3.mass", "elbow_joint.friction", "wrist_3_link.com.x", "wrist_3_link.com.y",
                        "wrist_3_link.com.z")
    assert r.theta_nominal[0] == r.pinocchio_model.inertias[3].mass and r.theta_nominal[1] == 0.2
    assert r.p_d == 1 and r.G_names[-1] == "elbow_joint.friction"
    x = np.random.default_rng(0).normal(size=12)
    assert r.dissipation(x, r.theta_nominal) == pytest.approx(0.2 * np.sum(x[6:] ** 2))


@needs_erd
def test_a4_payload_selection_is_monotone():
    ur5 = pb.robot_model("ur5", ["payload.mass", "payload.com"], payload=PAYLOAD)
    box = {"payload.mass": (0.5, 3.0), "payload.com.x": (-0.1, 0.1), "payload.com.y": (-0.1, 0.1),
           "payload.com.z": (-0.1, 0.2)}
    a4 = ur5.a4(box)
    T, P, rho = a4["T"], a4["P"], a4["rho"]
    assert T.shape == (4, 10) and rho > 0.4
    rng = np.random.default_rng(2)
    lo, hi = np.array([box[k] for k in ur5.params]).T
    for _ in range(200):
        a, b = rng.uniform(lo, hi), rng.uniform(lo, hi)
        assert (a - b) @ P @ (T @ (ur5.G(a) - ur5.G(b))) >= (rho - 1e-12) * (a - b) @ (a - b)
    res = pb.check_monotone(ur5.G, [box[k] for k in ur5.params], T=T, P=P, jacobian=ur5.G_jacobian, n_samples=64)
    assert res.ok and res.rho <= rho + 1e-9


@pytest.fixture(scope="module")
def ur5_run():
    """UR5 with a payload (q = 4 unknowns) under computed torque (model without the true payload), RK4 1 kHz, 5 s."""
    ur5 = pb.robot_model("ur5", ["payload.mass", "payload.com"], payload=PAYLOAD, friction=0.1)
    q0 = np.array([0.0, -1.2, 1.4, -1.0, -1.3, 0.3])
    amp = np.array([[0.6, 0.2], [0.4, 0.15], [0.5, 0.2], [0.7, 0.3], [0.8, 0.3], [1.0, 0.4]])
    w = np.array([[1.1, 3.7], [1.7, 4.3], [2.3, 5.9], [2.9, 6.7], [3.1, 7.3], [3.7, 8.9]])
    ref = sinusoid_reference(q0, amp, w)
    ctrl = computed_torque(ur5, ref, [0.5, 0.0, 0.0, 0.05], kp=100.0, kd=20.0)
    qd, vd, _ = ref(0.0)
    t, X, U = simulate(ur5, ctrl, np.concatenate([qd, vd]), 5.0, dt=1e-3, theta=TRUTH)
    return ur5, ctrl, t, X, U


@needs_erd
def test_payload_offline_identification(ur5_run):
    ur5, _, t, X, U = ur5_run
    res = ur5.identify(ur5.log(t, X, U))
    assert list(res.theta.index) == list(ur5.params)
    err = np.abs(res.theta.values - TRUTH) / np.abs(TRUTH)
    assert np.all(err <= 0.01), dict(zip(ur5.params, err))
    direct = pb.identify(ur5, ur5.log(t, X, U), method="ls")       # the robot model itself is accepted
    np.testing.assert_array_equal(direct.theta.values, res.theta.values)


@needs_erd
def test_payload_online_lsd(ur5_run):
    ur5, _, t, X, U = ur5_run
    reg = ur5.pbep(10.0).sampled()
    est = ur5.lsd_estimator(theta0=[0.5, 0.0, 0.0, 0.05], f0=1e6, gamma=20.0)
    reg.start(X[0], U[0], X[0, 6:])
    ok_since = None
    for k in range(1, t.size):
        Y, Om = reg.step(1e-3, X[k], U[k], X[k, 6:])
        th = est.update(float(Y[0]), np.ascontiguousarray(Om[:, 0]), 1e-3)
        ok = np.all(np.abs(th - TRUTH) <= 0.01 * np.abs(TRUTH))
        ok_since = (t[k] if ok_since is None else ok_since) if ok else None
    assert ok_since is not None and ok_since <= 5.0


@needs_erd
def test_loop_step_is_resolved(ur5_run):
    """RK4 at 1 kHz: the measured spectral radius of the closed loop times dt is far below RK4's limit."""
    from powerbalance.robots import closed_loop_stiffness

    ur5, ctrl, t, X, _ = ur5_run
    st = closed_loop_stiffness(ur5, ctrl, t, X, theta=TRUTH, n_points=4)
    assert st["rho_dt"] < 0.1


def test_from_data_vectorised_equals_sampled():
    robot = pb.robot_model("two_link", ["payload.mass", "payload.com.x", "joint2.friction"],
                           payload={"mass": 0.8, "com": [0.35, 0, 0]})
    t = np.linspace(0, 1, 101)
    q, v, _ = trajectory(2, t, seed=3)
    X = np.hstack([q, v])
    U = np.sin(np.outer(t, [1.0, 2.0]))
    reg = robot.pbep(5.0)
    Y, Om = reg.from_data(t, X, U)
    online = reg.sampled()
    online.start(X[0], U[0], np.zeros(2))
    for k in range(1, t.size):
        y, o = online.step(t[k] - t[k - 1], X[k], U[k], np.zeros(2))
    assert np.allclose(Y[-1], y, rtol=1e-10, atol=1e-12) and np.allclose(Om[-1], o, rtol=1e-10, atol=1e-12)


# --------------------------------------------------------------------------- bad input
def test_missing_and_unparsable_urdf(tmp_path):
    with pytest.raises(FileNotFoundError, match="urdf_or_pinocchio_model.*no such file"):
        pb.robot_model(str(tmp_path / "nope.urdf"))
    bad = tmp_path / "bad.urdf"
    bad.write_text("this is not xml")
    with pytest.raises(ValueError, match="urdf_or_pinocchio_model: expected a parsable URDF"):
        pb.robot_model(bad)
    with pytest.raises(TypeError, match="urdf_or_pinocchio_model"):
        pb.robot_model(42)


def test_unknown_parameter_names():
    with pytest.raises(ValueError, match="unknown: 'link7' is not a body"):
        pb.robot_model("two_link", ["link7.mass"])
    with pytest.raises(ValueError, match="unknown: expected '<body>.<attribute>'.*'link1.colour'"):
        pb.robot_model("two_link", ["link1.colour"])
    with pytest.raises(ValueError, match="names the same parameter"):
        pb.robot_model("two_link", ["link1.mass", "joint1.mass"])
    with pytest.raises(ValueError, match="mixes standard"):
        pb.robot_model("two_link", ["link1.mass", "link1.pi.Izz"])
    with pytest.raises(TypeError, match="unknown: expected parameter names"):
        pb.robot_model("two_link", [3])
    with pytest.raises(ValueError, match="at least one parameter"):
        pb.robot_model("two_link", [])


URDF_CONTINUOUS = """<robot name="wheel"><link name="base"/><link name="wheel">
<inertial><mass value="1"/><origin xyz="0 0 0"/><inertia ixx="1" ixy="0" ixz="0" iyy="1" iyz="0" izz="1"/></inertial>
</link><joint name="spin" type="continuous"><parent link="base"/><child link="wheel"/><axis xyz="0 0 1"/></joint></robot>"""


def test_unsupported_joints():
    with pytest.raises(UnsupportedJointError, match="joint 'spin' has type JointModelRUBZ"):
        pb.robot_model(URDF_CONTINUOUS)
    model = pin.Model()
    model.addJoint(0, pin.JointModelFreeFlyer(), pin.SE3.Identity(), "root_joint")
    with pytest.raises(UnsupportedJointError, match="'root_joint' has type JointModelFreeFlyer.*floating base"):
        pb.robot_model(model)
    with pytest.raises(RobotModelError, match="lock: expected joint names"):
        pb.robot_model("two_link", lock=["elbow"])


def test_wrong_state_size():
    robot = pb.robot_model("two_link", ["payload.mass"], payload={"mass": 1.0, "com": [0.2, 0, 0]})
    with pytest.raises(ValueError, match=r"x: expected 4 values .*got shape \(3,\)"):
        robot.storage(np.zeros(3), [1.0])
    with pytest.raises(ValueError, match="theta"):
        robot.storage(np.zeros(4), [1.0, 2.0])
    with pytest.raises(ValueError, match="tau: expected shape"):
        robot.log(np.arange(3.0), np.zeros((3, 4)), np.zeros((3, 3)))
    assert issubclass(URDFNotFoundError, FileNotFoundError)


ARM_WITH_A_MESH_LINK = """<robot name="arm"><link name="base"/>
<link name="upper"><inertial><mass value="2"/><origin xyz="0.3 0 0"/>
<inertia ixx="0.01" ixy="0" ixz="0" iyy="0.06" iyz="0" izz="0.06"/></inertial></link>
<link name="fore"><inertial><mass value="1"/><origin xyz="0.2 0 0"/>
<inertia ixx="0.005" ixy="0" ixz="0" iyy="0.02" iyz="0" izz="0.02"/></inertial></link>
<link name="wrist"/>
<joint name="shoulder" type="revolute"><parent link="base"/><child link="upper"/><axis xyz="0 1 0"/>
<limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
<joint name="elbow" type="revolute"><parent link="upper"/><child link="fore"/><origin xyz="0.6 0 0"/><axis xyz="0 1 0"/>
<limit lower="-3" upper="3" effort="10" velocity="5"/></joint>
<joint name="wrist_j" type="revolute"><parent link="fore"/><child link="wrist"/><origin xyz="0.4 0 0"/><axis xyz="0 1 0"/>
<limit lower="-3" upper="3" effort="1" velocity="5"/></joint></robot>"""


def test_a_massless_moving_link_is_named_and_locking_it_works():
    """A mesh-only link on a revolute joint: no silent NaN dynamics (FromDynamicParameters divides by m = 0);
    the joint is named, and locked the arm agrees with Pinocchio's own RNEA."""
    with pytest.raises(RobotModelError, match=r"joint\(s\) \['wrist_j'\] move no mass or inertia.*lock=\['wrist_j'\]"):
        pb.robot_model(ARM_WITH_A_MESH_LINK, ["fore.mass"])
    robot = pb.robot_model(ARM_WITH_A_MESH_LINK, ["fore.mass"], lock=["wrist_j"])
    oracle_model, _ = pb.robots.load_pinocchio_model(ARM_WITH_A_MESH_LINK, lock=["wrist_j"])
    d = oracle_model.createData()
    x, a = np.array([0.3, -0.4, 0.5, 0.2]), np.array([0.1, -0.2])
    np.testing.assert_allclose(robot.inverse_dynamics(x, a, robot.theta_nominal),
                               pin.rnea(oracle_model, d, x[:2], x[2:], a), atol=1e-12)


def test_a_massless_body_keeps_finite_inertias():
    """Dynamic parameters of zero mass (a virtual link between two bodies) give a zero inertia, not NaN."""
    from powerbalance.robots.model import _inertia

    I = _inertia(pin, np.zeros(10))
    assert I.mass == 0.0 and np.all(np.isfinite(I.lever)) and np.all(np.isfinite(I.inertia))


def test_robot_names_reach_the_results_and_the_identification():
    robot = pb.robot_model("two_link", ["payload.mass"], payload={"mass": 1.0, "com": [0.2, 0, 0]})
    assert robot.plant.state_names == list(robot.states) and robot.plant.param_names == list(robot.params)
    assert robot.plant.port_names == list(robot.ports)
    ref = sinusoid_reference(np.zeros(robot.nv), 0.5, 1.5)          # a scalar amplitude and frequency
    assert ref(0.2)[0].shape == (robot.nv,)
    with pytest.raises(ValueError, match=r"amplitude: expected a number, shape \(2,\) or \(2, K\)"):
        sinusoid_reference(np.zeros(robot.nv), [0.5, 0.5, 0.5], 1.5)
    ctrl = computed_torque(robot, ref, robot.theta_nominal, kp=25.0, kd=10.0)
    qd, vd, _ = ref(0.0)
    t, X, U = simulate(robot, ctrl, np.concatenate([qd, vd]), 2.0, dt=1e-3, theta=robot.theta_nominal)
    res = robot.identify(robot.log(t, X, U))
    assert res.model == robot.name and list(res.G_hat.index) == list(robot.G_names)
    assert res.excitation["G"]["names"] == list(robot.G_names)
