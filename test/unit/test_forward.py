"""Forward optimal control (thesis ch. 2): cost terms, cubic solver, trends, trapezoidal."""
import argparse
import json

import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm2d import Arm2D
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.ocp.clusters import lookup_cluster
from ocr_nodes.core.ocp.costs import energy_term, PunchCost, ReachCost, trapezoid_weights
from ocr_nodes.core.ocp.cubic import CubicOCP
from ocr_nodes.core.ocp.starts import initial_guesses
from ocr_nodes.core.ocp.trapezoidal import TrapezoidalOCP
import pytest

HANG_3D = np.array([0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0])
REACH_TARGET = np.array([0.35, -0.1, -0.25])
HANG_2D = np.array([np.pi / 2, 0.0, 0.0, 0.0])
PUNCH_TARGET = np.array([0.6, 0.0])


@pytest.fixture(scope='module')
def reach_ocp():
    return CubicOCP(Arm3D(arm_params(1.75, 70.0)), action='reach')


@pytest.fixture(scope='module')
def punch_ocp():
    return CubicOCP(Arm2D(arm_params(1.65, 60.0)), action='punch')


@pytest.fixture(scope='module')
def reach_grid(reach_ocp):
    """Solutions on the log10 w_p x log10 w_v grid of Figs. 2.2-2.3 (default subject)."""
    return {(a, b): reach_ocp.solve(HANG_3D, REACH_TARGET, 10.0 ** a, 10.0 ** b)
            for a in (0, 1, 2, 3, 4) for b in (0, 1, 2, 3)}


# ---------------------------------------------------------------------------- costs
def test_trapezoid_weights_integrate_exactly_a_linear_function():
    m = 11
    c = trapezoid_weights(m)
    assert c[0] == c[-1] == 0.5 and np.all(c[1:-1] == 1.0)
    # energy of a constant torque u over tf: 1/2 |u|^2 tf exactly
    u = np.tile([3.0, -4.0], (m, 1))
    assert energy_term(u, 2.0) == pytest.approx(0.5 * 25.0 * 2.0, rel=1e-14)


def test_cost_features_closed_forms():
    arm = Arm2D(arm_params(1.65, 60.0))
    p = arm.params
    q = np.array([2.0, 0.7])
    qd = np.array([1.5, -2.0])
    x_f = np.concatenate([q, qd])
    c = np.array([0.4, 0.1])
    e = np.array([-p.L1 * np.cos(q[0]) - p.L2 * np.cos(q.sum()),
                  -p.L1 * np.sin(q[0]) - p.L2 * np.sin(q.sum())])          # eq. (B.1)
    vx = p.L1 * np.sin(q[0]) * qd[0] + p.L2 * np.sin(q.sum()) * qd.sum()     # eq. (B.2)
    reach = ReachCost.features(arm, x_f, c)
    punch = PunchCost.features(arm, x_f, c)
    assert reach[0] == pytest.approx(0.5 * np.sum((e - c) ** 2), rel=1e-12)
    assert reach[1] == pytest.approx(0.5 * np.sum(qd ** 2), rel=1e-12)
    assert punch[1] == pytest.approx(-0.5 * np.sign(vx) * vx ** 2, rel=1e-12)
    with pytest.raises(ValueError):
        ReachCost(w_p=-1.0)


@pytest.mark.parametrize('which', ['reach', 'punch'])
def test_cost_terms_add_up_to_the_objective(which, reach_ocp, punch_ocp):
    ocp, x0, c, wp, wv = ((reach_ocp, HANG_3D, REACH_TARGET, 1e3, 1e2) if which == 'reach'
                          else (punch_ocp, HANG_2D, PUNCH_TARGET, 1e4, 10.0))
    sol = ocp.solve(x0, c, wp, wv)
    assert sol.success, sol.message
    assert sum(sol.cost_terms.values()) == pytest.approx(sol.cost, rel=1e-12)
    # the optimiser's objective (CasADi graph) equals the numpy evaluation of eq. (2.3)
    assert ocp.objective(sol.z, x0, c, wp, wv) == pytest.approx(sol.cost, rel=1e-9)
    assert sol.cost_terms['energy'] == pytest.approx(energy_term(sol.u, sol.tf), rel=1e-12)
    terms = ocp.f_terms(sol.z, ocp.params_vector(x0, c, wp, wv))
    for name, value in zip(('position', 'velocity', 'energy'), terms):
        assert float(value) == pytest.approx(sol.cost_terms[name], rel=1e-9, abs=1e-12)


# ---------------------------------------------------------------------------- solver
def test_cubic_solution_satisfies_the_dynamics(reach_ocp):
    sol = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    assert sol.success
    arm = reach_ocp.arm
    qdd = np.asarray(arm.f_fd_map(sol.q.shape[0])(sol.q.T, sol.qd.T, sol.u.T)).T
    assert np.max(np.abs(qdd - sol.qdd)) < 1e-8 * max(1.0, np.max(np.abs(sol.qdd)))
    # f(x, u) of eq. (2.2) on the grid matches finite differences of the states: central
    # differences are exact for the quadratic qd(t) and O(h^2) (jerk) for the cubic q(t)
    x = np.concatenate([sol.q, sol.qd], axis=1)
    xdot = np.asarray(arm.f_xdot.map(x.shape[0])(x.T, sol.u.T)).T
    fd = np.gradient(x, sol.t, axis=0)
    h = sol.t[1] - sol.t[0]
    jerk = np.max(np.abs(np.diff(sol.qdd, axis=0))) / h
    assert np.max(np.abs(fd - xdot)[1:-1, 4:]) < 1e-8 * np.max(np.abs(xdot[:, 4:]))
    assert np.max(np.abs(fd - xdot)[1:-1, :4]) < 0.2 * h ** 2 * jerk
    assert np.allclose(sol.q[0], HANG_3D[:4]) and np.allclose(sol.qd[0], 0.0)


@pytest.mark.parametrize('which', ['reach', 'punch'])
def test_kkt_conditions_hold_at_the_solution(which, reach_ocp, punch_ocp):
    ocp, x0, c, wp, wv = ((reach_ocp, HANG_3D, REACH_TARGET, 1e4, 1e3) if which == 'reach'
                          else (punch_ocp, HANG_2D, PUNCH_TARGET, 1e3, 1.0))
    sol = ocp.solve(x0, c, wp, wv)
    assert sol.success
    j, g, h = ocp.derivatives(sol.z, x0, c, wp, wv)
    scale = max(1.0, abs(j))
    # the path bounds are inactive here, so the projected gradient of J itself vanishes
    assert ocp.kkt_error(sol.z, x0, c, wp, wv) < 1e-6 * scale
    free = ocp._project(sol.z, g) != 0.0
    eig = np.linalg.eigvalsh(h[np.ix_(free, free)]) if free.any() else np.array([1.0])
    assert eig[0] > -1e-8 * np.max(np.abs(eig))
    # gradient of the objective against central differences (second implementation)
    step = 1e-6
    fd = np.array([(ocp.objective(sol.z + step * e, x0, c, wp, wv)
                    - ocp.objective(sol.z - step * e, x0, c, wp, wv)) / (2 * step)
                   for e in np.eye(ocp.nz)])
    assert np.allclose(fd, g, rtol=1e-5, atol=1e-5 * scale)


def test_compiled_derivatives_match_the_virtual_machine(reach_ocp):
    if not reach_ocp.compiled:
        pytest.skip('no C compiler: the virtual-machine path is the only one')
    vm = CubicOCP(reach_ocp.arm, action='reach', use_compiler=False)
    rng = np.random.default_rng(3)
    z = initial_guesses(reach_ocp, HANG_3D, REACH_TARGET)[0] + 0.1 * rng.standard_normal(9)
    x0 = HANG_3D + 0.1 * rng.standard_normal(8)
    a = reach_ocp.derivatives(z, x0, REACH_TARGET, 1e3, 10.0)
    b = vm.derivatives(z, x0, REACH_TARGET, 1e3, 10.0)
    assert a[0] == pytest.approx(b[0], rel=1e-12)
    assert np.allclose(a[1], b[1], rtol=1e-10, atol=1e-12)
    assert np.allclose(a[2], b[2], rtol=1e-10, atol=1e-10)
    assert reach_ocp.objective(z, x0, REACH_TARGET, 1e3, 10.0) == pytest.approx(
        vm.objective(z, x0, REACH_TARGET, 1e3, 10.0), rel=1e-12)
    # the batch evaluations are the single ones, row by row
    zs, xs = z + 0.05 * rng.standard_normal((3, 9)), x0 + 0.05 * rng.standard_normal((3, 8))
    p = np.stack([reach_ocp.params_vector(x, REACH_TARGET, 1e3, 10.0) for x in xs])
    j, g, h = reach_ocp.derivatives_rows(zs, p)
    for i in range(3):
        ji, gi, hi = vm.derivatives(zs[i], xs[i], REACH_TARGET, 1e3, 10.0)
        assert j[i] == pytest.approx(ji, rel=1e-12) and np.allclose(g[i], gi, atol=1e-9)
        assert np.allclose(h[i], hi, rtol=1e-10, atol=1e-9)
    assert np.allclose(reach_ocp.objective_rows(zs, p), j, rtol=1e-12)


def test_warm_start_gives_the_same_answer(reach_ocp):
    cold = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 10.0)
    rng = np.random.default_rng(7)
    warm = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 10.0,
                           warm=cold.z + 0.02 * rng.standard_normal(cold.z.size))
    assert cold.success and warm.success
    assert np.allclose(warm.z, cold.z, atol=1e-6)
    assert warm.cost == pytest.approx(cold.cost, rel=1e-10)
    assert warm.starts == 1 and cold.starts > 1


def test_unconverged_solve_reports_failure():
    ocp = CubicOCP(Arm3D(arm_params(1.75, 70.0)), action='reach', max_iter=2)
    sol = ocp.solve(HANG_3D, REACH_TARGET, 1e4, 1e3)
    assert not sol.success
    assert 'iteration limit' in sol.message
    z, ok = ocp.solve_batch(HANG_3D[None, :], REACH_TARGET, 1e4, 1e3)
    assert not ok[0] and np.all(np.isfinite(z))


def test_gauss_quadrature_integrates_the_energy_of_a_cubic(reach_ocp):
    # eq. (2.3)'s energy 1/2 int |u|^2 dt of one plan against a 20001-point trapezoid of
    # the same torques (error ~1e-9): Gauss-Legendre converges exponentially (6 points
    # 3.6e-5 relative, better than the thesis's 101 trapezoid points; 11 points 2.5e-8),
    # 11 trapezoid points are 5.7e-3 off
    arm = reach_ocp.arm
    sol = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    fine = reach_ocp.trajectory(HANG_3D, sol.z, n_points=20001)
    u2 = np.sum(fine['u'] ** 2, axis=1)
    reference = 0.5 * fine['tf'] * np.sum(trapezoid_weights(20001) * u2) / 20000.0
    error = {}
    for m, rule in ((6, 'gauss'), (11, 'gauss'), (11, 'trapezoid'), (101, 'trapezoid')):
        ocp = CubicOCP(arm, action='reach', M=m, quadrature=rule)
        p = ocp.params_vector(HANG_3D, REACH_TARGET, 1e3, 1e2)
        error[m, rule] = abs(float(ocp.f_terms(sol.z, p)[2]) / reference - 1.0)
    assert error[6, 'gauss'] < 1e-4 and error[11, 'gauss'] < 1e-7
    assert error[6, 'gauss'] < error[101, 'trapezoid'] < 1e-4
    assert error[11, 'trapezoid'] > 100.0 * error[6, 'gauss']
    gauss = CubicOCP(arm, action='reach', M=6, quadrature='gauss')
    # a solution reports its problem's own cost
    g = gauss.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    assert g.success and g.cost == pytest.approx(
        gauss.objective(g.z, HANG_3D, REACH_TARGET, 1e3, 1e2), rel=1e-12)
    assert np.max(np.abs(g.z - sol.z)) < 1e-3
    with pytest.raises(ValueError, match='quadrature'):
        CubicOCP(arm, action='reach', M=6, quadrature='simpson')


def _random_plan_and_multipliers(rng, k, share):
    """Draw a decision vector of the 3D reach and path multipliers, a share of them set."""
    z = np.r_[rng.normal(0.0, 1.5, 4), rng.normal(0.0, 3.0, 4), np.log(rng.uniform(0.1, 1.0))]
    lam = np.abs(rng.normal(0.0, 1.0, (4, k, 4))) * (rng.random((4, k, 4)) < share)
    return z, lam


def test_compiled_path_term_equals_the_numpy_one(reach_ocp):
    # the PHR term of the path bounds (value, gradient, Hessian) of the augmented-Lagrangian
    # solver: compiled for few interior points, numpy for the 99 of M = 101
    rng = np.random.default_rng(12)
    x0 = np.r_[0.0, 0.0, 1.5, 0.1, 1.0, -2.0, 0.5, 0.3]
    for ocp in (CubicOCP(reach_ocp.arm, action='reach', M=6, quadrature='gauss'),
                CubicOCP(reach_ocp.arm, action='reach', M=21)):
        path = ocp.path
        assert path._compiled_augmentation() is not None
        bounds = ocp.path_bounds_for(x0)
        k = path.h1.shape[0]
        active = 0
        for _ in range(10):
            z, lam = _random_plan_and_multipliers(rng, k, 0.3)
            rho = 10.0 ** rng.uniform(1.0, 4.0)
            v, g, h = path.augmentation(z, x0, bounds, lam, rho)
            v_n, g_n, h_n = path.augmentation_numpy(z, x0, bounds, lam, rho)
            assert v == pytest.approx(v_n, rel=1e-12, abs=1e-12)
            np.testing.assert_allclose(g, g_n, rtol=1e-12, atol=1e-10)
            np.testing.assert_allclose(h, h_n, rtol=1e-12, atol=1e-9)
            assert path.augmentation(z, x0, bounds, lam, rho, derivatives=False) == v
            active += int(np.any(h_n != 0.0))
        assert active >= 5
    assert reach_ocp.path._compiled_augmentation() is None   # 99 points: numpy
    # there, its gradient and Hessian (summed over the active constraints only) against
    # central differences of its value and gradient
    path = reach_ocp.path
    bounds = reach_ocp.path_bounds_for(x0)
    k = path.h1.shape[0]
    checked = 0
    for _ in range(6):
        z, lam = _random_plan_and_multipliers(rng, k, 0.05)
        v, g, h = path.augmentation(z, x0, bounds, lam, 100.0)
        eps = 1e-6
        g_fd = np.array([(path.augmentation(z + eps * e, x0, bounds, lam, 100.0, False)
                          - path.augmentation(z - eps * e, x0, bounds, lam, 100.0, False))
                         / (2 * eps) for e in np.eye(9)])
        h_fd = np.array([(path.augmentation(z + eps * e, x0, bounds, lam, 100.0)[1]
                          - path.augmentation(z - eps * e, x0, bounds, lam, 100.0)[1])
                         / (2 * eps) for e in np.eye(9)])
        scale = max(1.0, np.max(np.abs(h)))
        np.testing.assert_allclose(g, g_fd, rtol=1e-5, atol=1e-5 * max(1.0, np.max(np.abs(g))))
        np.testing.assert_allclose(h, h_fd, rtol=1e-4, atol=1e-4 * scale)
        checked += int(np.any(h != 0.0))
    assert checked >= 4
    # no multiplier and no bound violated: exactly zero, without the constraint array
    sol = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    v, g, h = path.augmentation(sol.z, HANG_3D, reach_ocp.path_bounds_for(HANG_3D),
                                np.zeros((4, k, 4)), 100.0)
    assert v == 0.0 and not g.any() and not h.any()


def test_invalid_problem_data_is_rejected(reach_ocp):
    with pytest.raises(ValueError):
        reach_ocp.solve(HANG_3D[:4], REACH_TARGET, 1.0, 1.0)
    with pytest.raises(ValueError):
        reach_ocp.solve(HANG_3D, REACH_TARGET, np.inf, 1.0)
    with pytest.raises(ValueError):
        reach_ocp.solve(HANG_3D, REACH_TARGET[:2], 1.0, 1.0)


def test_state_at_and_shift_follow_the_plan(reach_ocp):
    sol = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    x_end = np.concatenate([sol.q[-1], sol.qd[-1]])
    assert np.allclose(reach_ocp.state_at(HANG_3D, sol.z, 0.0), HANG_3D, atol=1e-14)
    assert np.allclose(reach_ocp.state_at(HANG_3D, sol.z, 10.0), x_end, atol=1e-12)
    k = 37
    assert np.allclose(reach_ocp.state_at(HANG_3D, sol.z, sol.t[k]),
                       np.concatenate([sol.q[k], sol.qd[k]]), atol=1e-12)
    # the rest of a plan after dt is the cubic with the same final state and tf - dt
    dt = 0.1
    x1 = reach_ocp.state_at(HANG_3D, sol.z, dt)
    z1 = reach_ocp.shift(sol.z, dt)
    for t in (0.0, 0.05, 0.3, sol.tf - dt):
        assert np.allclose(reach_ocp.state_at(x1, z1, t),
                           reach_ocp.state_at(HANG_3D, sol.z, dt + t), atol=1e-12)
    # vectorised over particles
    X0 = np.stack([HANG_3D, x1])
    Z = np.stack([sol.z, z1])
    batch = reach_ocp.state_at(X0, Z, 0.2)
    assert batch.shape == (2, 8)
    assert np.allclose(batch[1], reach_ocp.state_at(x1, z1, 0.2))


def test_solve_batch_from_perturbed_states(reach_ocp):
    sol = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e3, 1e2)
    rng = np.random.default_rng(11)
    dt = 1.0 / 30.0
    x1 = reach_ocp.state_at(HANG_3D, sol.z, 5 * dt)
    X = x1 + np.concatenate([0.01 * np.ones(4), 0.2 * np.ones(4)]) * rng.standard_normal((6, 8))
    warm = np.tile(reach_ocp.shift(sol.z, 5 * dt), (6, 1))
    warm[0] = np.nan  # a row without a plan starts from the standard guess
    Z, ok = reach_ocp.solve_batch(X, REACH_TARGET, 1e3, 1e2, warm=warm)
    assert Z.shape == (6, 9) and ok.all()
    for i in (0, 3):
        single = reach_ocp.solve(X[i], REACH_TARGET, 1e3, 1e2, warm=Z[i])
        assert single.success and np.allclose(single.z, Z[i], atol=1e-7)
        assert reach_ocp.kkt_error(Z[i], X[i], REACH_TARGET, 1e3, 1e2) < 1e-5 * max(
            1.0, single.cost)


def test_batched_exact_solves_are_the_single_solves(punch_ocp):
    # rows with a path bound active and inactive, and one from a poor start: every row
    # follows its own iteration (own multipliers, penalty, damping), so a batch gives each
    # row's result alone
    sol = punch_ocp.solve(HANG_2D, PUNCH_TARGET, 1e4, 10.0 ** 2.5)
    rng = np.random.default_rng(5)
    X = HANG_2D + np.r_[0.02, 0.02, 0.2, 0.2] * rng.standard_normal((5, 4))
    wp = np.array([1e4, 1e4, 1e4, 10.0, 1e4])
    warm = np.tile(sol.z, (5, 1))
    warm[4] = punch_ocp.z_upper - 1e-3
    Z, ok = punch_ocp.solve_batch(X, PUNCH_TARGET, wp, 10.0 ** 2.5, warm=warm)
    assert ok.all()
    for i in range(5):
        zi, oki = punch_ocp.solve_batch(X[i:i + 1], PUNCH_TARGET, wp[i], 10.0 ** 2.5,
                                        warm=warm[i:i + 1])
        assert oki[0] and np.allclose(zi[0], Z[i], rtol=0.0, atol=1e-12)
    # a single problem takes the one-row method (ExactSolver._solve_one): the same iterates,
    # iteration counts, status and multipliers' result as its row in a batch
    solver = punch_ocp.solver
    P = np.stack([punch_ocp.params_vector(X[i], PUNCH_TARGET, wp[i], 10.0 ** 2.5)
                  for i in range(5)])
    batch = solver.solve_rows(warm, P, solver.max_iter)
    for i in range(5):
        one = solver.solve_rows(warm[i:i + 1], P[i:i + 1], solver.max_iter)
        np.testing.assert_allclose(one[0][0], batch[0][i], rtol=0.0, atol=1e-12)
        assert one[3][0] == batch[3][i] and one[4][0] == batch[4][i]
        assert one[5][0] == pytest.approx(batch[5][i], abs=1e-12)
    lo, hi, vmax = punch_ocp.path_bounds_for(X)
    c = punch_ocp.path.constraints_rows(Z, X, lo, hi, vmax)
    for i in range(5):
        assert np.allclose(c[i], punch_ocp.path.constraints(Z[i], X[i], lo[i], hi[i], vmax[i]))
    assert np.min(c) > -1e-5
    # a bound is active in some rows and not in others: the multipliers differ by row
    margin = np.min(c, axis=(1, 2, 3))
    assert np.any(margin < 1e-6) and np.any(margin > 1e-2)


@pytest.mark.parametrize('which', ['reach', 'punch', 'reach-gauss', 'punch-gauss'])
def test_lane_derivatives_are_the_compiled_ones(which, reach_ocp, punch_ocp):
    # the grid points in SIMD lanes (grid_lanes.LaneDerivatives) give the serial map's J, g
    # and H, and its objective, up to the order of the sums, at starts all over the box: on
    # the thesis's grid and on the inverse fit's Gauss rule (a lane block padded with weight 0)
    from ocr_nodes.core.ioc.defaults import CUBIC_POINTS, CUBIC_QUADRATURE
    ocp = reach_ocp if which.startswith('reach') else punch_ocp
    if which.endswith('gauss'):
        ocp = CubicOCP(ocp.arm, action=ocp.action, M=CUBIC_POINTS, quadrature=CUBIC_QUADRATURE)
        assert ocp.M % 4 != 0
    x_rest, target = ((HANG_3D, REACH_TARGET) if which.startswith('reach')
                      else (HANG_2D, PUNCH_TARGET))
    lanes = ocp.lane_derivatives
    assert lanes is not None and lanes.compiled
    rng = np.random.default_rng(4)
    for _ in range(5):
        z = rng.uniform(ocp.z_lower, ocp.z_upper)
        x0 = x_rest + 0.3 * rng.standard_normal(x_rest.size)
        p = ocp.params_vector(x0, target, 10.0 ** rng.uniform(0, 5), 10.0 ** rng.uniform(0, 4))
        j, g, h = ocp._derivatives(z, p)
        jl, gl, hl = lanes(z, p)
        assert jl == pytest.approx(j, rel=1e-12)
        assert lanes.value(z, p) == pytest.approx(ocp._objective(z, p), rel=1e-12)
        np.testing.assert_allclose(gl, g, rtol=1e-11, atol=1e-11 * np.max(np.abs(g)))
        np.testing.assert_allclose(hl, h, rtol=1e-11, atol=1e-11 * np.max(np.abs(h)))


@pytest.mark.parametrize('which', ['reach', 'punch'])
def test_exact_solver_in_c_follows_the_numpy_reference(which, reach_ocp, punch_ocp):
    # the C driver (ExactDriver) runs the numpy methods' rules in their order: the same
    # statuses, iteration counts and violations, iterates equal up to the rounding of the
    # eigen-decomposition (Jacobi rotations against LAPACK); a path bound active in some
    # rows, a poor start, and an iteration limit that stops some rows
    ocp = reach_ocp if which == 'reach' else punch_ocp
    x_rest, target = (HANG_3D, REACH_TARGET) if which == 'reach' else (HANG_2D, PUNCH_TARGET)
    solver = ocp.solver
    assert solver.driver() is not None
    rng = np.random.default_rng(11)
    n = 12
    X = x_rest + np.r_[np.full(ocp.nq, 0.05), np.full(ocp.nq, 1.5)] * rng.standard_normal(
        (n, 2 * ocp.nq))
    wp = 10.0 ** rng.uniform(1.0, 4.5, n)
    P = np.stack([ocp.params_vector(X[i], target, wp[i], 10.0 ** 2.5) for i in range(n)])
    warm = np.stack([initial_guesses(ocp, X[i], target)[0] for i in range(n)])
    warm[0] = ocp.z_upper - 1e-3
    for max_iter in (solver.max_iter, 3):
        fast = solver.solve_rows(warm, P, max_iter)
        ref = solver.solve_rows_numpy(warm, P, max_iter)
        assert list(fast[4]) == list(ref[4])
        np.testing.assert_array_equal(fast[3], ref[3])
        np.testing.assert_allclose(fast[0], ref[0], rtol=0.0, atol=1e-6)
        np.testing.assert_allclose(fast[1], ref[1], rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(fast[5], ref[5], rtol=0.0, atol=1e-8)
        if max_iter == 3:
            assert any(s.startswith('iteration limit (3)') for s in fast[4])
        else:
            assert all(s == 'converged' for s in fast[4])
            # some solutions sit on a path bound, others do not
            assert np.any(fast[5] > 0.0) or np.any(
                np.min(ocp.path.constraints_rows(fast[0], X, *ocp.path_bounds_for(X)),
                       axis=(1, 2, 3)) < 1e-6)
    # one row takes the same C (the numpy one-row method is its reference too)
    one = solver.solve_rows(warm[1:2], P[1:2], solver.max_iter)
    ref_one = solver.solve_rows_numpy(warm[1:2], P[1:2], solver.max_iter)
    assert one[4][0] == ref_one[4][0] and one[3][0] == ref_one[3][0]
    np.testing.assert_allclose(one[0], ref_one[0], rtol=0.0, atol=1e-6)
    # a single problem skips the batch's arrays (solve_z's warm solves): the same numbers
    for max_iter in (solver.max_iter, 3):
        batch = solver.driver()(warm, P, max_iter)
        for i in range(n):
            row = solver.driver().solve_one(warm[i], P[i], max_iter)
            np.testing.assert_array_equal(row[0], batch[0][i])
            assert row[1:] == (batch[1][i], batch[2][i], batch[3][i], batch[4][i], batch[5][i])
    z, j, ok, status, iters = solver.solve_z(X[1], target, wp[1], 10.0 ** 2.5, warm=warm[1])[:5]
    np.testing.assert_array_equal(z, one[0][0])
    assert (j, status, iters) == (one[1][0], one[4][0], one[3][0]) and ok
    # without the driver the solver is the numpy reference
    plain = CubicOCP(ocp.arm, action=ocp.action, use_compiler=False)
    assert plain.solver.driver() is None


def test_path_bounds_hold_at_every_grid_point(punch_ocp):
    sol = punch_ocp.solve(HANG_2D, PUNCH_TARGET, 1e4, 10.0 ** 2.5)
    assert sol.success
    lo, hi, vmax = punch_ocp.path_bounds_for(HANG_2D)
    assert np.all(sol.q >= lo - 1e-5) and np.all(sol.q <= hi + 1e-5)
    assert np.all(np.abs(sol.qd) <= vmax + 1e-5)
    # the velocity bound is active in the swing (it is what limits the final speed)
    assert np.max(np.abs(sol.qd)) > vmax[0] - 1e-3
    # KKT of the bounded problem: projected gradient of the augmented Lagrangian
    assert sol.kkt_error < 1e-5 * max(1.0, abs(sol.cost))


# ---------------------------------------------------------------------------- chapter 2
def test_reach_position_error_trend_fig_2_2(reach_grid):
    err = {k: s.scaled_position_error for k, s in reach_grid.items()}
    assert all(s.success for s in reach_grid.values())
    for b in (0, 1, 2, 3):
        # thesis: 80-90 % of the initial distance at w_p = 1 (ours: about 0.92-0.93)
        assert 0.75 < err[(0, b)] < 0.95
        assert err[(4, b)] < 0.025
        assert all(err[(a + 1, b)] < err[(a, b)] for a in range(4))
    for a in (1, 2, 3, 4):
        # almost independent of w_v
        values = [err[(a, b)] for b in (0, 1, 2, 3)]
        assert max(values) - min(values) < 0.1 * max(values[0], 0.1)


def test_reach_final_speed_trend_fig_2_3(reach_grid):
    speed = {k: s.final_hand_speed for k, s in reach_grid.items()}
    for a in (2, 3, 4):
        assert all(speed[(a, b + 1)] < speed[(a, b)] for b in range(3))
    for a in (3, 4):
        for b in (2, 3):
            assert speed[(a, b)] < 0.002
        assert speed[(a, 0)] > 0.02


def test_reach_paths_are_smooth_slightly_curved_single_peaked(reach_grid):
    for (a, b), sol in reach_grid.items():
        if a < 2:
            continue
        v = np.linalg.norm(sol.hand_velocity, axis=1)
        interior = (v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:])
        assert np.count_nonzero(interior) == 1, (a, b)
        chord = sol.hand[-1] - sol.hand[0]
        rel = sol.hand - sol.hand[0]
        off = np.linalg.norm(rel - np.outer(rel @ chord / (chord @ chord), chord), axis=1)
        curvature = off.max() / np.linalg.norm(chord)
        assert 0.005 < curvature < 0.3, (a, b, curvature)
        # durations and peak speeds in the range of sec. 2.2.3 (0.6-1.2 s; peaks up to
        # 1.3 m/s in the thesis, ours up to about 1.65 m/s)
        assert 0.5 < sol.tf < 1.2 and 0.8 < v.max() < 1.8


def test_inertial_parameters_change_the_reach_little():
    subjects = [(1.6, 65.0), (1.75, 70.0), (1.8, 85.0)]
    paths, durations = [], []
    for height, mass in subjects:
        ocp = CubicOCP(Arm3D(arm_params(height, mass)), action='reach')
        sol = ocp.solve(HANG_3D, REACH_TARGET, 1e4, 1e3)
        assert sol.success
        paths.append(sol.hand)
        durations.append(sol.tf)
    paths = np.array(paths)
    # the hanging hand starts 0.69-0.78 m below the shoulder (arm length 0.44 H), the
    # target is the same: the paths stay within 6 cm of their mean (amplitude 0.6 m)
    spread = np.max(np.linalg.norm(paths - paths.mean(axis=0), axis=2))
    assert spread < 0.06
    assert np.max(np.linalg.norm(paths[:, -1] - REACH_TARGET, axis=1)) < 0.01
    speed = np.array([np.linalg.norm(np.gradient(p, axis=0), axis=1) for p in paths])
    profiles = speed / speed.max(axis=1, keepdims=True)
    assert np.max(np.abs(profiles - profiles.mean(axis=0))) < 0.05
    assert max(durations) - min(durations) < 0.15


def test_punch_regimes_tables_2_1_2_2(punch_ocp):
    def solve(a, b):
        sol = punch_ocp.solve(HANG_2D, PUNCH_TARGET, 10.0 ** a, 10.0 ** b)
        assert sol.success, (a, b, sol.message)
        return sol

    # low w_v: reach-like, at the target (thesis: 0.00-0.03 scaled error)
    low = solve(4, -1)
    assert low.scaled_position_error < 0.02
    assert low.hand[0, 0] - low.hand[:, 0].min() < 1e-3  # no countermovement
    # high w_v: the swinging countermovement at about 5-5.5 m/s (thesis 5.25-5.54),
    # with the hand swung back first and the target given up
    high = solve(4, 2.5)
    assert 4.5 < high.final_hand_velocity_x < 6.0
    assert high.scaled_position_error > 0.6
    assert high.hand[0, 0] - high.hand[:, 0].min() > 0.1
    # very high w_v, any w_p: the speed is capped by the velocity bound (5.5-5.8 m/s)
    top = solve(2, 6)
    assert 5.3 < top.final_hand_velocity_x < 6.0
    # the switch to the swing moves to larger w_v as w_p grows (Table 2.1 diagonal)
    assert solve(2, 1).scaled_position_error > 0.6
    assert solve(4, 1).scaled_position_error < 0.05


# ---------------------------------------------------------------------------- trapezoidal
def test_trapezoidal_transcription_defects_and_bounds():
    arm = Arm2D(arm_params(1.65, 60.0))
    m = 21
    cubic = CubicOCP(arm, action='reach', M=m)
    target = np.array([0.45, -0.3])
    guess = cubic.solve(HANG_2D, target, 1e3, 1e2)
    assert guess.success
    trap = TrapezoidalOCP(arm, action='reach', M=m, tf_max=1.0)
    sol = trap.solve(HANG_2D, target, 1e3, 1e2, warm=guess)
    assert sol.success, sol.message
    assert np.max(np.abs(trap.defects(sol.z, HANG_2D, target, 1e3, 1e2))) < 1e-8
    assert sol.tf <= 1.0 + 1e-8
    assert sum(sol.cost_terms.values()) == pytest.approx(sol.cost, rel=1e-8)
    # the cubic is feasible for (2.4) only up to the trapezoidal discretisation error,
    # and the free transcription finds a cheaper (slower, gravity-driven) motion
    w_cubic = trap.pack(guess.q, guess.qd, guess.u, guess.tf)
    assert 1e-6 < np.max(np.abs(trap.defects(w_cubic, HANG_2D, target, 1e3, 1e2))) < 0.1
    assert sol.cost < guess.cost


# ---------------------------------------------------------------------------- clusters, CLI
def test_lookup_cluster_nearest_cell(tmp_path):
    path = tmp_path / 'cluster_map_reach.json'
    path.write_text(json.dumps({'action': 'reach', 'log_wp': [0.0, 1.0, 2.0],
                                'log_wv': [0.0, 1.5], 'labels': [[0, 1], [2, -1], [3, 4]]}))
    assert lookup_cluster('reach', 0.2, 1.4, path=str(path)) == 1
    assert lookup_cluster('reach', 1.6, 0.0, path=str(path)) == 3
    assert lookup_cluster('reach', 9.0, 9.0, path=str(path)) == 4
    assert lookup_cluster('reach', 1.0, 1.2, path=str(path)) is None  # failed cell
    assert lookup_cluster('reach', 1.0, 1.0, path=str(tmp_path / 'missing.json')) is None


def _simulate(argv):
    from ocr_nodes.commands import simulate
    parser = argparse.ArgumentParser()
    simulate.add_arguments(parser)
    return simulate.run(parser.parse_args(argv))


def test_simulate_json_and_exit_status(capsys, tmp_path):
    assert _simulate(['reach', '--log-wp', '3', '--log-wv', '2', '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    for key in ('t', 'q', 'qd', 'u', 'hand', 'tf', 'scaled_position_error', 'final_hand_speed',
                'final_hand_velocity_x', 'peak_hand_speed', 'cost_terms', 'solve_ms',
                'success', 'cluster', 'model'):
        assert key in out
    assert out['success'] and len(out['t']) == 101 and np.array(out['u']).shape == (101, 4)
    assert set(out['model']) == {'L1', 'L2', 'l1', 'l2', 'm1', 'm2', 'I1', 'I2', 'g'}
    assert np.array(out['model']['I1']).shape == (3, 3)
    assert _simulate(['reach', '--max-iter', '1', '--json']) == 1
    assert json.loads(capsys.readouterr().out)['success'] is False
    for bad in (['--points', '0'], ['--points', '2'], ['--tf-max', '-1'],
                ['--method', 'trapezoidal', '--points', '2']):      # a usage error, no trace
        assert _simulate(['reach', *bad]) == 2
        assert capsys.readouterr().err.startswith('ocr simulate: ')
    bag = tmp_path / 'reach_bag'
    assert _simulate(['punch', '--bag', str(bag), '--rate', '30', '--hold', '0.2']) == 0
    from ocr_nodes.core.files.bags import read_skeleton_bag
    track = read_skeleton_bag(str(bag))
    assert {'r_shoulder', 'r_elbow', 'r_wrist', 'r_hand', 'l_shoulder'} <= set(
        track.joint_names)
    hand = track.joint('r_hand') - track.joint('r_shoulder')
    params = arm_params(1.65, 60.0)
    assert np.allclose(np.linalg.norm(hand - (track.joint('r_elbow')
                                              - track.joint('r_shoulder')), axis=1),
                       params.L2, atol=1e-6)
    assert np.allclose(np.diff(track.times), 1.0 / 30.0, atol=1e-6)


def test_random_starts_are_seeded_and_never_worse(reach_ocp):
    default = reach_ocp.solve(HANG_3D, REACH_TARGET, 1e2, 10.0)
    runs = [reach_ocp.solve(HANG_3D, REACH_TARGET, 1e2, 10.0, n_random=3,
                            rng=np.random.default_rng(5)) for _ in range(2)]
    assert all(r.success for r in runs)
    assert runs[0].starts == default.starts + 3
    assert np.array_equal(runs[0].z, runs[1].z)
    assert runs[0].cost <= default.cost + 1e-9 * max(1.0, abs(default.cost))
    with pytest.raises(ValueError):
        reach_ocp.solve(HANG_3D, REACH_TARGET, 1e2, 10.0, n_random=2)
