"""
Arm models against the thesis's closed forms (appendices A, B) and pinocchio.

Closed forms are written out literally from the thesis: eq. (A.5) hand position, (A.13)
heights of the centres of mass, (A.18) gravity vector, (B.1)-(B.2) planar kinematics and
(B.4)-(B.6) planar dynamics.
"""
import math
import pathlib
import time

import casadi as ca
import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params, ArmParams, default_params
from ocr_nodes.core.model.arm2d import Arm2D
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.model.pinocchio_reference import (build_model_2d, build_model_3d, urdf_3d,
                                                      write_urdf)
import pinocchio as pin
import pytest

ROOT = pathlib.Path(__file__).resolve().parents[2]

SUBJECTS = [(1.75, 70.0), (1.55, 52.0), (1.95, 98.0)]


@pytest.fixture(scope='module')
def arm3d():
    return Arm3D(default_params())


@pytest.fixture(scope='module')
def arm2d():
    return Arm2D(default_params())


def _random_states(rng, n, nq):
    q = rng.uniform(-math.pi, math.pi, size=(n, nq))
    qd = rng.normal(scale=2.0, size=(n, nq))
    qdd = rng.normal(scale=5.0, size=(n, nq))
    return q, qd, qdd


# ---------------------------------------------------------------------- anthropometrics
def test_anthropometrics_fractions():
    p = arm_params(1.80, 80.0)
    assert p.L1 == pytest.approx(0.186 * 1.80, rel=1e-12)
    assert p.L2 == pytest.approx((0.146 + 0.108) * 1.80, rel=1e-12)
    assert p.l1 == pytest.approx(0.436 * p.L1, rel=1e-12)
    assert p.l2 == pytest.approx(0.682 * 0.146 * 1.80, rel=1e-12)
    assert p.m1 == pytest.approx(0.028 * 80.0, rel=1e-12)
    assert p.m2 == pytest.approx((0.016 + 0.006) * 80.0, rel=1e-12)
    assert p.forearm_length == pytest.approx(0.146 * 1.80, rel=1e-12)
    # uniform cylinders: density * volume = mass (Winter densities 1.07 and 1.14 kg/l)
    assert 1070.0 * math.pi * p.r1 ** 2 * p.L1 == pytest.approx(p.m1, rel=1e-12)
    assert 1140.0 * math.pi * p.r2 ** 2 * p.L2 == pytest.approx(p.m2, rel=1e-12)
    for m, length, r, tensor in ((p.m1, p.L1, p.r1, p.I1), (p.m2, p.L2, p.r2, p.I2)):
        tensor = np.array(tensor)
        transverse = m * (length ** 2 + 3.0 * r ** 2) / 12.0
        np.testing.assert_allclose(np.diag(tensor), [transverse, m * r ** 2 / 2.0, transverse],
                                   rtol=1e-12)
        assert np.count_nonzero(tensor - np.diag(np.diag(tensor))) == 0
    d = p.to_dict()
    assert set(d) == {'L1', 'L2', 'l1', 'l2', 'm1', 'm2', 'I1', 'I2', 'g'}
    assert d['I2'][1][1] == p.I2[1][1]


def test_arm_params_validation():
    with pytest.raises(ValueError):
        arm_params(-1.0, 70.0)
    p = default_params()
    fields = {k: getattr(p, k) for k in p.__dataclass_fields__}
    fields['l2'] = p.L2 * 1.5
    with pytest.raises(ValueError):
        ArmParams(**fields)


# ---------------------------------------------------------------------- 3D kinematics
def _fk_a5(q, p):
    """Eq. (A.5), literally."""
    thz, thy, thx, the = q
    cz, sz, cy, sy = math.cos(thz), math.sin(thz), math.cos(thy), math.sin(thy)
    cx, sx, ce, se = math.cos(thx), math.sin(thx), math.cos(the), math.sin(the)
    L1, L2 = p.L1, p.L2
    return np.array([
        L1 * (-cz * sx * sy + cx * sz) + L2 * (cy * cz * se + ce * (-cz * sx * sy + cx * sz)),
        -L1 * (cx * cz + sx * sy * sz) - L2 * (-cy * se * sz + ce * (cx * cz + sx * sy * sz)),
        -L1 * cy * sx - L2 * (ce * cy * sx + se * sy),
    ])


def _heights_a13(q, p):
    """Eq. (A.13), literally."""
    _, thy, thx, the = q
    cy, sy, sx = math.cos(thy), math.sin(thy), math.sin(thx)
    ce, se = math.cos(the), math.sin(the)
    h1 = -p.l1 * cy * sx
    h2 = -p.L1 * cy * sx - p.l2 * (ce * cy * sx + se * sy)
    return np.array([h1, h2])


def _gravity_a18(q, p):
    """Eq. (A.18), literally."""
    _, thy, thx, the = q
    cy, sy, cx, sx = math.cos(thy), math.sin(thy), math.cos(thx), math.sin(thx)
    ce, se = math.cos(the), math.sin(the)
    l1, l2, L1, m1, m2 = p.l1, p.l2, p.L1, p.m1, p.m2
    return p.g * np.array([
        0.0,
        -l2 * m2 * cy * se + (l1 * m1 + L1 * m2) * sx * sy + l2 * m2 * ce * sx * sy,
        -(l1 * m1 + m2 * (L1 + l2 * ce)) * cx * cy,
        l2 * m2 * (cy * se * sx - ce * sy),
    ])


@pytest.mark.parametrize('height, mass', SUBJECTS)
def test_fk_matches_eq_a5(height, mass):
    p = arm_params(height, mass)
    arm = Arm3D(p)
    rng = np.random.default_rng(11)
    q, _, _ = _random_states(rng, 50, 4)
    expected = np.array([_fk_a5(qi, p) for qi in q])
    np.testing.assert_allclose(arm.fk(q), expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.array(arm.f_fk.map(50)(q.T)).T, expected, rtol=0, atol=1e-12)
    # vectorised over leading axes
    np.testing.assert_allclose(arm.fk(q.reshape(5, 10, 4)), expected.reshape(5, 10, 3),
                               rtol=0, atol=1e-12)


def test_reference_and_hanging_pose(arm3d):
    p = arm3d.params
    np.testing.assert_allclose(arm3d.fk(np.zeros(4)), [0.0, -(p.L1 + p.L2), 0.0], atol=1e-15)
    hanging = np.array([0.0, 0.0, math.pi / 2, 0.0])
    np.testing.assert_allclose(arm3d.fk(hanging), [0.0, 0.0, -(p.L1 + p.L2)], atol=1e-15)
    np.testing.assert_allclose(arm3d.elbow(hanging), [0.0, 0.0, -p.L1], atol=1e-15)
    np.testing.assert_allclose(arm3d.wrist(hanging), [0.0, 0.0, -(p.L1 + 0.146 * p.height)],
                               atol=1e-15)
    # elbow flexed 90 degrees with the arm hanging: forearm points forward (+x)
    flexed = np.array([0.0, 0.0, math.pi / 2, math.pi / 2])
    np.testing.assert_allclose(arm3d.fk(flexed), [p.L2, 0.0, -p.L1], atol=1e-15)


def test_com_heights_match_eq_a13(arm3d):
    rng = np.random.default_rng(12)
    q, _, _ = _random_states(rng, 50, 4)
    expected = np.array([_heights_a13(qi, arm3d.params) for qi in q])
    np.testing.assert_allclose(arm3d.com_positions(q)[..., 2], expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize('height, mass', SUBJECTS)
def test_gravity_matches_eq_a18(height, mass):
    p = arm_params(height, mass)
    arm = Arm3D(p)
    rng = np.random.default_rng(13)
    q, _, _ = _random_states(rng, 30, 4)
    for qi in q:
        expected = _gravity_a18(qi, p)
        np.testing.assert_allclose(np.array(arm.f_gravity(qi)).ravel(), expected,
                                   rtol=0, atol=1e-12 * np.abs(expected).max())
        np.testing.assert_allclose(np.array(arm.f_bias(qi, np.zeros(4))).ravel(), expected,
                                   rtol=0, atol=1e-12 * np.abs(expected).max())


def test_jacobian_and_hand_velocity(arm3d):
    rng = np.random.default_rng(14)
    q, qd, _ = _random_states(rng, 40, 4)
    jac = arm3d.jacobian(q)
    assert jac.shape == (40, 3, 4)
    # central finite differences of eq. (A.5)
    step = 1e-6
    for i in range(5):
        p = arm3d.params
        fd = np.stack([(_fk_a5(q[i] + step * e, p) - _fk_a5(q[i] - step * e, p)) / (2 * step)
                       for e in np.eye(4)], axis=-1)
        np.testing.assert_allclose(jac[i], fd, rtol=0, atol=1e-8)
        np.testing.assert_allclose(np.array(arm3d.f_jac(q[i])), jac[i], rtol=0, atol=1e-13)
        np.testing.assert_allclose(np.array(arm3d.f_hand_vel(q[i], qd[i])).ravel(),
                                   jac[i] @ qd[i], rtol=0, atol=1e-12)
    np.testing.assert_allclose(arm3d.hand_velocity(q, qd), np.einsum('nij,nj->ni', jac, qd),
                               rtol=0, atol=1e-13)
    hand, velocity = arm3d.hand_and_velocity(q, qd)
    np.testing.assert_allclose(hand, arm3d.fk(q), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(velocity, arm3d.hand_velocity(q, qd))


# ---------------------------------------------------------------------- 3D dynamics
def test_newton_euler_matches_lagrangian(arm3d):
    mass_l, coriolis_l, gravity_l = arm3d.lagrangian_functions()
    rng = np.random.default_rng(15)
    q, qd, qdd = _random_states(rng, 30, 4)
    for qi, qdi, qddi in zip(q, qd, qdd):
        m_l = np.array(mass_l(qi))
        bias_l = np.array(coriolis_l(qi, qdi) + gravity_l(qi)).ravel()
        u_l = m_l @ qddi + bias_l
        np.testing.assert_allclose(np.array(arm3d.f_mass(qi)), m_l, rtol=0,
                                   atol=1e-12 * np.abs(m_l).max())
        np.testing.assert_allclose(np.array(arm3d.f_bias(qi, qdi)).ravel(), bias_l, rtol=0,
                                   atol=1e-12 * np.abs(bias_l).max())
        np.testing.assert_allclose(np.array(arm3d.f_id(qi, qdi, qddi)).ravel(), u_l, rtol=0,
                                   atol=1e-12 * np.abs(u_l).max())


def test_forward_dynamics_inverts_inverse_dynamics(arm3d):
    rng = np.random.default_rng(16)
    q, qd, qdd = _random_states(rng, 30, 4)
    for qi, qdi, qddi in zip(q, qd, qdd):
        u = np.array(arm3d.f_id(qi, qdi, qddi)).ravel()
        np.testing.assert_allclose(np.array(arm3d.f_fd(qi, qdi, u)).ravel(), qddi,
                                   rtol=1e-9, atol=1e-9)
        xdot = np.array(arm3d.f_xdot(np.concatenate([qi, qdi]), u)).ravel()
        np.testing.assert_allclose(xdot, np.concatenate([qdi, qddi]), rtol=1e-9, atol=1e-9)
        m = np.array(arm3d.f_mass(qi))
        np.testing.assert_allclose(m, m.T, rtol=0, atol=1e-15)
        assert np.linalg.eigvalsh(m).min() > 0.0


def test_energy_balance_passive_arm(arm3d):
    """Zero torque: d/dt (T + V) = 0, with T = qd^T M qd / 2, eq. (A.12)."""
    rng = np.random.default_rng(17)
    q, qd, _ = _random_states(rng, 20, 4)
    p = arm3d.params
    for qi, qdi in zip(q, qd):
        qdd = np.array(arm3d.f_fd(qi, qdi, np.zeros(4))).ravel()
        m = np.array(arm3d.f_mass(qi))
        step = 1e-6
        mdot = (np.array(arm3d.f_mass(qi + step * qdi)) - np.array(arm3d.f_mass(qi - step * qdi)))
        mdot /= 2 * step
        heights = arm3d.com_positions(qi)[:, 2]
        hdot = (np.einsum('j,ij->i', qdi, np.stack(
            [(arm3d.com_positions(qi + step * e)[:, 2] - arm3d.com_positions(qi - step * e)[:, 2])
             / (2 * step) for e in np.eye(4)], axis=-1)))
        power = qdi @ m @ qdd + 0.5 * qdi @ mdot @ qdi + p.g * (p.m1 * hdot[0] + p.m2 * hdot[1])
        scale = abs(qdi @ m @ qdd) + abs(p.g * p.m1 * hdot[0]) + 1e-3
        assert abs(power) < 1e-6 * scale
        assert heights.shape == (2,)


# ---------------------------------------------------------------------- planar arm
def _planar_closed_forms(q, qd, arm):
    """Eqs. (B.4), (B.5), (B.6), literally."""
    p = arm.params
    th1, th2 = q
    dth1, dth2 = qd
    I1, I2, m1, m2, L1, l1, l2, g = (arm.inertia1, arm.inertia2, p.m1, p.m2, p.L1, p.l1,
                                     p.l2, p.g)
    M = np.array([
        [I1 + I2 + m1 * l1 ** 2 + m2 * (L1 ** 2 + l2 ** 2) + 2 * m2 * L1 * l2 * math.cos(th2),
         I2 + m2 * l2 ** 2 + m2 * L1 * l2 * math.cos(th2)],
        [I2 + m2 * l2 ** 2 + m2 * L1 * l2 * math.cos(th2), I2 + m2 * l2 ** 2],
    ])
    C = -m2 * L1 * l2 * math.sin(th2) * np.array([[dth2, dth1 + dth2], [-dth1, 0.0]])
    N = -g * np.array([m1 * l1 * math.cos(th1) + m2 * (l2 * math.cos(th1 + th2)
                                                       + L1 * math.cos(th1)),
                       m2 * l2 * math.cos(th1 + th2)])
    return M, C, N


@pytest.mark.parametrize('height, mass', SUBJECTS)
def test_planar_dynamics_match_eqs_b4_b6(height, mass):
    arm = Arm2D(arm_params(height, mass))
    p = arm.params
    assert arm.inertia1 == pytest.approx(p.m1 * (p.L1 ** 2 + 3 * p.r1 ** 2) / 12)
    rng = np.random.default_rng(21)
    q, qd, qdd = _random_states(rng, 40, 2)
    for qi, qdi, qddi in zip(q, qd, qdd):
        M, C, N = _planar_closed_forms(qi, qdi, arm)
        u = M @ qddi + C @ qdi + N
        np.testing.assert_allclose(np.array(arm.f_mass(qi)), M, rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(np.array(arm.f_gravity(qi)).ravel(), N, rtol=0,
                                   atol=1e-12 * np.abs(N).max())
        np.testing.assert_allclose(np.array(arm.f_bias(qi, qdi)).ravel(), C @ qdi + N, rtol=0,
                                   atol=1e-12 * np.abs(C @ qdi + N).max())
        np.testing.assert_allclose(np.array(arm.f_id(qi, qdi, qddi)).ravel(), u, rtol=0,
                                   atol=1e-12 * np.abs(u).max())
        np.testing.assert_allclose(np.array(arm.f_fd(qi, qdi, u)).ravel(), qddi, rtol=1e-9,
                                   atol=1e-9)


def test_planar_kinematics_match_eqs_b1_b2(arm2d):
    p = arm2d.params
    rng = np.random.default_rng(22)
    q, qd, _ = _random_states(rng, 40, 2)
    th1, th2 = q[:, 0], q[:, 1]
    dth1, dth2 = qd[:, 0], qd[:, 1]
    e = np.stack([-p.L1 * np.cos(th1) - p.L2 * np.cos(th1 + th2),
                  -p.L1 * np.sin(th1) - p.L2 * np.sin(th1 + th2)], axis=-1)
    ex_dot = p.L1 * np.sin(th1) * dth1 + p.L2 * np.sin(th1 + th2) * (dth1 + dth2)
    np.testing.assert_allclose(arm2d.fk(q), e, rtol=0, atol=1e-14)
    np.testing.assert_allclose(np.array(arm2d.f_fk.map(40)(q.T)).T, e, rtol=0, atol=1e-14)
    np.testing.assert_allclose(arm2d.hand_velocity(q, qd)[:, 0], ex_dot, rtol=0, atol=1e-13)
    vel = np.array(arm2d.f_hand_vel.map(40)(q.T, qd.T)).T
    np.testing.assert_allclose(vel, arm2d.hand_velocity(q, qd), rtol=0, atol=1e-13)


def test_planar_arm_is_sagittal_section_of_3d_arm(arm2d, arm3d):
    """
    3D arm with thz = 0, thx = pi/2 moves in the x-z plane: thy = pi/2 - th1, the = th2.

    Upper-arm direction Ry(thy) Rx(pi/2) (0, -1, 0) = (-sin thy, 0, -cos thy) equals
    (-cos th1, -sin th1) of eq. (B.1) for thy = pi/2 - th1; the forearm then follows with
    the = th2.
    """
    rng = np.random.default_rng(23)
    q2, _, _ = _random_states(rng, 20, 2)
    q3 = np.zeros((20, 4))
    q3[:, 2] = math.pi / 2
    q3[:, 1] = math.pi / 2 - q2[:, 0]
    q3[:, 3] = q2[:, 1]
    hand3 = arm3d.fk(q3)
    np.testing.assert_allclose(hand3[:, 1], 0.0, atol=1e-14)
    np.testing.assert_allclose(hand3[:, [0, 2]], arm2d.fk(q2), rtol=0, atol=1e-12)


# ---------------------------------------------------------------------- speed (printed)
def test_print_inverse_dynamics_timing(arm3d):
    """Print the cost of one f_id call on a (4, 101) batch (a figure, not a pass/fail)."""
    rng = np.random.default_rng(31)
    q, qd, qdd = (rng.normal(size=(4, 101)) for _ in range(3))
    f_map = arm3d.f_id_map(101)
    assert f_map is arm3d.f_id_map(101)
    u = np.array(f_map(q, qd, qdd))
    np.testing.assert_allclose(u[:, 7], np.array(arm3d.f_id(q[:, 7], qd[:, 7],
                                                            qdd[:, 7])).ravel(), rtol=1e-14)
    reps = 200
    start = time.perf_counter()
    for _ in range(reps):
        f_map(q, qd, qdd)
    per_call = (time.perf_counter() - start) / reps
    # evaluation inside a CasADi graph (no numpy conversion): 50 batches per call
    sym = ca.MX.sym('q', 4, 101)
    inner = ca.Function('inner', [sym], [ca.sum2(f_map(sym, sym, sym))]).map(50)
    batch = np.tile(q, (1, 50))
    inner(batch)
    start = time.perf_counter()
    for _ in range(10):
        inner(batch)
    in_graph = (time.perf_counter() - start) / 10 / 50
    print(f'\nArm3D f_id.map(101) on (4, 101): {per_call * 1e6:.1f} us per call from numpy, '
          f'{in_graph * 1e6:.1f} us inside a CasADi graph '
          f'({arm3d.f_id.n_instructions()} SX instructions per node)')


# ---------------------------------------------------------------------- pinocchio
def _rel_close(actual, expected, rtol=1e-9):
    actual = np.asarray(actual, dtype=float).ravel()
    expected = np.asarray(expected, dtype=float).ravel()
    scale = max(np.abs(expected).max(), 1e-12)
    np.testing.assert_allclose(actual, expected, rtol=0, atol=rtol * scale)


@pytest.mark.parametrize('height, mass', SUBJECTS)
def test_3d_dynamics_match_pinocchio(height, mass):
    p = arm_params(height, mass)
    arm = Arm3D(p)
    model = build_model_3d(p)
    data = model.createData()
    rng = np.random.default_rng(41)
    q, qd, qdd = _random_states(rng, 40, 4)
    hand_id = model.getFrameId('hand')
    wrist_id = model.getFrameId('wrist')
    for qi, qdi, qddi in zip(q, qd, qdd):
        _rel_close(arm.f_id(qi, qdi, qddi), pin.rnea(model, data, qi, qdi, qddi))
        u = rng.normal(scale=5.0, size=4)
        _rel_close(arm.f_fd(qi, qdi, u), pin.aba(model, data, qi, qdi, u))
        _rel_close(arm.f_xdot(np.concatenate([qi, qdi]), u)[4:],
                   pin.aba(model, data, qi, qdi, u))
        m_pin = pin.crba(model, data, qi)
        m_pin = np.triu(m_pin) + np.triu(m_pin, 1).T
        _rel_close(arm.f_mass(qi), m_pin)
        _rel_close(arm.f_gravity(qi), pin.computeGeneralizedGravity(model, data, qi))
        _rel_close(arm.f_bias(qi, qdi), pin.nonLinearEffects(model, data, qi, qdi))
        pin.framesForwardKinematics(model, data, qi)
        np.testing.assert_allclose(data.oMf[hand_id].translation, arm.fk(qi), rtol=0,
                                   atol=1e-14)
        np.testing.assert_allclose(data.oMf[wrist_id].translation, arm.wrist(qi), rtol=0,
                                   atol=1e-14)


@pytest.mark.parametrize('height, mass', SUBJECTS)
def test_2d_dynamics_match_pinocchio(height, mass):
    p = arm_params(height, mass)
    arm = Arm2D(p)
    model = build_model_2d(p)
    data = model.createData()
    rng = np.random.default_rng(42)
    q, qd, qdd = _random_states(rng, 40, 2)
    hand_id = model.getFrameId('hand')
    for qi, qdi, qddi in zip(q, qd, qdd):
        _rel_close(arm.f_id(qi, qdi, qddi), pin.rnea(model, data, qi, qdi, qddi))
        u = rng.normal(scale=5.0, size=2)
        _rel_close(arm.f_fd(qi, qdi, u), pin.aba(model, data, qi, qdi, u))
        m_pin = pin.crba(model, data, qi)
        _rel_close(arm.f_mass(qi), np.triu(m_pin) + np.triu(m_pin, 1).T)
        M, C, N = _planar_closed_forms(qi, qdi, arm)
        _rel_close(pin.rnea(model, data, qi, qdi, qddi), M @ qddi + C @ qdi + N)
        pin.framesForwardKinematics(model, data, qi)
        hand = data.oMf[hand_id].translation
        assert abs(hand[1]) < 1e-15
        np.testing.assert_allclose(hand[[0, 2]], arm.fk(qi), rtol=0, atol=1e-14)


def test_urdf_matches_pinocchio_model():
    p = arm_params(1.68, 61.0)
    model = build_model_3d(p)
    data = model.createData()
    from_urdf = pin.buildModelFromXML(urdf_3d(p, side='r'))
    data_urdf = from_urdf.createData()
    assert [from_urdf.names[i] for i in range(1, from_urdf.njoints)] == [
        'r_shoulder_z', 'r_shoulder_y', 'r_shoulder_x', 'r_elbow']
    for name in ('r_shoulder', 'r_upperarm', 'r_forearm', 'r_wrist', 'r_hand'):
        assert from_urdf.existFrame(name)
    rng = np.random.default_rng(43)
    q, qd, qdd = _random_states(rng, 30, 4)
    for qi, qdi, qddi in zip(q, qd, qdd):
        _rel_close(pin.rnea(from_urdf, data_urdf, qi, qdi, qddi),
                   pin.rnea(model, data, qi, qdi, qddi))
        pin.framesForwardKinematics(from_urdf, data_urdf, qi)
        for urdf_frame, frame in (('r_hand', 'hand'), ('r_wrist', 'wrist')):
            pin.framesForwardKinematics(model, data, qi)
            np.testing.assert_allclose(
                data_urdf.oMf[from_urdf.getFrameId(urdf_frame)].translation,
                data.oMf[model.getFrameId(frame)].translation, rtol=0, atol=1e-14)


def test_left_urdf_is_mirror_image():
    p = default_params()
    right = pin.buildModelFromXML(urdf_3d(p, side='r'))
    left = pin.buildModelFromXML(urdf_3d(p, side='l'))
    data_r, data_l = right.createData(), left.createData()
    mirror = np.diag([1.0, -1.0, 1.0])
    rng = np.random.default_rng(44)
    q, qd, qdd = _random_states(rng, 20, 4)
    for qi, qdi, qddi in zip(q, qd, qdd):
        pin.framesForwardKinematics(right, data_r, qi)
        pin.framesForwardKinematics(left, data_l, qi)
        np.testing.assert_allclose(data_l.oMf[left.getFrameId('l_hand')].translation,
                                   mirror @ data_r.oMf[right.getFrameId('r_hand')].translation,
                                   rtol=0, atol=1e-14)
        # the mirror image of a motion needs the same joint torques (axes mirrored too)
        _rel_close(pin.rnea(left, data_l, qi, qdi, qddi),
                   pin.rnea(right, data_r, qi, qdi, qddi))
    with pytest.raises(ValueError):
        urdf_3d(p, side='x')


def test_shipped_urdf_is_default_subject(tmp_path):
    shipped = ROOT / 'config' / 'arm_r.urdf'
    out = tmp_path / 'arm.urdf'
    write_urdf(out, default_params())
    assert shipped.read_text() == out.read_text()
