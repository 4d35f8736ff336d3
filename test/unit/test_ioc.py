"""
Inverse optimal control (thesis ch. 3): torques, the KKT least squares, weight recovery.

Data come from the project's forward solvers (CubicOCP: the cubic parameterisation of
sec. 2.1.1; TrapezoidalOCP: the full transcription (2.3)-(2.4)), sampled as a tracker would
(skeleton joints in a rotated, translated world frame) and fitted through the whole path.
"""
import dataclasses
import json
import pathlib

import numpy as np
from ocr_nodes.core.files.bags import SkeletonTrack, write_skeleton_bag
from ocr_nodes.core.ioc.cubic_fit import CubicFit
from ocr_nodes.core.ioc.diagnostics import diagnostics, nnls_small
from ocr_nodes.core.ioc.fit import fit_angles, fit_track, FitError, models
from ocr_nodes.core.ioc.kkt import KKTIOC
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.pinocchio_reference import build_model_2d, build_model_3d
from ocr_nodes.core.ocp.cubic import cubic_coefficients, CubicOCP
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
                    start=hold, end=hold + fit.tf, method='cubic')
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
    res = fit_track(track, 'reach', target, *REACH_SUBJECT, start=hold, end=hold + fit.tf,
                    method='cubic')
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
                    start=hold, end=hold + fit.tf, method='cubic')
    assert abs(res.log10_wp - log_w[0]) < 2e-3
    assert abs(res.log10_wv - log_w[1]) < 2e-3
    # the forward solver's final-velocity bound is active: without its multiplier the
    # stationarity conditions do not hold and the estimate is off
    assert any('vmax' in name for name in res.extra['active_bounds'])


def test_ml_method_noise_free_equals_truth_and_noisy_recovers_wp(reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 3.0, 2.0)
    track, hold = track_of(arm, fit, rate=60.0)
    res = fit_track(track, 'reach', target, *REACH_SUBJECT, start=hold, end=hold + fit.tf)
    assert res.method == 'ml'
    assert abs(res.log10_wp - 3.0) < 2e-3 and abs(res.log10_wv - 2.0) < 2e-3
    rng = np.random.default_rng(11)
    track, hold = track_of(arm, fit, rate=60.0, noise=0.01, rng=rng)
    noisy = fit_track(track, 'reach', target, *REACH_SUBJECT, start=hold, end=hold + fit.tf)
    assert noisy.success
    assert abs(noisy.log10_wp - 3.0) < 0.6          # spread at 1 cm noise: see report-ioc


def test_ml_punch_refits_on_the_branch_the_forward_model_predicts(punch):
    # Table 3.6's (10^4, 10^3): the optimal punch ends with both joint velocities at -qd_max;
    # the linear estimate (and the local fit from it) explains the same motion to < 1 um
    # with weights (~10^2.5, 10^1.5) at which that motion is only a local optimum (the
    # forward model predicts the +qd_max branch there). The global check must catch that
    # and refit on the predicted branch.
    arm, ocp, _ = punch
    sol, fit, target = forward_cubic(ocp, 'punch', 4.0, 3.0)
    assert np.all(sol.z[2:4] < 0.0)
    track, hold = track_of(arm, fit, rate=60.0)
    target3 = [target[0], 0.0, target[1]]
    common = {'start': hold, 'end': hold + fit.tf, 'method': 'ml'}
    local = fit_track(track, 'punch', target3, *PUNCH_SUBJECT, **common,
                      ml_options={'global_check': False})
    assert abs(local.log10_wp - 4.0) > 0.5            # the wrong branch
    res = fit_track(track, 'punch', target3, *PUNCH_SUBJECT, **common)   # checked default
    assert res.extra['ml']['globally_optimal'] is True
    assert res.extra['ml']['restarts'] >= 1
    assert abs(res.log10_wp - 4.0) < 0.02 and abs(res.log10_wv - 3.0) < 0.02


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
    with pytest.raises(FitError, match='empty'):
        fit_track(track, 'reach', target, start=100.0, end=101.0)
    with pytest.raises(FitError, match='too few frames'):
        fit_track(track, 'reach', target, start=hold, end=hold + 0.1)
    with pytest.raises(FitError, match='bad segment'):
        fit_track(track, 'reach', target, start=2.0, end=1.0)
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
    res = fit_track(few, 'reach', target, start=hold, end=hold + fit.tf, method='cubic')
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
    # bag times count from the first message; the whole bag is the segment
    argv = ['fit', bag, '--action', 'reach', '--target', *map(str, target), '--json',
            '--method', 'cubic']
    assert main(argv) == 0
    out = json.loads(capsys.readouterr().out)
    assert abs(out['log10_wp'] - 2.0) < 2e-3 and abs(out['log10_wv'] - 1.5) < 2e-3
    assert set(out['residuals']) == {'state', 'costate', 'control', 'terminal'}
    assert out['success'] and out['fit_ms'] > 0.0
    assert main(['fit', str(tmp_path / 'missing'), '--action', 'reach', '--target', '0', '0',
                 '0']) == 1
    assert 'ocr fit:' in capsys.readouterr().err


def test_arm_params_defaults_used_for_missing_subject(reach):
    arm, ocp, _ = reach
    _, fit, target = forward_cubic(ocp, 'reach', 2.0, 1.5)
    track, hold = track_of(arm, fit, rate=30.0)
    res = fit_track(track, 'reach', target, height=None, mass=0, start=hold,
                    end=hold + fit.tf, method='cubic')
    assert arm.params == arm_params(*REACH_SUBJECT)
    assert abs(res.log10_wp - 2.0) < 2e-3


def test_ioc_benchmark_runs_and_reports_its_figures(capsys):
    # `ocr bench ioc` had no test and broke on a renamed helper; the quick run (~5 s)
    from argparse import Namespace

    from ocr_nodes.bench.ioc import run_benchmark
    out = run_benchmark(Namespace(quick=True, seed=0, json=False))
    assert 'goal: a single M = 101 fit' in capsys.readouterr().out
    assert out['fit_ms'] and all(ms > 0.0 for row in out['fit_ms'].values()
                                 for ms in row.values())
    assert out['least_squares_ms']


def test_the_fit_budget_does_not_pay_for_building_solvers(monkeypatch):
    # the 'ml' refinement has a wall-clock budget (1 s); it once built (compiled) its
    # 21-point solver inside it, and with an empty compile cache the demo's fit stopped
    # after 21 of its 60 forward solves with other weights. Solvers that take 1.2 s to
    # build must not change the fit.
    import time as _time

    from ocr_nodes.core.files import bags
    from ocr_nodes.core.ioc import fit as fit_module
    from ocr_nodes.core.ocp import cubic as forward
    from ocr_nodes.core.recognition.primitives import default_library_path, load_library
    bag = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_7hz'
    track = bags.read_skeleton_bag(bag)
    target = load_library(default_library_path()).primitives[0].target_array
    kwargs = {'start': 0.0, 'end': 3.29, 'height': 1.71, 'mass': 70.0}
    fit_module._models.cache_clear()
    reference = fit_track(track, 'reach', target, **kwargs)

    class SlowToBuild(forward.CubicOCP):
        def __init__(self, *args, **kw):
            _time.sleep(1.2)
            super().__init__(*args, **kw)

    monkeypatch.setattr(forward, 'CubicOCP', SlowToBuild)
    fit_module._models.cache_clear()
    slow = fit_track(track, 'reach', target, **kwargs)
    fit_module._models.cache_clear()
    assert (slow.log10_wp, slow.log10_wv) == pytest.approx(
        (reference.log10_wp, reference.log10_wv), abs=1e-9)
