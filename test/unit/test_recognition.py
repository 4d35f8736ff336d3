"""
Tests of the recognition layer of thesis ch. 4.

Primitive library, metrics, initialisation IK, label alignment, receding-horizon transition,
recognizer and demo data.
"""
import math

import numpy as np
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.recognition.metrics import (accuracy, confusion_matrix, frames_from_switch,
                                                score, switch_latencies)
from ocr_nodes.core.recognition.offline import align_labels
from ocr_nodes.core.recognition.primitives import (library_from_dict, library_to_dict,
                                                   load_library, PrimitiveLibraryError,
                                                   switching_matrix)
from ocr_nodes.core.recognition.recognizer import (RecognizerConfig, sample_postures_2d,
                                                   sample_postures_3d)
from ocr_nodes.core.sim.demo_data import mode_schedule
from ocr_nodes.core.sim.tracker import body_points, world_transform
import pytest
import yaml


# ---------------------------------------------------------------- primitive library
def test_default_library_is_four_ideal_reaches_in_front():
    lib = load_library()
    assert lib.n_modes == 4 and lib.arm == '3d'
    assert {p.action for p in lib.primitives} == {'reach'}
    assert lib.subject.mass_kg == 70.0
    for p in lib.primitives:
        assert 3.0 <= math.log10(p.w_p) <= 4.0
        assert 2.0 <= math.log10(p.w_v) <= 3.0
        assert p.target[0] > 0.2  # in front of the body
        assert np.linalg.norm(p.target) < 0.44 * lib.subject.height_m  # reachable
    targets = lib.targets
    gaps = [np.linalg.norm(a - b) for i, a in enumerate(targets) for b in targets[i + 1:]]
    assert min(gaps) > 0.25


def test_switching_matrix_eq_4_2():
    lib = load_library()
    p = lib.switching_matrix()
    np.testing.assert_allclose(np.diag(p), 1.0 - 1.0 / 10.0)
    np.testing.assert_allclose(p.sum(axis=1), 1.0)
    off = p[~np.eye(4, dtype=bool)]
    np.testing.assert_allclose(off, (1.0 / 10.0) / 3.0)
    np.testing.assert_allclose(lib.switching_matrix(20.0)[0, 0], 0.95)
    assert switching_matrix(1, 10.0).tolist() == [[1.0]]
    with pytest.raises(ValueError):
        switching_matrix(3, 1.0)


def test_switching_over_an_interval_is_the_matrix_power_of_eq_4_2():
    from scipy.linalg import fractional_matrix_power
    lib = load_library()
    assert lib.step_rate_hz == 7.0           # tau counts the thesis's 7 fps frames
    one = lib.switching_matrix()
    np.testing.assert_allclose(lib.switching_matrix(dt=1.0 / 7.0), one, atol=1e-15)
    for dt in (1.0 / 30.0, 0.05, 0.4):
        p = lib.switching_matrix(dt=dt)
        np.testing.assert_allclose(p, fractional_matrix_power(one, 7.0 * dt), atol=1e-12)
        np.testing.assert_allclose(p.sum(axis=1), 1.0, atol=1e-15)
    # intervals compose (Chapman-Kolmogorov): dropped frames do not change the prior
    np.testing.assert_allclose(lib.switching_matrix(dt=0.02) @ lib.switching_matrix(dt=0.05),
                               lib.switching_matrix(dt=0.07), atol=1e-15)
    # mean dwell at 30 Hz: 1 / (1 - S_ii) frames ~ the thesis's 10 / 7 s
    stay = lib.switching_matrix(dt=1.0 / 30.0)[0, 0]
    assert 38.0 < 1.0 / (1.0 - stay) < 43.0
    # without a step rate, tau counts the stream's frames whatever dt
    per_frame = library_from_dict({'library': {**library_to_dict(lib)['library'],
                                               'switching': {'mean_dwell_steps': 10}}})
    np.testing.assert_allclose(per_frame.switching_matrix(dt=1.0 / 30.0), one)
    with pytest.raises(ValueError, match='too short'):
        switching_matrix(4, 1.2, steps=0.5)
    with pytest.raises(PrimitiveLibraryError, match='step_rate_hz'):
        library_from_dict({'library': {**library_to_dict(lib)['library'], 'switching': {
            'mean_dwell_steps': 10, 'step_rate_hz': -1.0}}})


def _lib_dict():
    return library_to_dict(load_library())


def test_library_round_trip_and_plain_weights():
    lib = load_library()
    again = library_from_dict(_lib_dict())
    assert again.mode_names == lib.mode_names
    np.testing.assert_allclose(again.targets, lib.targets)
    np.testing.assert_allclose([p.w_p for p in again.primitives],
                               [p.w_p for p in lib.primitives])
    data = _lib_dict()
    entry = data['library']['modes'][0]
    del entry['log10_w_p']
    entry['w_p'] = 2500.0
    assert library_from_dict(data).primitives[0].w_p == 2500.0
    assert lib.index('reach_low_left') == 3
    with pytest.raises(KeyError, match='unknown mode'):
        lib.index('wave')


@pytest.mark.parametrize('mutate, message', [
    (lambda d: d.pop('library'), 'top-level key'),
    (lambda d: d['library'].update(arm='4d'), 'library.arm'),
    (lambda d: d['library'].update(modes=[]), 'non-empty list'),
    (lambda d: d['library']['modes'][1].update(name='reach_high_right'), 'duplicate'),
    (lambda d: d['library']['modes'][0].update(target_m=[0.4, 0.1]), 'target_m'),
    (lambda d: d['library']['modes'][0].update(target_m=[2.0, 0.0, 0.0]), 'beyond'),
    (lambda d: d['library']['modes'][0].update(action='wave'), 'action'),
    (lambda d: d['library']['modes'][0].update(action='punch'), 'planar'),
    (lambda d: d['library']['modes'][0].update(w_p=100.0), 'exactly one'),
    (lambda d: d['library']['modes'][0].update(log10_w_v='high'), 'expected a number'),
    (lambda d: d['library']['modes'][0].update(colour='red'), 'unknown key'),
    (lambda d: d['library']['switching'].update(mean_dwell_steps=0.5), 'mean_dwell_steps'),
    (lambda d: d['library']['subject'].update(height_m=17.5), 'human height'),
    (lambda d: d['library']['subject'].update(mass_kg=-70), 'must be > 0'),
])
def test_bad_libraries_give_clear_errors(mutate, message):
    data = _lib_dict()
    mutate(data)
    with pytest.raises(PrimitiveLibraryError, match=message):
        library_from_dict(data, source='test.yaml')


def test_bad_files(tmp_path):
    with pytest.raises(PrimitiveLibraryError, match='no such file'):
        load_library(tmp_path / 'missing.yaml')
    bad = tmp_path / 'bad.yaml'
    bad.write_text('library: [unclosed\n')
    with pytest.raises(PrimitiveLibraryError, match='not valid YAML'):
        load_library(bad)
    good = tmp_path / 'good.yaml'
    good.write_text(yaml.safe_dump(_lib_dict()))
    lib = load_library(good)
    assert lib.source == str(good) and lib.n_modes == 4


# ---------------------------------------------------------------- metrics
def test_metrics_on_a_hand_made_sequence():
    truth = np.array([0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2])
    pred = np.array([0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 0, 2, 2, 2])
    assert accuracy(pred, truth) == pytest.approx(12 / 15)
    conf = confusion_matrix(pred, truth, 3)
    assert conf.tolist() == [[4, 0, 0], [2, 3, 0], [1, 0, 5]]
    assert switch_latencies(pred, truth).tolist() == [2.0, 0.0]
    np.testing.assert_array_equal(frames_from_switch(truth)[[0, 3, 4, 6, 9, 14]],
                                  [4, 1, 0, 2, 0, 5])
    sc = score(pred, truth, 3, times=np.arange(15) / 10.0, window_frames=1)
    assert sc['errors'] == 3
    assert sc['errors_near_switch'] == 2 and sc['errors_far_from_switch'] == 1
    assert sc['errors_at_start'] == 0 and sc['errors_elsewhere'] == 1
    early = score(np.r_[1, pred[1:]], truth, 3, window_frames=1)
    assert early['errors_at_start'] == 1 and early['errors_elsewhere'] == 1
    assert sc['accuracy_away_from_switches'] == pytest.approx(8 / 9)
    assert score(pred, truth, 3, window_frames=2)['errors_near_switch'] == 3
    assert sc['latency_frames_median'] == 1.0 and sc['latency_s_median'] == pytest.approx(0.1)
    assert sc['undetected_switches'] == 0
    # unlabelled frames are ignored; a never-detected switch is NaN
    truth2 = np.array([0, 0, -1, 1, 1])
    pred2 = np.array([0, 0, 1, 0, 0])
    assert accuracy(pred2, truth2) == 0.5
    assert np.isnan(switch_latencies(np.zeros(5, int), np.array([0, 0, 1, 1, 1]))[0])


def test_align_labels_nearest_within_half_a_frame():
    frames = np.arange(10) / 30.0
    labels_t = frames[::2] + 0.002
    modes = ['a', 'b', 'c', 'a', 'zzz']
    truth = align_labels(frames, labels_t, modes, ('a', 'b', 'c'))
    assert truth.tolist() == [0, -1, 1, -1, 2, -1, 0, -1, -1, -1]
    truth_all = align_labels(frames, frames, ['b'] * 10, ('a', 'b'))
    assert truth_all.tolist() == [1] * 10


# ---------------------------------------------------------------- initialisation IK
@pytest.mark.parametrize('hand', [(0.40, -0.20, 0.20), (0.45, 0.20, -0.15),
                                  (0.05, -0.05, -0.70), (0.30, -0.35, 0.0)])
def test_posture_samples_put_the_hand_on_the_observation(hand):
    params = arm_params(1.75, 70.0)
    arm = Arm3D(params)
    q = sample_postures_3d(params, hand, 300, np.random.default_rng(1))
    np.testing.assert_allclose(arm.fk(q), np.tile(hand, (300, 1)), atol=1e-9)
    assert np.all(q[:, 3] >= 0.0) and np.all(q[:, 3] < math.pi)  # elbow flexion
    elbow = arm.elbow(q)
    np.testing.assert_allclose(np.linalg.norm(elbow, axis=1), params.L1, atol=1e-9)
    # plausible elbow: off the shoulder-hand line towards down, back and out (-z, -x, -y)
    direction = np.asarray(hand) / np.linalg.norm(hand)
    off_axis = elbow - (elbow @ direction)[:, None] * direction
    preferred = np.array([-0.3, -0.3, -1.0])
    preferred -= (preferred @ direction) * direction
    assert np.mean(off_axis @ preferred) > 0.0
    if abs(direction[2]) < 0.9:
        assert np.mean(off_axis[:, 2]) < 0.0


def test_posture_samples_clip_unreachable_points_and_planar_branch():
    params = arm_params(1.75, 70.0)
    arm = Arm3D(params)
    far = np.array([1.5, 0.0, 0.0])
    q = sample_postures_3d(params, far, 10, np.random.default_rng(0))
    reach = np.linalg.norm(arm.fk(q), axis=1)
    assert np.all(reach < params.L1 + params.L2) and np.all(reach > params.L1 + params.L2 - 0.01)
    from ocr_nodes.core.model.arm2d import Arm2D
    arm2 = Arm2D(params)
    q2 = sample_postures_2d(params, (0.35, -0.30), 5, np.random.default_rng(0))
    np.testing.assert_allclose(arm2.fk(q2), np.tile([0.35, -0.30], (5, 1)), atol=1e-9)
    assert np.all(q2[:, 1] > 0.0)


# ---------------------------------------------------------------- demo data pieces
def test_mode_schedule_switches_to_a_different_mode():
    times, modes = mode_schedule(4, 60.0, (2.0, 3.0), np.random.default_rng(3))
    assert times[0] == 0.0 and np.all(np.diff(times) >= 2.0 - 1e-12)
    assert np.all(np.diff(times) <= 3.0 + 1e-12)
    assert np.all(modes[1:] != modes[:-1])
    assert set(modes[:4].tolist()) == {0, 1, 2, 3}


def test_body_points_and_world_frame_round_trip():
    from ocr_nodes.core.tracking.bodyframe import arm_points
    arm = Arm3D(arm_params(1.82, 80.0))
    q = np.array([[0.0, 0.0, 0.5 * math.pi, 0.1, 0, 0, 0, 0],
                  [0.3, -0.5, 1.0, 1.2, 0, 0, 0, 0]])
    pts = body_points(arm, q)
    rot, offset = world_transform(0.6, (1.6, -0.4, 1.45))
    world = {k: v @ rot.T + offset for k, v in pts.items()}
    back, frame = arm_points(world, side='r')
    assert frame.source == 'shoulders'
    np.testing.assert_allclose(back['hand'], arm.fk(q[:, :4]), atol=1e-12)
    np.testing.assert_allclose(back['elbow'], arm.elbow(q[:, :4]), atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(pts['r_hand'] - pts['r_elbow'], axis=1),
                               arm.params.L2, atol=1e-12)


# ---------------------------------------------------------------- with the optimal control
REST = np.r_[0.0, 0.0, 0.5 * math.pi, 0.1, 0.0, 0.0, 0.0, 0.0]


@pytest.fixture(scope='module')
def library():
    return load_library()


@pytest.fixture(scope='module')
def recognizer_parts(library):
    """Arm (1.75 m, 70 kg) and its M = 21 problem, built once for the module."""
    from ocr_nodes.core.model.arms import arm_model
    from ocr_nodes.core.recognition.recognizer import build_ocps
    arm = arm_model(library.arm, 1.75, 70.0)
    return arm, build_ocps(arm, library, horizon_points=21, tf_min_s=0.1)


def _transition(ocps, library, tiers=RecognizerConfig.solver_tiers):
    """Build a transition with ``tiers`` and 8 Newton iterations (fewer than the recognizer's)."""
    from ocr_nodes.core.recognition.transition import build_tiers, RecedingHorizonTransition
    return RecedingHorizonTransition(ocps, library, REST, build_tiers(
        tiers, ocps, library, chord_steps=RecognizerConfig.chord_steps, newton_iterations=8))


@pytest.fixture(scope='module')
def transition(library, recognizer_parts):
    return _transition(recognizer_parts[1], library)


def _particles(transition, n, seed):
    """States along the nominal plans at random times, with noise, and their memory."""
    rng = np.random.default_rng(seed)
    ocp = transition.mode_ocps[0]
    modes = rng.integers(0, 4, n)
    times = rng.uniform(0.0, 1.0, n)
    x = np.array([ocp.state_at(REST, transition.nominal_z[m], t) for m, t in zip(modes, times)])
    x += rng.standard_normal(x.shape) * np.r_[[0.01] * 4, [0.1] * 4]
    memory = transition.initial_memory(n)
    z = transition.nominal_z[modes].copy()
    z[:, -1] = np.log(np.maximum(np.exp(z[:, -1]) - times, 0.1))
    memory['z'][np.arange(n), modes] = z
    memory['plan_mode'][:] = modes
    nxt = np.where(rng.random(n) < 0.8, modes, rng.integers(0, 4, n))
    return x, nxt, memory


def test_transition_is_the_planned_state_of_a_kkt_point(library, transition):
    dt = 1.0 / 30.0
    x, modes, memory = _particles(transition, 120, seed=0)
    x_next, mem, info = transition(x, modes, memory, dt)
    ocp = transition.mode_ocps[0]
    assert info['solves'] == 120 and 0.0 <= info['fallback_share'] < 0.3
    np.testing.assert_array_equal(mem['origin'], x)
    np.testing.assert_array_equal(mem['plan_mode'], modes)
    assert np.all(np.isnan(memory['origin']))  # the input memory is not modified
    for i in range(0, 120, 7):
        m = modes[i]
        z = mem['z'][i, m]
        np.testing.assert_allclose(x_next[i], ocp.state_at(x[i], z, dt), atol=1e-12)
        prim = library.primitives[m]
        # first-order optimality of eq. (4.3): small projected gradient relative to J
        kkt = ocp.kkt_error(z, x[i], prim.target_array, prim.w_p, prim.w_v)
        cost = ocp.objective(z, x[i], prim.target_array, prim.w_p, prim.w_v)
        assert kkt < 2e-3 * max(1.0, cost)
        # the Newton tier's feasibility test agrees with the problem's own path constraints
        c = ocp.path.constraints(z, x[i], *ocp.path_bounds_for(x[i]))
        newton = transition.tier('newton').solvers['reach']
        assert newton.path_violation(z[None, :], x[i][None, :])[0] == pytest.approx(
            max(0.0, -float(np.min(c))), abs=1e-12)
        # a full exact solve from there moves the state at dt by (far) less than 1e-3
        z_exact, ok = ocp.solve_batch(x[i:i + 1], prim.target_array, prim.w_p, prim.w_v, z)
        assert ok[0]
        np.testing.assert_allclose(ocp.state_at(x[i], z_exact[0], dt), x_next[i], atol=1e-3)


def test_transition_exact_only_equals_solve_batch(library, recognizer_parts):
    exact = _transition(recognizer_parts[1], library, tiers=('exact',))
    x, modes, memory = _particles(exact, 24, seed=1)
    dt = 1.0 / 7.0
    x_next, mem, info = exact(x, modes, memory, dt)
    assert info['fallback_share'] == 1.0
    ocp = exact.mode_ocps[0]
    warm = exact.warm_starts(memory, modes, dt)
    for m in range(4):
        idx = np.flatnonzero(modes == m)
        z, _ = ocp.solve_batch(x[idx], library.targets[m], exact.w_p[m], exact.w_v[m],
                               warm[idx])
        np.testing.assert_allclose(x_next[idx], ocp.state_at(x[idx], z, dt), atol=1e-12)


@pytest.mark.parametrize('tiers, message', [
    (('chord', 'bogus', 'exact'), "unknown solver tier(s) 'bogus'"),
    (('exact', 'chord'), "the last solver tier must be 'exact'"),
    ((), "the last solver tier must be 'exact'"),
    (('newton', 'newton', 'exact'), 'solver tiers must not repeat'),
    ('exact', 'a sequence of names')])
def test_solver_tiers_are_chosen_by_name_with_exact_last(tiers, message):
    with pytest.raises(ValueError) as error:
        RecognizerConfig(solver_tiers=tiers)
    assert message in str(error.value)


def test_transition_needs_the_exact_tier_last(library, recognizer_parts):
    from ocr_nodes.core.recognition.tiers.newton import NewtonTier
    from ocr_nodes.core.recognition.transition import RecedingHorizonTransition
    with pytest.raises(ValueError, match='the last solver tier must be the exact tier'):
        RecedingHorizonTransition(recognizer_parts[1], library, REST,
                                  [NewtonTier(recognizer_parts[1], 8)])


@pytest.mark.parametrize('tiers', [('chord', 'exact'), ('newton', 'chord', 'exact')])
def test_tiers_run_in_any_order_before_the_exact_one(library, recognizer_parts, tiers):
    ocps = recognizer_parts[1]
    other = _transition(ocps, library, tiers=tiers)
    dt = 1.0 / 30.0
    x, modes, memory = _particles(other, 40, seed=2)
    x_next, mem, info = other(x, modes, memory, dt)
    # every particle is accepted by exactly one tier
    assert (info['chord_share'] + info['rescued_share'] + info['newton_share']
            + info['fallback_share']) == pytest.approx(1.0)
    first = {'chord': info['chord_share'] + info['rescued_share'],
             'newton': info['newton_share']}[tiers[0]]
    assert first > 0.5 and info['failed_share'] == 0.0   # the first tier takes most
    assert np.all(np.isfinite(mem['hess']))   # the chord tier's finish: an H~ for every plan
    ocp = other.mode_ocps[0]
    for i in range(0, 40, 5):
        prim = library.primitives[modes[i]]
        z = mem['z'][i, modes[i]]
        np.testing.assert_allclose(x_next[i], ocp.state_at(x[i], z, dt), atol=1e-12)
        cost = ocp.objective(z, x[i], prim.target_array, prim.w_p, prim.w_v)
        assert ocp.kkt_error(z, x[i], prim.target_array, prim.w_p,
                             prim.w_v) < 2e-3 * max(1.0, cost)


def test_warm_starts_shift_same_mode_plans(transition):
    n = 3
    memory = transition.initial_memory(n)
    z = transition.nominal_z[[0, 1, 2]].copy()
    memory['z'][np.arange(n), [0, 1, 2]] = z
    memory['plan_mode'][:] = [0, 1, -1]
    warm = transition.warm_starts(memory, np.array([0, 2, 3]), 0.05)
    ocp = transition.mode_ocps[0]
    np.testing.assert_allclose(warm[0], ocp.shift(z[0], 0.05))   # same mode: shifted
    np.testing.assert_allclose(warm[1], transition.nominal_z[2])  # never solved: nominal
    np.testing.assert_allclose(warm[2], transition.nominal_z[3])
    # a non-finite state gives a NaN prediction (the filter gives it zero weight)
    x = np.tile(REST, (2, 1))
    x[1, 0] = np.nan
    x_next, _, _ = transition(x, np.array([0, 0]), None, 0.05)
    assert np.all(np.isfinite(x_next[0])) and np.all(np.isnan(x_next[1]))


def test_noise_free_recognizer_follows_the_receding_horizon_rollout(library,
                                                                    recognizer_parts):
    """Noise off, one mode: the estimate is the deterministic rollout of eq. (4.4)."""
    from dataclasses import replace as dc_replace

    from ocr_nodes.core.recognition.primitives import PrimitiveLibrary
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    arm, ocps = recognizer_parts
    one = dc_replace(library, primitives=library.primitives[:1])
    assert isinstance(one, PrimitiveLibrary)
    cfg = RecognizerConfig(n_particles=16, process_std_q=0.0, process_std_qd=0.0,
                           init_std_qd=0.0, init_swivel_std=0.0, init_angle_std=0.0,
                           gate_mahalanobis2=math.inf, rest_mode=False)
    rec = Recognizer(one, cfg, np.random.default_rng(3), arm=arm, ocps=ocps)
    y0 = arm.fk(REST[:4])
    dt = 1.0 / 30.0
    prim = one.primitives[0]
    ocp = ocps['reach']
    x = np.r_[sample_postures_3d(arm.params, y0, 1, np.random.default_rng(0), swivel_std=0.0)[0],
              np.zeros(4)]
    first = rec.step(0.0, y0)
    assert first.initialised
    np.testing.assert_allclose(first.state_estimate, x, atol=1e-12)
    # reference: the transition F of eq. (4.4) applied to the single state, step by step
    memory = None
    for k in range(1, 16):
        origin = x.copy()
        warm = (rec.transition.nominal_z[0] if memory is None
                else ocp.shift(memory['z'][0, 0], dt))
        x_next, memory, _ = rec.transition(x[None, :], np.array([0]), memory, dt)
        x = x_next[0]
        out = rec.step(k * dt, arm.fk(x[:4]) + 0.01)
        # the same optimum to the solvers' tolerances, not bit for bit: the 16 identical
        # particles are solved through one representative (the chord tier's stage 3)
        # and chord steps from its plan, the single state by the Newton tier
        np.testing.assert_allclose(out.state_estimate, x, atol=1e-5)
        assert out.probabilities.tolist() == [1.0]
        assert out.ess == pytest.approx(16.0)
        # F is an optimum of (4.3): a KKT point no worse than the exact solver's from the
        # same warm start (the problem is not convex; the two may find different minima)
        z = memory['z'][0, 0]
        args = (origin, prim.target_array, prim.w_p, prim.w_v)
        cost = ocp.objective(z, *args)
        assert ocp.kkt_error(z, *args) < 2e-3 * max(1.0, cost)
        exact = ocp.solve(*args, warm=warm)
        assert exact.success and cost <= exact.cost + 1e-6
    path = out.predicted_hand_path
    assert path.shape == (cfg.path_points, 3)
    # the predicted path ends near the primitive's target (w_p = 10^3.5: within 3 cm)
    assert np.linalg.norm(path[-1] - prim.target_array) < 0.03
    # without hand paths (the node's setting while no one listens to its markers) the step
    # is the same, its result carries no path
    rec.hand_paths = False
    quiet = rec.step(out.t + dt, y0)
    assert quiet.predicted_hand_path.shape == (0, 3) and quiet.probabilities.tolist() == [1.0]


def _simulated_clip(library, seconds, rate, seed, modes=(0, 2)):
    """Simulate a short motion of a 1.82 m / 80 kg person: one reach per listed mode."""
    from dataclasses import replace as dc_replace

    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.sim.demo_data import PersonConfig, sample_stream, simulate_person
    from ocr_nodes.core.sim.tracker import TrackerConfig
    person = PersonConfig(duration_s=seconds, dwell_s=(seconds / len(modes),) * 2,
                          weight_scatter_log10=0.0)
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, 'reach', M=41)
    lib = dc_replace(library, primitives=tuple(library.primitives[m] for m in modes))
    motion = simulate_person(lib, person, np.random.default_rng(seed), ocp=ocp)
    stream = sample_stream(motion, ocp, arm, TrackerConfig(rate_hz=rate, hand_dropout_prob=0.0,
                                                           outlier_prob=0.0),
                           np.random.default_rng(seed + 1))
    truth = np.array([library.index(name) for name in stream.labels])
    return stream, truth, arm


def test_simulated_person_reaches_the_targets(library):
    stream, truth, arm = _simulated_clip(library, 5.0, 30.0, seed=0)
    assert set(truth.tolist()) == {0, 2}
    switch = int(np.flatnonzero(np.diff(truth))[0]) + 1
    # the person switches at 2.5 s; the first frame labelled with the new mode is the first
    # one the new mode's control brought the arm to
    assert abs(stream.times[switch] - (2.5 + 1.0 / 30.0)) < 1e-9
    for end, mode in ((switch - 1, 0), (len(truth) - 1, 2)):
        err = np.linalg.norm(stream.hand_body[end] - library.targets[mode])
        assert err < 0.03
        assert np.linalg.norm(stream.states[end, 4:]) < 0.2  # nearly at rest
    np.testing.assert_allclose(stream.hand_body, arm.fk(stream.states[:, :4]), atol=1e-12)


@pytest.mark.parametrize('proposal', ['prior', 'all'])
def test_recognizer_identifies_modes_of_a_simulated_clip(library, recognizer_parts, proposal):
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    stream, truth, arm = _simulated_clip(library, 6.0, 7.0, seed=2, modes=(1, 3, 0))
    hand = stream.hand_body + 0.02 * np.random.default_rng(5).standard_normal(
        stream.hand_body.shape)
    config = RecognizerConfig(n_particles=150, nominal_rate_hz=7.0, mode_proposal=proposal)
    rec = Recognizer(library, config, np.random.default_rng(0), arm=recognizer_parts[0],
                     ocps=recognizer_parts[1])
    results = rec.run(stream.times, hand)
    maps = np.array([r.map_index for r in results])
    sc = score(maps, truth, 4, window_frames=2)
    assert sc['accuracy'] >= 0.85
    assert sc['errors_far_from_switch'] <= 2
    assert sc['undetected_switches'] == 0
    for r in results:
        assert r.probabilities.shape == (5,)     # the library's four modes and rest
        assert abs(r.probabilities.sum() - 1.0) < 1e-9
        assert 1.0 <= r.ess <= 150.0 + 1e-9
        assert r.state_estimate.shape == (8,) and np.all(np.isfinite(r.state_estimate))
        assert 0.0 <= r.exact_fallback_share <= 1.0
    assert all(np.isfinite(r.log_likelihood) for r in results)


def arm_hand(arm, state):
    return arm.fk(np.asarray(state)[:4])


def test_velocity_observation_is_the_windowed_difference_quotient(library, recognizer_parts):
    from dataclasses import replace as dc_replace

    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    arm, ocps = recognizer_parts
    cfg = RecognizerConfig(n_particles=40, velocity_window_s=0.13)
    rec = Recognizer(library, cfg, np.random.default_rng(0), arm=arm, ocps=ocps)
    assert rec.filter.noise.dim == 6
    std = np.sqrt(np.diag(np.asarray(rec.filter.noise.cov)))
    np.testing.assert_allclose(std, [0.025] * 3 + [np.sqrt(2.0) * 0.025 / 0.13] * 3)
    # the hand moving at 0.3 m/s along x at 30 Hz; frame 10 is lost, 20-29 too
    times = np.arange(40) / 30.0
    hand = arm.fk(REST[:4]) + np.outer(0.3 * times, [1.0, 0.0, 0.0])
    seen = []
    for k, (t, y) in enumerate(zip(times, hand)):
        lost = k == 10 or 20 <= k < 30
        seen.append(rec._observation(t, None if lost else y))
    assert seen[10] is None
    for k in (0, 1, 2, 3, 30, 31, 32, 33):   # no frame 4 (0.13 s) to 8 (0.27 s) back
        np.testing.assert_array_equal(seen[k][:3], hand[k])
        assert np.all(np.isnan(seen[k][3:])), k
    for k in (4, 9, 11, 14, 19, 34, 39):     # 4 frames back, or 5 where frame k - 4 is lost
        back = 5 if k == 14 else 4
        np.testing.assert_allclose(seen[k][3:], (hand[k] - hand[k - back]) / (back / 30.0))
    # g(x) of a state: its hand and the hand's velocity J(q) qd
    state = REST + np.r_[np.zeros(4), 0.4, -0.2, 0.3, 0.5]
    g = rec.model.observe(state[None, :])[0]
    h = 1e-6
    np.testing.assert_allclose(g[3:], (arm.fk(state[:4] + h * state[4:])
                                       - arm.fk(state[:4] - h * state[4:])) / (2 * h),
                               atol=1e-8)
    # a first frame without a velocity initialises the filter on its position
    rec.reset()
    first = rec.step(0.0, hand[0])
    assert first.initialised and np.isfinite(first.log_likelihood)
    assert rec.step(1 / 30.0, hand[1]).observations == 1
    # folded frames: each with its own velocity, all in the likelihood
    for k in range(2, 8):
        rec.step(times[k], hand[k])
    folded = rec.step_frames(times[8:12], list(hand[8:12]))
    assert folded.frames == 4 and folded.observations == 4
    assert np.isfinite(folded.log_likelihood) and not folded.prediction_only
    with pytest.raises(ValueError, match='velocity_window_s'):
        dc_replace(cfg, velocity_window_s=-0.1)


def test_recognizer_robustness_and_determinism(library, recognizer_parts):
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    stream, _, _ = _simulated_clip(library, 3.0, 7.0, seed=4, modes=(2,))
    hand = stream.hand_body.copy()
    times = stream.times
    hand[5] = np.nan                      # a lost frame
    hand[8] = hand[8] + [0.0, 0.0, 0.6]   # a tracker outlier
    cfg = RecognizerConfig(n_particles=60, nominal_rate_hz=7.0, max_consecutive_rejections=3)

    def run(seed):
        rec = Recognizer(library, cfg, np.random.default_rng(seed), arm=recognizer_parts[0],
                         ocps=recognizer_parts[1])
        out = [rec.step(t, None if k == 3 else y) for k, (t, y) in enumerate(zip(times, hand))]
        return rec, out

    rec, a = run(11)
    _, b = run(11)
    for ra, rb in zip(a, b):
        np.testing.assert_array_equal(ra.probabilities, rb.probabilities)
        np.testing.assert_array_equal(ra.state_estimate, rb.state_estimate)
    assert a[3].prediction_only and not a[3].rejected
    assert a[5].prediction_only
    assert a[8].rejected and a[8].prediction_only and not a[8].reinitialised
    assert a[9].ess > 5.0 and not a[9].prediction_only
    assert not any(r.reinitialised for r in a)
    # a duplicate time stamp returns the last estimate, marked prediction-only
    dup = rec.step(times[-1], hand[-1])
    assert dup.prediction_only
    np.testing.assert_array_equal(dup.probabilities, a[-1].probabilities)
    # the track jumps ~0.5 m for good: after 3 rejections the filter re-initialises there
    t = times[-1]
    jumped = np.array([0.25, -0.45, 0.25])
    assert np.linalg.norm(jumped - hand[-1]) > 0.4
    flags = []
    for k in range(1, 5):
        r = rec.step(t + k / 7.0, jumped)
        flags.append((r.rejected, r.reinitialised))
    assert flags == [(True, False), (True, False), (False, True), (False, False)]
    assert np.linalg.norm(arm_hand(recognizer_parts[0], r.state_estimate) - jumped) < 0.08
    rec.reset()
    first = rec.step(0.0, hand[0])
    assert first.initialised


# ---------------------------------------------------------------- command line
SHIPPED_7HZ = str(__import__('pathlib').Path(__file__).resolve().parents[2] / 'bags'
                  / 'demo_reach_7hz')


def _cli(argv, capsys):
    from ocr_nodes.cli import main
    rc = main(argv)
    return rc, capsys.readouterr()


def test_make_demo_bags_writes_labelled_bags(tmp_path, capsys):
    from ocr_nodes.core.files import bags
    out = tmp_path / 'bags'
    argv = ['make-demo-bags', '--out', str(out), '--duration', '3', '--rates', '10',
            '--seed', '3', '--json']
    rc, cap = _cli(argv, capsys)
    assert rc == 0
    summary = __import__('json').loads(cap.out)
    assert summary['bags'][0]['frames'] == 30 and summary['failed_plans'] == 0
    track = bags.read_skeleton_bag(str(out / 'demo_reach_10hz'))
    assert len(track) == 30
    assert set(track.joint_names) >= {'r_shoulder', 'r_elbow', 'r_wrist', 'r_hand',
                                      'l_shoulder', 'neck', 'torso'}
    times, modes = bags.read_labels(str(out / 'demo_reach_10hz'))
    assert len(modes) == 30 and set(modes) <= set(load_library().mode_names)
    # the tracked limbs are the person's (1.82 m), up to the 1.5 cm tracker noise
    from ocr_nodes.core.recognition.offline import track_observations
    obs = track_observations(track)
    assert abs(obs.height_m - 1.82) < 0.05
    rc, cap = _cli(argv, capsys)
    assert rc == 2 and 'exists' in cap.err


def test_shipped_demo_bags_are_small_and_labelled():
    from ocr_nodes.core.files import bags
    root = __import__('pathlib').Path(SHIPPED_7HZ).parent
    for name, rate in (('demo_reach_30hz', 30.0), ('demo_reach_7hz', 7.0)):
        path = root / name
        size = sum(f.stat().st_size for f in path.iterdir())
        assert size < 2e6
        track = bags.read_skeleton_bag(str(path))
        assert 20.0 <= track.times[-1] <= 40.0
        assert abs(np.median(np.diff(track.stamps)) - 1.0 / rate) < 1e-6
        _, modes = bags.read_labels(str(path))
        assert len(set(modes)) == 4 and len(modes) == len(track)


def test_recognize_command_json_and_report(tmp_path, capsys):
    import json
    rc, cap = _cli(['recognize', SHIPPED_7HZ, '--particles', '60', '--end', '7.5', '--json',
                    '--output', str(tmp_path / 'r.json'), '--plot', str(tmp_path / 'p.png')],
                   capsys)
    assert rc == 0
    result = json.loads(cap.out)
    frames = result['frames']
    n = result['n_frames']
    assert result['modes'] == list(load_library().mode_names) + ['rest']
    assert len(frames['t']) == len(frames['map']) == len(frames['truth']) == n
    assert 45 <= n <= 55
    probs = np.array(frames['probabilities'])
    np.testing.assert_allclose(probs.sum(axis=1), 1.0, atol=1e-5)
    np.testing.assert_array_equal(probs.argmax(axis=1), frames['map'])
    acc = np.mean(np.array(frames['map']) == np.array(frames['truth']))
    assert result['accuracy'] == pytest.approx(acc)
    assert result['accuracy'] > 0.8
    assert result['step_time_ms']['median'] > 0.0
    assert abs(result['subject']['height_m'] - 1.82) < 0.05
    assert (tmp_path / 'p.png').stat().st_size > 10000
    rc, cap = _cli(['report-recognition', '--from-json', str(tmp_path / 'r.json'), '--out',
                    str(tmp_path / 'report'), '--json'], capsys)
    assert rc == 0
    report = json.loads(cap.out)
    assert report['bags'][0]['scores']['accuracy'] == pytest.approx(acc)
    assert (tmp_path / 'report' / 'recognition_report.md').exists()
    rc, cap = _cli(['recognize', str(tmp_path / 'nope')], capsys)
    assert rc == 2 and 'nope' in cap.err
    bad = tmp_path / 'bad.yaml'
    bad.write_text('library: {modes: []}\n')
    rc, cap = _cli(['recognize', SHIPPED_7HZ, '--primitives', str(bad)], capsys)
    assert rc == 2 and 'non-empty' in cap.err


def test_recognizer_benchmark_reports_step_times(capsys):
    from argparse import Namespace

    from ocr_nodes.bench.recognizer import run_benchmark
    out = run_benchmark(Namespace(particles=[10, 30], rate=30.0, modes=4, seed=0, quick=True,
                                  json=False))
    text = capsys.readouterr().out
    assert 'particles' in text and 'median ms' in text
    assert set(out['particles']) == {'10', '30'}
    for row in out['particles'].values():
        assert row['median'] > 0.0 and row['p99'] >= row['median']
    assert out['particles']['10']['ratio_to_baseline'] == pytest.approx(1.0)
    # the same stream paced at the frame rate, as live: it takes the stream's duration
    paced = out['particles']['30']['paced']
    assert paced['median'] > 0.0 and paced['p99'] >= paced['median']
    assert out['realtime']['paced_median_ms'] == paced['median'] == out['paced_median_ms']
    assert '30 paced' in text and 'paced: median' in text
    # which chord driver ran (SIMD lanes or not) is part of the figures' context
    assert 'chord driver ' + out['cpu']['chord_driver'] in text
    assert 'lanes' in out['cpu']['chord_driver']    # a C compiler is part of the set-up


@pytest.mark.parametrize('option, value, message', [
    ('--tau', '0.5', 'must be > 1'), ('--particles', '0', 'must be >= 1'),
    ('--obs-std', '0', 'must be > 0'), ('--chord-steps', '1', 'must be >= 2'),
    ('--solver-tiers', 'bogus', 'invalid choice'),
    ('--solver-tiers', 'chord', "the last solver tier must be 'exact'"),
    ('--velocity-window', '-0.1', 'must be >= 0')])
def test_recognize_command_rejects_bad_settings_with_a_message(option, value, message,
                                                               capsys):
    with pytest.raises(SystemExit) as exit_info:
        _cli(['recognize', SHIPPED_7HZ, option, value], capsys)
    assert exit_info.value.code == 2
    err = capsys.readouterr().err
    assert option in err and message in err


def test_recognize_command_without_usable_ground_truth_prints_no_nan(tmp_path, capsys):
    # a bag whose labels name no mode of the library (or label another body) printed
    # "accuracy nan %" and wrote NaN into the JSON
    import json

    from ocr_nodes.core.files import bags
    track = bags.read_skeleton_bag(SHIPPED_7HZ, end=3.0)
    joints = {n: track.positions[:, j] for j, n in enumerate(track.joint_names)}
    bags.write_skeleton_bag(tmp_path / 'bag', track.times, joints,
                            labels=['waving'] * len(track))
    rc, cap = _cli(['recognize', str(tmp_path / 'bag'), '--particles', '20'], capsys)
    assert rc == 0
    assert 'nan' not in cap.out.lower() and 'no accuracy' in cap.out
    assert cap.err == ''                       # not a terminal: no progress line
    rc, cap = _cli(['recognize', str(tmp_path / 'bag'), '--particles', '20', '--json'],
                   capsys)
    result = json.loads(cap.out, parse_constant=lambda c: pytest.fail(f'{c} in the JSON'))
    assert 'accuracy' not in result and set(result['frames']['truth']) == {-1}


def test_recognize_command_shows_progress_on_a_terminal_only(tmp_path):
    import os
    import pty
    import subprocess
    import sys

    from ocr_nodes.core.files import bags
    track = bags.read_skeleton_bag(SHIPPED_7HZ, end=4.0)
    joints = {n: track.positions[:, j] for j, n in enumerate(track.joint_names)}
    bags.write_skeleton_bag(tmp_path / 'bag', track.times, joints)
    ocr = [sys.executable, '-m', 'ocr_nodes.cli', 'recognize', str(tmp_path / 'bag'),
           '--particles', '20']

    def run(*extra):
        master, slave = pty.openpty()
        proc = subprocess.Popen(ocr + list(extra), stdout=subprocess.PIPE, stderr=slave,
                                text=True)
        os.close(slave)
        err = b''
        while True:
            try:
                chunk = os.read(master, 4096)
            except OSError:                   # the child closed the terminal
                break
            if not chunk:
                break
            err += chunk
        out = proc.communicate(timeout=120)[0]
        os.close(master)
        assert proc.returncode == 0, err
        return out, err.decode()

    out, err = run()
    n = len(track)
    assert f'frame {n} / {n} (100 %)' in err and 'bag ' in out
    out, err = run('--json')
    assert err == '' and out.startswith('{')


# ---------------------------------------------------------------- rest mode
def test_rest_mode_is_a_reach_to_the_relaxed_stance_appended_last(library):
    from ocr_nodes.core.model.arm2d import Arm2D
    from ocr_nodes.core.recognition.primitives import REST_MODE, with_rest_mode
    from ocr_nodes.core.recognition.recognizer import rest_target
    arm = Arm3D(arm_params(1.75, 70.0))
    l1, l2, elbow = float(arm.params.L1), float(arm.params.L2), math.radians(20.0)
    # upper arm vertical, forearm flexed 20 degrees forward: closed form
    target = rest_target(arm)
    np.testing.assert_allclose(target, [l2 * math.sin(elbow), 0.0,
                                        -l1 - l2 * math.cos(elbow)], atol=1e-12)
    np.testing.assert_allclose(rest_target(Arm2D(arm_params(1.75, 70.0))),
                               [l2 * math.sin(elbow), -l1 - l2 * math.cos(elbow)], atol=1e-12)
    lib = with_rest_mode(library, target)
    assert lib.mode_names == library.mode_names + (REST_MODE,)
    np.testing.assert_array_equal(lib.targets[:-1], library.targets)
    rest = lib.primitives[-1]
    assert rest.action == 'reach'
    np.testing.assert_allclose(rest.target, target)
    # the median weights of the library's reaches (all 10^3.5 / 10^2.5 in the shipped one)
    assert rest.w_p == pytest.approx(10.0 ** 3.5) and rest.w_v == pytest.approx(10.0 ** 2.5)
    assert with_rest_mode(lib, target) is lib         # a library with a rest mode keeps it
    punches = library_from_dict({'library': {'arm': '2d', 'modes': [
        {'name': 'jab', 'action': 'punch', 'target_m': [0.5, 0.0], 'log10_w_p': 3,
         'log10_w_v': 1}]}})
    with pytest.raises(PrimitiveLibraryError, match='no reach'):
        with_rest_mode(punches, [0.1, -0.7])


def _min_jerk(p0, p1, duration, t):
    """Hand positions of the minimum-jerk path of ``sim.minjerk`` (not the model's motion)."""
    from ocr_nodes.core.sim.minjerk import min_jerk
    return min_jerk(p0, p1, duration, t)[0]


def test_rest_mode_keeps_a_still_arm_without_rejections(library, recognizer_parts):
    """Rest, reach, hold, return (minimum jerk, not the model's motion): rest is modelled."""
    from dataclasses import replace as dc_replace

    from ocr_nodes.core.recognition.recognizer import Recognizer, rest_target
    arm, ocps = recognizer_parts
    rate, rest = 30.0, rest_target(arm)
    target = library.primitives[1].target_array + [-0.03, 0.02, 0.0]   # 3.6 cm off
    phases = [(rest, rest, 1.0, -1), (rest, target, 0.9, 1), (target, target, 0.6, 1),
              (target, rest, 0.9, -1), (rest, rest, 1.0, -1)]
    hand, truth = [], []
    for p0, p1, duration, label in phases:
        t = np.arange(round(duration * rate)) / rate
        hand.append(_min_jerk(p0, p1, duration, t))
        truth += [label] * t.size
    hand = np.vstack(hand) + 0.01 * np.random.default_rng(1).standard_normal((len(truth), 3))
    truth = np.array(truth)
    times = np.arange(len(truth)) / rate
    config = RecognizerConfig(n_particles=150)
    rec = Recognizer(library, config, np.random.default_rng(0), arm=arm, ocps=ocps)
    results = rec.run(times, hand)
    maps = np.array([r.map_index for r in results])
    rest_index = rec.n_modes - 1
    assert rec.mode_names[rest_index] == 'rest'
    still = np.r_[np.arange(30), np.arange(len(truth) - 30, len(truth))]   # at rest
    held = np.flatnonzero(truth == 1)[-18:]                                # the hold
    assert not any(results[k].rejected or results[k].reinitialised for k in np.r_[still, held])
    assert np.mean(maps[still[5:]] == rest_index) >= 0.9
    assert np.mean(maps[held] == 1) >= 0.9
    # the library's modes alone: the still arm is rejected as an outlier, in a cycle of
    # re-initialisations (the failure the rest mode removes)
    alone = Recognizer(library, dc_replace(config, rest_mode=False), np.random.default_rng(0),
                       arm=arm, ocps=ocps).run(times, hand)
    assert alone[0].probabilities.shape == (4,)
    assert sum(alone[k].reinitialised for k in still) >= 2


def test_recognize_command_without_the_rest_mode(capsys):
    import json
    rc, cap = _cli(['recognize', SHIPPED_7HZ, '--particles', '20', '--end', '2', '--json',
                    '--no-rest-mode'], capsys)
    assert rc == 0
    result = json.loads(cap.out)
    assert result['modes'] == list(load_library().mode_names)
    assert np.array(result['frames']['probabilities']).shape[1] == 4


# ---------------------------------------------------------------- noise by maximum likelihood
def _rest_reach_return(rest, target, rate, rng, noise_m):
    phases = [(rest, rest, 0.5), (rest, target, 0.9), (target, target, 0.5), (target, rest, 0.9),
              (rest, rest, 0.5)]
    hand = np.vstack([_min_jerk(p0, p1, d, np.arange(round(d * rate)) / rate)
                      for p0, p1, d in phases])
    return np.arange(len(hand)) / rate, hand + noise_m * rng.standard_normal(hand.shape)


def test_noise_by_maximum_likelihood_finds_the_tracker_noise(library, recognizer_parts):
    """The grid's best obs_std is the noise the stream was made with (one grid step)."""
    from ocr_nodes.core.recognition.recognizer import rest_target
    from ocr_nodes.core.recognition.tuning import noise_grid_search, outlier_floor
    arm = recognizer_parts[0]
    grid = {'obs_std_m': [0.005, 0.01, 0.02, 0.04]}
    config = RecognizerConfig(n_particles=100, height_m=1.75)
    best = {}
    for noise in (0.01, 0.04):
        stream = _rest_reach_return(rest_target(arm), library.primitives[2].target_array, 30.0,
                                    np.random.default_rng(3), noise)
        rows = noise_grid_search([stream], library, grid, config=config, seed=1)
        assert [r['log_likelihood'] for r in rows] == sorted(
            (r['log_likelihood'] for r in rows), reverse=True)
        assert all(r['frames'] == len(stream[0]) - 1 for r in rows)
        best[noise] = rows[0]['obs_std_m']
    assert best[0.01] in (0.01, 0.02) and best[0.04] == 0.04
    assert outlier_floor(config) == pytest.approx(math.log(0.01 / 8.0))
    with pytest.raises(ValueError, match='unknown noise field'):
        noise_grid_search([stream], library, {'n_particles': [1]})
    with pytest.raises(ValueError, match='> 0'):
        noise_grid_search([stream], library, {'obs_std_m': [0.0]})
    with pytest.raises(ValueError, match='> 1'):
        noise_grid_search([stream], library, {'mean_dwell_steps': [1.0]})
    with pytest.raises(ValueError, match='likelihood candidates'):
        noise_grid_search([stream], library, {'likelihood': ['cauchy']})
    with pytest.raises(ValueError, match='likelihood must be one of'):
        RecognizerConfig(likelihood='cauchy')


def test_mean_dwell_by_maximum_likelihood_scores_each_setting_as_a_run(
        library, recognizer_parts):
    """Each tau's total is that of a recognizer run with it, the same seed (tuning.py)."""
    from dataclasses import replace
    from ocr_nodes.core.recognition.recognizer import Recognizer, rest_target
    from ocr_nodes.core.recognition.tuning import (noise_grid_search, outlier_floor,
                                                   stream_log_likelihood)
    arm = recognizer_parts[0]
    config = RecognizerConfig(n_particles=60, height_m=1.75)
    stream = _rest_reach_return(rest_target(arm), library.primitives[1].target_array, 15.0,
                                np.random.default_rng(4), 0.015)
    rows = noise_grid_search([stream], library, {'mean_dwell_steps': [2.0, 10.0, 40.0]},
                             config=config, seed=2)
    assert sorted(r['mean_dwell_steps'] for r in rows) == [2.0, 10.0, 40.0]
    ocps = None
    for row in rows:
        cfg = replace(config, mean_dwell_steps=row['mean_dwell_steps'])
        rec = Recognizer(library, cfg, np.random.default_rng(2), arm=arm, ocps=ocps)
        ocps = rec.ocps
        total, _, _ = stream_log_likelihood(rec.run(*stream), outlier_floor(cfg))
        assert row['log_likelihood'] == pytest.approx(total, rel=1e-12)
    assert len({round(r['log_likelihood'], 6) for r in rows}) == 3


def test_fit_noise_command_on_the_demo_bag(capsys):
    """The demo tracker's 1.5 cm per joint is 2.1 cm on the shoulder-relative hand."""
    import json
    rc, cap = _cli(['fit-noise', SHIPPED_7HZ, '--particles', '40', '--obs-std', '0.008',
                    '0.025', '--json'], capsys)
    assert rc == 0
    out = json.loads(cap.out)
    assert out['best']['obs_std_m'] == 0.025 and len(out['rows']) == 2
    assert abs(out['height_m'] - 1.82) < 0.05
    rc, cap = _cli(['fit-noise', SHIPPED_7HZ, '--obs-std', '-1'], capsys)
    assert rc == 2 and '> 0' in cap.err
    rc, cap = _cli(['fit-noise', SHIPPED_7HZ, '--mean-dwell-steps', '1'], capsys)
    assert rc == 2 and '> 1' in cap.err
    rc, cap = _cli(['fit-noise', SHIPPED_7HZ, '--particles', '40', '--mean-dwell-steps', '4',
                    '20'], capsys)
    assert rc == 0 and 'mean_dwell_steps: ' in cap.out
    assert sorted(float(line.split()[3]) for line in cap.out.splitlines()[1:3]) == [4.0, 20.0]
    # the likelihood's form: the demo bag's noise is Gaussian, the mixture's bulk
    rc, cap = _cli(['fit-noise', SHIPPED_7HZ, '--particles', '40', '--likelihood', 'mixture',
                    'student_t', '--json'], capsys)
    out = json.loads(cap.out)
    assert rc == 0 and sorted(r['likelihood'] for r in out['rows']) == ['mixture', 'student_t']
    assert out['best']['likelihood'] == 'mixture'
