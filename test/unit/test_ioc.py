"""
Inverse optimal control (thesis ch. 3): torques, the KKT least squares, weight recovery.

Data come from the project's forward solvers (CubicOCP: the cubic parameterisation of
sec. 2.1.1; TrapezoidalOCP: the full transcription (2.3)-(2.4)), sampled as a tracker would
(skeleton joints in a rotated, translated world frame) and fitted through the whole path.
"""
import contextlib
import dataclasses
import io
import json
import math

import numpy as np
from ocr_nodes.core.files.bags import read_skeleton_bag, SkeletonTrack, write_skeleton_bag
from ocr_nodes.core.ioc.defaults import CUBIC_POINTS, CUBIC_QUADRATURE
from ocr_nodes.core.ioc.diagnostics import diagnostics, nnls_small
from ocr_nodes.core.ioc.fit import fit_angles, FitError, models
from ocr_nodes.core.ioc.kkt import KKTIOC
from ocr_nodes.core.ioc.track import fit_all_movements, fit_track
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.pinocchio_reference import build_model_2d, build_model_3d
from ocr_nodes.core.ocp.cubic import cubic_coefficients, CubicOCP
from ocr_nodes.core.ocp.solution import CubicFit
from ocr_nodes.core.ocp.sweep import default_problem
from ocr_nodes.core.ocp.trapezoidal import TrapezoidalOCP
from ocr_nodes.core.sim.tracker import skeleton_track
import pinocchio as pin
import pytest
from scipy.optimize import lsq_linear, nnls

REACH_SUBJECT = (1.75, 70.0)
PUNCH_SUBJECT = (1.65, 60.0)


@pytest.fixture(scope='module')
def reach():
    arm, cubic, kkt = models('reach', *REACH_SUBJECT)
    return arm, CubicOCP(arm, 'reach'), kkt


@pytest.fixture(scope='module')
def punch():
    arm, cubic, kkt = models('punch', *PUNCH_SUBJECT)
    return arm, CubicOCP(arm, 'punch'), kkt


def forward_cubic(ocp, action, log_wp, log_wv):
    """Solve the forward problem; return the solution and its cubic (q0, qd0, b2, b3, tf)."""
    x0, target = (np.asarray(v, dtype=float) for v in default_problem(action))
    sol = ocp.solve(x0, target, 10.0 ** log_wp, 10.0 ** log_wv)
    assert sol.success, sol.message
    q0, v0, b2, b3, tf = cubic_coefficients(x0, sol.z, ocp.nq)
    fit = CubicFit(q0=q0, qd0=v0 / tf, z=np.r_[b2, b3, tf], rms=np.zeros(ocp.nq))
    return sol, fit, target


def track_of(arm, fit, rate=60.0, noise=0.0, rng=None):
    """Skeleton track of a cubic motion (report-ioc's tracker), stamps 50 s after the times."""
    track, hold = skeleton_track(arm, fit, rate, noise, rng)
    return dataclasses.replace(track, stamps=track.stamps + 50.0), hold


# ----------------------------------------------------------------------------- torques
@pytest.mark.parametrize('action', ['reach', 'punch'])
def test_fit_torques_match_pinocchio_rnea(action, reach, punch):
    arm, ocp, _ = reach if action == 'reach' else punch
    params = arm.params
    _, fit, target = forward_cubic(ocp, action, 3.0, 1.0)
    track, hold = track_of(arm, fit)
    res = fit_track(track, action, target if action == 'reach' else [target[0], 0, target[1]],
                    *(REACH_SUBJECT if action == 'reach' else PUNCH_SUBJECT),
                    movement='window', start=hold, end=hold + fit.tf, method='cubic')
    model = build_model_3d(params) if action == 'reach' else build_model_2d(params)
    data = model.createData()
    u_pin = np.array([pin.rnea(model, data, q, qd, qdd)
                      for q, qd, qdd in zip(res.q, res.qd, res.qdd)])
    np.testing.assert_allclose(res.u, u_pin, rtol=1e-9, atol=1e-9 * np.max(np.abs(u_pin)))
    # the cubic fitted to the tracked directions is the forward solution's own
    np.testing.assert_allclose(res.extra['q_cubic'], forward_cubic(ocp, action, 3.0, 1.0)[0].q,
                               atol=1e-6)


# ----------------------------------------------------------------------------- KKT LS
def _smoothed_system(reach):
    arm, ocp, kkt = reach
    sol, fit, target = forward_cubic(ocp, 'reach', 2.0, 1.5)
    x = np.concatenate([sol.q, sol.qd], axis=1)
    return kkt, kkt.assemble(x, sol.u, sol.tf, target)


def test_kkt_elimination_equals_dense_least_squares(reach):
    kkt, system = _smoothed_system(reach)
    g, r, lam_of = KKTIOC.reduce(system)
    dense = np.concatenate([system.a_psi, system.a_lam.toarray()], axis=1)
    # second implementation: bounded least squares on the full dense system
    lb = np.r_[0.0, 0.0, np.full(dense.shape[1] - 2, -np.inf)]
    full = lsq_linear(dense, system.rhs, bounds=(lb, np.inf), method='bvls', tol=1e-14)
    psi = nnls_small(g, r)
    np.testing.assert_allclose(psi, full.x[:2], rtol=1e-6)
    np.testing.assert_allclose(lam_of(psi), full.x[2:], rtol=1e-5,
                               atol=1e-7 * np.max(np.abs(full.x[2:])))
    # the reduced residual is the full residual at the optimal multipliers
    res_full = dense @ np.r_[psi, lam_of(psi)] - system.rhs
    np.testing.assert_allclose(g @ psi - r, res_full, atol=1e-9 * np.linalg.norm(r))
    # rows: costate (M-1) 2nq, control M nq, terminal 1; unknowns 2 + (M-1) 2nq
    assert dense.shape == (100 * 8 + 101 * 4 + 1, 2 + 100 * 8)


def test_kkt_recovers_weights_from_trapezoidal_transcription(reach):
    arm, ocp, kkt = reach
    sol, _, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    x0 = np.asarray(default_problem('reach')[0], dtype=float)
    trap = TrapezoidalOCP(arm, 'reach', tf_max=4.0).solve(x0, target, 1e3, 1e2, warm=sol)
    assert trap.success and trap.tf < 4.0 - 1e-3       # t_f interior: (3.10) holds
    est = kkt.estimate(np.concatenate([trap.q, trap.qd], axis=1), trap.u, trap.tf, target)
    assert abs(est.log10_wp - 3.0) < 1e-4 and abs(est.log10_wv - 2.0) < 1e-4
    for name in ('state', 'costate', 'control', 'terminal'):
        assert est.residuals[name] < 1e-6
    # the same estimator on the cubic solution of the same weights is biased (thesis
    # Table 3.1): the cubic optimum does not satisfy the trapezoidal KKT conditions
    biased = kkt.estimate(np.concatenate([sol.q, sol.qd], axis=1), sol.u, sol.tf, target)
    assert biased.residuals['costate'] > 1e-3
    assert abs(biased.log10_wv - 2.0) > 0.5


def test_nnls_small_matches_scipy():
    rng = np.random.default_rng(0)
    for _ in range(50):
        g = rng.standard_normal((9, 2))
        r = rng.standard_normal(9)
        np.testing.assert_allclose(nnls_small(g, r), nnls(g, r)[0], atol=1e-12)


# ----------------------------------------------------------------------------- recovery
@pytest.mark.parametrize('log_w', [(3.0, 0.0), (2.0, 1.5), (0.5, 2.0), (3.5, 3.0)])
def test_cubic_method_recovers_reach_weights_through_the_tracker_path(log_w, reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', *log_w)
    track, hold = track_of(arm, fit, rate=30.0)
    res = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window', start=hold,
                    end=hold + fit.tf, method='cubic')
    assert res.success
    assert abs(res.log10_wp - log_w[0]) < 2e-3
    assert abs(res.log10_wv - log_w[1]) < 2e-3
    assert res.wp_identifiable and res.wv_identifiable


@pytest.mark.parametrize('log_w', [(3.0, 0.0), (2.0, 0.5), (5.0, 1.0)])
def test_cubic_method_recovers_punch_weights(log_w, punch):
    arm, ocp, _ = punch
    _, fit, target = forward_cubic(ocp, 'punch', *log_w)
    track, hold = track_of(arm, fit, rate=60.0)
    res = fit_track(track, 'punch', [target[0], 0.0, target[1]], *PUNCH_SUBJECT,
                    movement='window', start=hold, end=hold + fit.tf, method='cubic')
    assert abs(res.log10_wp - log_w[0]) < 2e-3
    assert abs(res.log10_wv - log_w[1]) < 2e-3
    # the forward solver's final-velocity bound is active: without its multiplier the
    # stationarity conditions do not hold and the estimate is off
    assert any('vmax' in name for name in res.extra['active_bounds'])


def test_ml_method_noise_free_equals_truth_and_noisy_recovers_wp(reach):
    arm, ocp, _ = reach
    # the fit's own forward model (Gauss-Legendre energy): the weights come back exactly
    _, own, target = forward_cubic(models('reach', *REACH_SUBJECT)[1].forward_solver(),
                                   'reach', 3.0, 2.0)
    track, hold = track_of(arm, own, rate=60.0)
    res = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window', start=hold,
                    end=hold + own.tf)
    assert res.method == 'ml'
    assert abs(res.log10_wp - 3.0) < 2e-3 and abs(res.log10_wv - 2.0) < 2e-3
    # the thesis's discretisation (101-point trapezoid, 6e-5 off the integral the fit's
    # rule computes to 1e-8): within issue #14's 0.05 decade
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    track, hold = track_of(arm, fit, rate=60.0)
    res = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window', start=hold,
                    end=hold + fit.tf)
    assert abs(res.log10_wp - 3.0) < 0.05 and abs(res.log10_wv - 2.0) < 0.05
    rng = np.random.default_rng(11)
    track, hold = track_of(arm, fit, rate=60.0, noise=0.01, rng=rng)
    noisy = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window', start=hold,
                      end=hold + fit.tf)
    assert noisy.success
    assert abs(noisy.log10_wp - 3.0) < 0.6          # spread at 1 cm noise: see report-ioc


def test_ml_punch_refits_on_the_branch_the_forward_model_predicts(punch):
    # Table 3.6's (10^4, 10^3): the optimal punch ends with both joint velocities at -qd_max;
    # the linear estimate explains the same motion to < 1 um with weights (~10^2.5, 10^1.5)
    # at which that motion is only a local optimum (the forward model predicts the +qd_max
    # branch there). The fit must end on the predicted branch, and say that the weights
    # are not identifiable: with every final velocity and a path bound at its limit the
    # motion does not change with them.
    arm = punch[0]
    ocp = models('punch', *PUNCH_SUBJECT)[1].forward_solver()     # the fit's own model
    sol, fit, target = forward_cubic(ocp, 'punch', 4.0, 3.0)
    assert np.all(sol.z[2:4] < 0.0)
    track, hold = track_of(arm, fit, rate=60.0)
    target3 = [target[0], 0.0, target[1]]
    res = fit_track(track, 'punch', target3, *PUNCH_SUBJECT, start=hold, end=hold + fit.tf,
                    method='ml', movement='window')
    lin = res.extra['linear']
    assert abs(lin['log10_wp'] - 4.0) > 0.5                         # the wrong branch's
    other = ocp.solve(sol.x0, target, 10.0 ** lin['log10_wp'], 10.0 ** lin['log10_wv'])
    assert other.success and np.all(other.z[2:4] > 0.0)
    assert res.extra['ml']['globally_optimal'] is True
    assert res.extra['ml']['restarts'] >= 1
    assert abs(res.log10_wp - 4.0) < 0.02 and abs(res.log10_wv - 3.0) < 0.02
    assert 'not identifiable: w_p, w_v' in res.message


def test_identifiability_flag_when_the_hand_ends_on_the_target(reach):
    arm, ocp, _ = reach
    sol, fit, _ = forward_cubic(ocp, 'reach', 3.0, 2.0)
    on_target = sol.hand[-1]              # grad h_p = 0: w_p has no effect on the equations
    cubic = models('reach', *REACH_SUBJECT)[1]
    est = cubic.estimate(fit, on_target)
    assert not est.wp_identifiable and est.w_p == 0.0
    assert 'not identifiable: w_p' in est.message
    g, r, _, _ = cubic.system(fit, on_target)
    assert np.linalg.norm(g[:, 0]) < 1e-12 * np.linalg.norm(r)
    d = diagnostics(g, r, np.array([1e3, 1e2]))      # even at the true weights
    assert not d['identifiable'][0]


# ----------------------------------------------------------------------------- bad input
def test_bad_inputs_raise_fit_error(reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    track, hold = track_of(arm, fit, rate=30.0)
    with pytest.raises(FitError, match='unknown action'):
        fit_track(track, 'wave', target)
    with pytest.raises(FitError, match='unknown method'):
        fit_track(track, 'reach', target, method='magic')
    with pytest.raises(FitError, match='outside the bag'):
        fit_track(track, 'reach', target, start=100.0, end=101.0)
    with pytest.raises(FitError, match='outside the bag'):
        fit_track(track, 'reach', target, start=-5.0)
    with pytest.raises(FitError, match='outside the bag'):
        fit_track(track, 'reach', target, start=0.0, end=track.times[-1] + 1.0)
    with pytest.raises(FitError, match='too few frames'):
        fit_track(track, 'reach', target, movement='window', start=hold, end=hold + 0.1)
    with pytest.raises(FitError, match='bad window'):
        fit_track(track, 'reach', target, start=2.0, end=1.0)
    with pytest.raises(FitError, match='beyond the reach'):
        fit_track(track, 'reach', [3.0, 0.0, 0.0])
    with pytest.raises(FitError, match='no movement'):
        still = SkeletonTrack(**{**track.__dict__,
                                 'positions': np.repeat(track.positions[:1], len(track), 0)})
        fit_track(still, 'reach', target)
    nan_track = SkeletonTrack(**{**track.__dict__, 'positions': track.positions.copy()})
    nan_track.positions[3:12, 1] = np.nan                   # elbow lost in 9 of ~21 frames
    with pytest.raises(FitError, match='NaN'):
        fit_track(nan_track, 'reach', target)
    inf_track = SkeletonTrack(**{**track.__dict__, 'positions': track.positions.copy()})
    inf_track.positions[5, 3] = np.inf
    with pytest.raises(FitError, match='infinite'):
        fit_track(inf_track, 'reach', target)
    with pytest.raises(FitError, match='target'):
        fit_track(track, 'reach', [np.nan, 0.0, 0.0])
    with pytest.raises(FitError):
        fit_angles(np.arange(3.0), np.zeros((3, 4)), 1.0, 'reach', target)
    # a few missing frames are dropped, not fatal
    few = SkeletonTrack(**{**track.__dict__, 'positions': track.positions.copy()})
    few.positions[4, 1] = np.nan
    res = fit_track(few, 'reach', target, movement='window', start=hold, end=hold + fit.tf,
                    method='cubic')
    assert res.frames == len(track) - 1 and res.extra['dropped_frames'] == 1


# ----------------------------------------------------------------------------- CLI
def test_ocr_fit_command_on_a_bag(tmp_path, reach, capsys):
    from ocr_nodes.cli import main
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 2.0, 1.5)
    track, hold = track_of(arm, fit, rate=30.0)
    joints = {n: track.positions[:, j] for j, n in enumerate(track.joint_names)}
    bag = str(tmp_path / 'reach_bag')
    write_skeleton_bag(bag, track.times, joints)
    # bag times count from the first message; the whole bag is the window
    argv = ['fit', bag, '--action', 'reach', '--target', *map(str, target), '--json',
            '--height', str(REACH_SUBJECT[0]), '--mass', str(REACH_SUBJECT[1])]
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out['log10_wp'] - 2.0) < 0.05 and abs(out['log10_wv'] - 1.5) < 0.05
    assert out['segment']['kind'] == 'outward' and len(out['movements']) == 1
    assert out['ml']['converged'] and not any(out['ml']['at_bound'])
    assert set(out['residuals']) == {'state', 'costate', 'control', 'terminal'}
    assert out['success'] and out['fit_ms'] > 0.0
    assert main(['fit', str(tmp_path / 'missing'), '--action', 'reach', '--target', '0', '0',
                 '0']) == 1
    assert 'ocr fit:' in capsys.readouterr().err


def test_the_subject_comes_from_the_tracked_arm_unless_given(reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 2.0, 1.5)
    track, hold = track_of(arm, fit, rate=30.0)
    res = fit_track(track, 'reach', target, height=None, mass=0, movement='window', start=hold,
                    end=hold + fit.tf, method='cubic')
    assert arm.params == arm_params(*REACH_SUBJECT)
    assert res.subject['source'] == 'track'
    assert res.subject['height_m'] == pytest.approx(REACH_SUBJECT[0], abs=0.005)
    assert res.subject['mass_kg'] == arm_params(*REACH_SUBJECT).mass and not res.warnings
    assert abs(res.log10_wp - 2.0) < 2e-3
    tall = fit_track(track, 'reach', target, height=1.95, movement='window', start=hold,
                     end=hold + fit.tf, method='cubic')
    assert tall.subject['source'] == 'given' and len(tall.warnings) == 2
    assert 'upper arm' in tall.warnings[0] and 'warning:' in tall.message


def test_ioc_benchmark_runs_and_reports_its_figures(capsys):
    # `ocr bench ioc` had no test and broke on a renamed helper; the quick run (~5 s)
    from argparse import Namespace

    from ocr_nodes.bench.ioc import run_benchmark
    out = run_benchmark(Namespace(quick=True, seed=0, json=False))
    assert 'goal: a warm fit <= 100 ms' in capsys.readouterr().out
    assert out['fit_ms'] and all(ms > 0.0 for row in out['fit_ms'].values()
                                 for ms in row.values())
    assert out['least_squares_ms']


def test_the_estimators_numeric_calls_are_its_casadi_functions():
    # the fit calls its CasADi functions on preallocated buffers (codegen.numeric): the
    # same numbers as the converting call, in arrays the caller owns
    import casadi as ca
    from ocr_nodes.core.codegen import numeric
    _, cubic, _ = models('reach', *REACH_SUBJECT)
    rng = np.random.default_rng(3)
    v = np.r_[rng.normal(0.0, 0.3, 16), np.log(0.8)]
    cases = [(cubic.f_all, (v, np.array([1e3, 10.0]), np.array([0.3, -0.2, 0.1]))),
             (cubic.f_endpoint, (v, rng.normal(size=9))),
             (cubic.f_path_state, (v, 0.3, rng.normal(size=8)))]
    for fun, args in cases:
        call = cubic._numeric[fun.name()]
        first = call(*args)
        expected = [np.asarray(out) for out in fun(*args)]
        assert all(np.array_equal(a, b) and a.shape == b.shape
                   for a, b in zip(first, expected))
        call(*[np.asarray(a) * 1.1 for a in args])           # does not overwrite `first`
        assert all(np.array_equal(a, b) for a, b in zip(first, expected))
    # a sparse output falls back to the converting call
    x = ca.SX.sym('x', 2)
    sparse = ca.Function('sparse', [x], [ca.jacobian(ca.vertcat(x[0] ** 2, x[1]), x)])
    np.testing.assert_array_equal(numeric(sparse)(np.array([3.0, 1.0]))[0],
                                  [[6.0, 0.0], [0.0, 1.0]])


def test_concurrent_fits_are_those_of_one_fit_alone(reach):
    # the estimator node serves requests from several threads; the fits share solvers
    # (CasADi functions and their work memory) and must answer as each would alone
    import threading
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 1.5)
    track, _ = track_of(arm, fit, rate=30.0, noise=0.01, rng=np.random.default_rng(4))
    alone = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window')
    out = [None] * 6

    def work(k):
        out[k] = fit_track(track, 'reach', target, *REACH_SUBJECT, movement='window')

    threads = [threading.Thread(target=work, args=(k,)) for k in range(len(out))]
    for th in threads:
        th.start()
    for th in threads:
        th.join()
    assert all((r.log10_wp, r.log10_wv) == (alone.log10_wp, alone.log10_wv) for r in out)
    assert all(r.extra['ml']['solves'] == alone.extra['ml']['solves'] for r in out)


def _simulated_bag(tmp_path, log_w, target, capsys, extra=()):
    from ocr_nodes.cli import main
    bag = tmp_path / f'reach_{log_w[0]}_{log_w[1]}'
    assert main(['simulate', 'reach', '--log-wp', str(log_w[0]), '--log-wv', str(log_w[1]),
                 '--target', *map(str, target), '--bag', str(bag), *extra]) == 0
    capsys.readouterr()
    return bag


@pytest.mark.parametrize('log_w', [(3.0, 1.0), (2.0, 2.5), (3.5, 0.0), (3.5, 2.5)])
def test_a_whole_simulated_bag_is_fitted_on_its_detected_movement(log_w, tmp_path, capsys):
    # ocr simulate --bag: 0.5 s of rest, the reach, 0.5 s of rest; `ocr fit` on the whole
    # bag once took t_f as the length of the bag and gave other clusters. The shipped map's
    # problem (start, target, subject), so that the truth's cluster is known
    from ocr_nodes.cli import main
    from ocr_nodes.core.ocp.clusters import lookup_cluster
    target = default_problem('reach')[1]
    bag = _simulated_bag(tmp_path, log_w, target, capsys)
    assert main(['fit', str(bag), '--action', 'reach', '--target', *map(str, target),
                 '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out['log10_wp'] - log_w[0]) < 0.05 and abs(out['log10_wv'] - log_w[1]) < 0.05
    assert out['success'] and out['ml']['converged']
    assert out['segment']['start_s'] == pytest.approx(0.5, abs=1 / 30 + 1e-6)
    assert out['subject']['source'] == 'track' and not out['warnings']
    assert out['cluster'] == lookup_cluster('reach', *log_w)
    assert out['cluster_map'].startswith('cluster map')


@pytest.mark.parametrize('rate', [7.0, 120.0])
def test_whole_bags_at_the_tracker_and_the_mocap_rates(rate, tmp_path, capsys):
    # the fit starts where the speed flank at the onset, extrapolated, reaches zero: one
    # frame before the 5 % crossing was right at 30 Hz only (at 120 Hz it started a frame
    # late and put w_v at its bound)
    from ocr_nodes.cli import main
    target = default_problem('reach')[1]
    log_w = (3.5, 2.5)
    bag = _simulated_bag(tmp_path, log_w, target, capsys, extra=('--rate', str(rate)))
    assert main(['fit', str(bag), '--action', 'reach', '--target', *map(str, target),
                 '--json']) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out['log10_wp'] - log_w[0]) < 0.05 and abs(out['log10_wv'] - log_w[1]) < 0.05
    assert out['segment']['start_s'] == pytest.approx(0.5, abs=1 / rate + 1e-6)


def test_a_cluster_only_on_a_map_of_the_fits_problem(tmp_path, capsys, monkeypatch):
    # the shipped map was built for one subject, start and target: a fit elsewhere gets no
    # cluster, unless a map is built for its problem (cached)
    from ocr_nodes.cli import main
    monkeypatch.setenv('OCR_CACHE_DIR', str(tmp_path / 'cache'))
    target = (0.45, -0.15, -0.25)
    bag = _simulated_bag(tmp_path, (3.0, 1.0), target, capsys)
    argv = ['fit', str(bag), '--action', 'reach', '--target', *map(str, target), '--json']
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert out['cluster'] is None and 'the map is for the target' in out['cluster_map']
    assert main(argv + ['--build-map']) == 0
    built = json.loads(capsys.readouterr().out)
    assert built['cluster'] is not None and built['cluster_map'].startswith('cluster map')
    assert list((tmp_path / 'cache' / 'cluster_maps').glob('*.json'))


def test_every_movement_of_a_window_and_the_chosen_one(tmp_path, capsys):
    from ocr_nodes.core.files.bags import read_skeleton_bag
    target = (0.45, -0.15, -0.25)
    bag = _simulated_bag(tmp_path, (3.0, 1.0), target, capsys)
    track = read_skeleton_bag(bag)
    # the reach, then the same frames played backwards: a return to rest
    joints = {n: np.concatenate([track.positions[:, j], track.positions[::-1, j]])
              for j, n in enumerate(track.joint_names)}
    times = np.arange(2 * len(track)) / 30.0
    both = tmp_path / 'reach_and_return'
    write_skeleton_bag(str(both), times, joints)
    track = read_skeleton_bag(both)
    results = fit_all_movements(track, 'reach', target)
    assert [r.segment['kind'] for r in results] == ['outward', 'return']
    assert results[0].success and abs(results[0].log10_wp - 3.0) < 0.05
    chosen = fit_track(track, 'reach', target)               # ends nearest the target
    assert chosen.segment == results[0].segment
    second = fit_track(track, 'reach', target, movement=1)
    assert second.segment == results[1].segment
    with pytest.raises(FitError, match='2 found'):
        fit_track(track, 'reach', target, movement=2)


def test_a_hand_ending_on_its_target_fails_honestly(reach, tmp_path, capsys):
    # the hand ends exactly on the target: w_p has no finite best value (any larger w_p
    # fits as well); the fit must say so and `ocr fit` exit 1, not report success
    from ocr_nodes.cli import main
    arm, ocp, _ = reach
    sol, fit, _ = forward_cubic(ocp, 'reach', 3.0, 2.0)
    track, hold = track_of(arm, fit, rate=30.0)
    res = fit_track(track, 'reach', sol.hand[-1], *REACH_SUBJECT, movement='window')
    assert not res.success and 'bound' in res.message
    joints = {n: track.positions[:, j] for j, n in enumerate(track.joint_names)}
    bag = str(tmp_path / 'on_target')
    write_skeleton_bag(bag, track.times - track.times[0], joints)
    code = main(['fit', bag, '--action', 'reach', '--target', *map(str, sol.hand[-1]),
                 '--movement', 'window', '--json'])
    out = json.loads(capsys.readouterr().out)
    assert code == 1 and not out['success'] and any(out['ml']['at_bound'])


def _rotated_track(arm, fit, arm_yaw_deg=0.0, torso_turn_deg=0.0, rate=60.0, rest_s=0.4):
    """
    Return a track of a motion with the arm turned about the shoulder and a turning torso.

    The arm moves in a plane turned by ``arm_yaw_deg`` about the shoulder's vertical; the
    torso turns by ``torso_turn_deg`` during the motion; ``rest_s`` of stillness around it.
    """
    from ocr_nodes.core.sim.tracker import body_points
    t = np.arange(0.0, fit.tf + 1e-9, 1.0 / rate)
    t = np.r_[t, fit.tf] if t[-1] < fit.tf - 1e-9 else t       # the final posture too
    n_rest = int(rest_s * rate)
    q = fit.evaluate(t)[0]
    q = np.concatenate([np.repeat(q[:1], n_rest, 0), q, np.repeat(q[-1:], n_rest, 0)])
    pts = body_points(arm, q)
    turn = np.radians(torso_turn_deg) * np.clip((np.arange(len(q)) - n_rest) / len(t), 0, 1)
    out = {}
    for name, p in pts.items():
        yaw = turn + (np.radians(arm_yaw_deg) if name in ('r_elbow', 'r_wrist', 'r_hand')
                      else 0.0)
        c, s = np.cos(yaw), np.sin(yaw)
        out[name] = np.stack([c * p[:, 0] - s * p[:, 1], s * p[:, 0] + c * p[:, 1],
                              p[:, 2]], axis=1) + [1.0, 0.5, 1.3]
    names = tuple(out)
    times = np.r_[np.arange(n_rest) / rate, rest_s + t, rest_s + fit.tf
                  + np.arange(1, n_rest + 1) / rate]
    track = SkeletonTrack(times=times, stamps=times, joint_names=names,
                          positions=np.stack([out[k] for k in names], axis=1),
                          confidences=np.full((len(q), len(names)), np.nan), body_id='0',
                          frame_id='world', topic='/skeleton')
    return track


def test_a_punch_is_fitted_in_its_own_plane(punch):
    # a jab 40 degrees to the left of straight ahead: the planar arm in the punch's vertical
    # plane, the target projected into it, nothing dropped
    arm, ocp, _ = punch
    _, fit, target = forward_cubic(ocp, 'punch', 3.0, 0.5)
    yaw = np.radians(40.0)
    track = _rotated_track(arm, fit, arm_yaw_deg=40.0)
    target3 = [target[0] * np.cos(yaw), target[0] * np.sin(yaw), target[1]]
    res = fit_track(track, 'punch', target3, *PUNCH_SUBJECT)
    assert res.segment['punch_plane_deg'] == pytest.approx(40.0, abs=1.0)
    assert abs(res.log10_wp - 3.0) < 0.1 and abs(res.log10_wv - 0.5) < 0.1
    assert not res.warnings
    straight = fit_track(track, 'punch', [target[0], 0.0, target[1]], *PUNCH_SUBJECT)
    assert any('beside the plane of the punch' in w for w in straight.warnings)


def test_a_turning_torso_is_flagged(reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    still = fit_track(_rotated_track(arm, fit), 'reach', target, *REACH_SUBJECT)
    assert not any('torso' in w for w in still.warnings)
    turning = fit_track(_rotated_track(arm, fit, torso_turn_deg=30.0), 'reach', target,
                        *REACH_SUBJECT)
    assert any('turns 30 degrees' in w for w in turning.warnings)
    assert turning.segment['torso_turn_deg'] == pytest.approx(30.0, abs=2.0)


def test_a_movement_slower_than_the_model_is_flagged(reach):
    # the model's duration is set by gravity and inertia, not by its weights: the same
    # reach played 1.6 times slower cannot be explained by any (w_p, w_v) of eq. (2.7)
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    track, _ = track_of(arm, fit, rate=60.0)
    own = fit_track(track, 'reach', target, *REACH_SUBJECT)
    assert not any('timing' in w for w in own.warnings)
    assert 0.8 < own.segment['tf'] / own.segment['model_tf'] < 1.1
    t0 = track.times[0]
    slow = dataclasses.replace(track, times=t0 + 1.6 * (track.times - t0),
                               stamps=track.stamps[0] + 1.6 * (track.stamps - track.stamps[0]))
    res = fit_track(slow, 'reach', target, *REACH_SUBJECT)
    assert res.segment['tf'] / res.segment['model_tf'] > 1.3
    assert any('timing is not explained' in w for w in res.warnings)
    assert 'timing is not explained' in res.message
    # the linear methods fit a free cubic: no model plan to compare with
    assert fit_track(slow, 'reach', target, *REACH_SUBJECT, method='cubic').segment[
        'model_tf'] is None


def test_a_fit_to_the_rounding_of_the_data_is_converged(tmp_path, capsys):
    # this noise-free reach of the fit's own model, cut to its motion, is fitted to 1e-10
    # m; the damped steps then cannot lower the misfit, which once left the fit 'not
    # converged' and failed
    from ocr_nodes.cli import main
    target = (0.40, -0.05, -0.20)
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        assert main(['simulate', 'reach', '--log-wp', '1.5', '--log-wv', '1.5', '--target',
                     *map(str, target), '--bag', str(tmp_path / 'b'), '--json',
                     '--quadrature', CUBIC_QUADRATURE, '--points', str(CUBIC_POINTS)]) == 0
    tf = json.loads(out.getvalue())['tf']
    track = read_skeleton_bag(tmp_path / 'b')
    res = fit_track(track, 'reach', target, start=0.5, end=0.5 + tf)
    assert res.extra['ml']['misfit_rms'] < 1e-9 and res.extra['ml']['converged']
    assert res.success and abs(res.log10_wp - 1.5) < 1e-3 and abs(res.log10_wv - 1.5) < 1e-3


@pytest.mark.parametrize('action,log_w', [('reach', (3.0, 2.0)), ('punch', (4.0, 3.0))])
def test_ml_sensitivities_equal_finite_differences_of_forward_solves(action, log_w):
    # dz*/dp of the fit's outer Jacobian against re-solved forward problems: the optimal
    # punch ends at its velocity bounds and a path bound (the implicit-function theorem
    # must hold them; without them it was off by O(1) in every column), the reach at none
    from ocr_nodes.core.ioc.ml import MLRefinement
    subject = REACH_SUBJECT if action == 'reach' else PUNCH_SUBJECT
    cubic = models(action, *subject)[1]
    ocp = cubic.forward_solver()
    _, fit, target = forward_cubic(ocp, action, *log_w)
    ref = MLRefinement(cubic, np.linspace(0.0, fit.tf, 20), [], fit, target)
    theta = np.log(10.0) * np.asarray(log_w)
    z = ref.forward(fit.q0, fit.qd0, fit.z, theta)
    n_active = ref.active_constraints(np.r_[fit.q0, fit.qd0,
                                            ref._to_solver_z(fit.q0, fit.qd0, z)])[0].shape[0]
    assert (n_active > 0) == (action == 'punch')
    jr = np.zeros((1, 4 * ocp.nq + 2))
    _, dz_dp = ref.outer_jacobian(ref.derivatives(fit.q0, fit.qd0, z, theta), theta, jr,
                                  fit.q0, fit.qd0, z)
    nq, h = ocp.nq, 1e-6
    fd = np.zeros_like(dz_dp)
    for k in range(dz_dp.shape[1]):
        dp = np.zeros(dz_dp.shape[1])
        dp[k] = h
        z_p = ref.forward(fit.q0 + dp[2:2 + nq], fit.qd0 + dp[2 + nq:], z, theta + dp[:2])
        z_m = ref.forward(fit.q0 - dp[2:2 + nq], fit.qd0 - dp[2 + nq:], z, theta - dp[:2])
        fd[:, k] = (z_p - z_m) / (2.0 * h)
    np.testing.assert_allclose(dz_dp, fd, atol=2e-3 * np.max(np.abs(fd)))


@pytest.mark.parametrize('action', ['reach', 'punch'])
def test_ml_direction_residual_jacobian_equals_finite_differences(action):
    # d r / d (q0, qd0, b2, b3, t_f, onset) of the direction misfit against central
    # differences, with frames before the plan's onset (they see the start posture) and
    # after its t_f (the end posture), a segment lost in some frames (its rows left out)
    # and the planar arm's 2-vectors; the residual rows are the stacked per-segment misfits
    # L (n(q(t)) - n_obs) of the tracked frames
    from ocr_nodes.core.ioc.cubic_fit import direction_function
    from ocr_nodes.core.ioc.ml import MLRefinement
    subject = REACH_SUBJECT if action == 'reach' else PUNCH_SUBJECT
    cubic = models(action, *subject)[1]
    ocp = cubic.forward_solver()
    _, fit, target = forward_cubic(ocp, action, 3.0, 2.0)
    nq = ocp.nq
    rng = np.random.default_rng(5)
    t = np.linspace(0.0, 1.3 * fit.tf, 23)
    dfun = direction_function(nq)
    n_u, n_f = dfun(rng.standard_normal((t.size, nq)), derivatives=False)[:2]
    lost = n_f.copy()
    lost[[2, 9, 10]] = np.nan
    dirs = [(n_u, 0.3, 'upper'), (lost, 0.25, 'fore'), (n_f, 0.27, 'fore')]
    ref = MLRefinement(cubic, t, dirs, fit, target)
    z = fit.z.copy()
    onset = 0.07     # frames 0-1 before it, the last frames after t_f
    r, jac = ref.residual(fit.q0, fit.qd0, z, onset)
    assert r.shape == ((3 * t.size - 3) * n_u.shape[1],) and jac.shape == (r.size, 4 * nq + 2)
    assert np.array_equal(ref.residual(fit.q0, fit.qd0, z, onset, jac=False)[0], r)
    tc = np.clip(t - onset, 0.0, z[-1])
    assert np.sum(t - onset < 0.0) == 2 and np.sum(t - onset > z[-1]) >= 2
    s = tc / z[-1]
    q = fit.q0 + fit.qd0 * tc[:, None] + z[:nq] * s[:, None] ** 2 + z[nq:2 * nq] * s[:, None] ** 3
    m_u, m_f = dfun(q, derivatives=False)[:2]
    keep = ~np.isnan(lost[:, 0])
    np.testing.assert_allclose(r, np.concatenate([(0.3 * (m_u - n_u)).ravel(),
                                                  (0.25 * (m_f - lost))[keep].ravel(),
                                                  (0.27 * (m_f - n_f)).ravel()]), atol=1e-14)
    x = np.concatenate([fit.q0, fit.qd0, z, [onset]])
    h = 1e-6

    def res_at(xx, jac=False, numpy_version=False):
        fun = ref.residual_numpy if numpy_version else ref.residual
        return fun(xx[:nq], xx[nq:2 * nq], xx[2 * nq:4 * nq + 1], xx[-1], jac=jac)

    fd = np.zeros_like(jac)
    for k in range(x.size):
        xp, xm = x.copy(), x.copy()
        xp[k] += h
        xm[k] -= h
        fd[:, k] = (res_at(xp)[0] - res_at(xm)[0]) / (2 * h)
    np.testing.assert_allclose(jac, fd, atol=1e-7)
    # the compiled residual (the fit's) against the numpy reference: numpy's arithmetic in
    # numpy's order, so the same bits wherever numpy's sin and cos are the C library's
    assert ref._compiled_residual.compiled
    angles = np.random.default_rng(0).uniform(-4.0, 4.0, 1000)
    same_trig = all(np.cos(a) == math.cos(a) and np.sin(a) == math.sin(a) for a in angles)
    for x_k in (x, x + 0.01 * rng.standard_normal(x.size), np.r_[x[:-1], 0.0]):
        for with_jac in (True, False):
            c_r, c_j = res_at(x_k, with_jac)
            n_r, n_j = res_at(x_k, with_jac, numpy_version=True)
            assert (c_j is None) == (n_j is None) == (not with_jac)
            pairs = [(c_r, n_r)] + ([(c_j, n_j)] if with_jac else [])
            for got, want in pairs:
                if same_trig:
                    np.testing.assert_array_equal(got, want)
                np.testing.assert_allclose(got, want, rtol=0.0, atol=1e-14)


@pytest.mark.parametrize('frames_off', [-2, 2])
def test_ml_fits_the_onset_of_a_segment_cut_a_frame_or_two_off(frames_off):
    # a segment that starts while the arm still rests (-2) or already moves (+2): with the
    # plan held to start at the segment's first frame this biased w_v by a decade and more,
    # noise-free ((3.5, 2.5) -> (3.66, 0.86) one frame early, w_v at its bound one frame
    # late); the plan's onset is a parameter of the fit, as t_f is
    from ocr_nodes.core.sim.cubic_motion import MAP_SUBJECT, optimal_motion
    sol, fit, target, arm = optimal_motion('reach', 3.5, 2.5, *MAP_SUBJECT['reach'])
    track, hold = skeleton_track(arm, fit, 60.0, 0.0, np.random.default_rng(0), rest_s=0.5)
    res = fit_track(track, 'reach', target, start=hold + frames_off / 60.0,
                    end=hold + fit.tf + 3 / 60.0, movement='window')
    assert res.success and res.wp_identifiable and res.wv_identifiable
    assert abs(res.log10_wp - 3.5) < 1e-3 and abs(res.log10_wv - 2.5) < 1e-3
    onset = res.extra['ml']['onset_shift_s']
    assert onset == pytest.approx(hold - res.segment['start_s'], abs=1e-4)
    assert (onset > 0.0) == (frames_off < 0)
    assert res.to_dict()['ml']['onset_shift_s'] == pytest.approx(onset)
    # held at the segment's start (onset_bounds (0, 0)), the old answer: biased
    held = fit_track(track, 'reach', target, start=hold + frames_off / 60.0,
                     end=hold + fit.tf + 3 / 60.0, movement='window',
                     ml_options={'onset_bounds': (0.0, 0.0)})
    assert held.extra['ml']['onset_shift_s'] == 0.0
    assert abs(held.log10_wv - 2.5) > 0.5


def test_ml_profile_check_flags_a_weight_on_a_plateau():
    # the local standard error (the misfit's curvature at the estimate) says w_v is known
    # to 0.15 decade here (3 mm of noise), but above the estimate the misfit is nearly flat:
    # held at log10 w_v + 0.5, the rest refitted, it rises by less than PROFILE_CHI2; the
    # likelihood-ratio check flags w_v, and w_p, which the motion does determine, passes
    from ocr_nodes.core.ioc.diagnostics import SE_LOG10_MAX
    from ocr_nodes.core.ioc.ml import PROFILE_CHI2
    from ocr_nodes.core.sim.cubic_motion import MAP_SUBJECT, optimal_motion
    sol, fit, target, arm = optimal_motion('reach', 3.0, 0.5, *MAP_SUBJECT['reach'])
    track, _ = skeleton_track(arm, fit, 60.0, 0.003, np.random.default_rng(1), rest_s=0.5)
    res = fit_track(track, 'reach', target)
    prof = res.extra['ml']['profile']
    assert res.success and abs(res.log10_wp - 3.0) < 0.1
    assert res.extra['se_log10'][1] <= SE_LOG10_MAX and prof['w_v'][0] >= PROFILE_CHI2
    assert prof['w_v'][1] < PROFILE_CHI2
    assert not res.wv_identifiable and 'not identifiable: w_v' in res.message
    assert res.wp_identifiable and min(prof['w_p']) >= PROFILE_CHI2
    assert res.to_dict()['ml']['profile_rise']['w_v'][1] == pytest.approx(prof['w_v'][1])
    # noise-free, both weights are determined: the misfit rises by orders of magnitude
    clean, _ = skeleton_track(arm, fit, 60.0, 0.0, np.random.default_rng(1), rest_s=0.5)
    res = fit_track(clean, 'reach', target)
    assert res.success and res.wp_identifiable and res.wv_identifiable
    assert min(res.extra['ml']['profile']['w_v']) > 100 * PROFILE_CHI2


def test_report_ioc_noise_study_counts_every_estimate():
    # the noise study's medians over the successful fits move with the success test; it
    # also gives the median over every fit that returned an estimate
    from ocr_nodes.commands.report_ioc import noise_section, print_noise, TABLES
    section = noise_section('reach', 1, [0.01], [60.0], [REACH_SUBJECT], 'ml', seed=3)
    (key, g), = section['groups'].items()
    assert key == '0.01 m, 60 Hz'
    cells = section['cells']
    assert len(cells) == len(TABLES['reach']) == g['n'] + g['failed']
    fitted = [c for c in cells if 'log10_wp' in c]
    assert g['n_fitted'] == len(fitted) >= g['n']
    errors = [abs(c['log10_wp'] - c['actual'][0]) for c in fitted]
    assert g['median_abs_err_log10_wp_all'] == pytest.approx(float(np.median(errors)))
    ok = [abs(c['log10_wp'] - c['actual'][0]) for c in cells if c['success']]
    assert g['median_abs_err_log10_wp'] == pytest.approx(float(np.median(ok)))
    out = io.StringIO()
    print_noise('reach', section, out)
    assert f"all {g['n_fitted']} estimates: w_p median" in out.getvalue()


def test_report_ioc_calibration_counts_the_trusted_fits():
    # the calibration section: per noise level and weight, the fits called successful with
    # the weight identifiable, those of them off by more than 0.3 decade, and the median
    # |error| / standard error, recomputed here from its cells
    from ocr_nodes.commands.report_ioc import (CALIBRATION_OFF_DECADES, calibration_section,
                                               print_calibration, TABLES)
    section = calibration_section('reach', 1, seed=0, noises=(0.003,))
    cells = section['cells']
    assert len(cells) == len(TABLES['reach'])
    for j, name in enumerate(('w_p', 'w_v')):
        g = section['groups'][f'3 mm, {name}']
        trusted = [c for c in cells if c['success'] and c['identifiable'][j]]
        assert g['n'] == len(cells) and g['success'] == sum(c['success'] for c in cells)
        assert g['trusted'] == len(trusted) <= g['success']
        errors = [abs(c['estimate'][j] - c['actual'][j]) for c in trusted]
        assert g['off'] == sum(e > CALIBRATION_OFF_DECADES for e in errors)
        if trusted:
            assert g['median_z'] == pytest.approx(float(np.median(
                [e / c['se_log10'][j] for e, c in zip(errors, trusted)])))
    assert section['groups']['3 mm, w_p']['trusted'] > 0
    out = io.StringIO()
    print_calibration('reach', section, out)
    assert '3 mm, w_v' in out.getvalue() and 'trusted' in out.getvalue()


def test_ml_onset_at_its_bound_fails_the_fit():
    # a segment that starts farther before the movement than the onset's range
    # (ml.ONSET_SHIFT_S): the onset runs to its bound, the estimate depends on that bound,
    # and the fit says so instead of succeeding; within the range the onset is found (on a
    # grid before the local fit: the misfit is kinked at every frame) and the weights exact
    from ocr_nodes.core.ioc.ml import ONSET_SHIFT_S
    from ocr_nodes.core.sim.cubic_motion import MAP_SUBJECT, optimal_motion
    sol, fit, target, arm = optimal_motion('reach', 3.5, 2.5, *MAP_SUBJECT['reach'])
    track, hold = skeleton_track(arm, fit, 60.0, 1e-9, np.random.default_rng(0), rest_s=0.5)
    res = fit_track(track, 'reach', target, start=hold - 0.2, end=hold + fit.tf + 0.05,
                    movement='window')
    assert res.success and abs(res.log10_wp - 3.5) < 1e-3 and abs(res.log10_wv - 2.5) < 1e-3
    assert 0.0 < res.to_dict()['ml']['onset_shift_s'] < ONSET_SHIFT_S
    # the same segment with the onset's range narrowed to 0.05 s
    res = fit_track(track, 'reach', target, start=hold - 0.2, end=hold + fit.tf + 0.05,
                    movement='window', ml_options={'onset_bounds': (-0.05, 0.05)})
    ml = res.to_dict()['ml']
    assert ml['onset_at_bound'] == 'upper' and ml['onset_shift_s'] == pytest.approx(0.05)
    assert not res.success and "the plan's onset at its upper bound" in res.message
    assert 'profile_rise' not in ml
