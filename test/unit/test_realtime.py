"""
Tests of the real-time receding-horizon solves (chord tier of the transition, eq. (4.4)).

Batch gradients against the problem's own derivatives, the modified Hessian against its
definition, chord solutions against the exact solver from the same state, the vectorised
path-bound check against the per-particle one, and the fast filter against the exact one
(same seed, same data).
"""
import math

import numpy as np
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.recognition.recognizer import RecognizerConfig
from ocr_nodes.core.recognition.tiers.chord import (BatchGradient, ChordNewton, ChordTier,
                                                    farthest_point_representatives,
                                                    modified_hessian)
from ocr_nodes.core.recognition.tiers.exact import ExactTier
from ocr_nodes.core.recognition.tiers.newton import NewtonTier
from ocr_nodes.core.recognition.transition import RecedingHorizonTransition
import pytest

REST = np.r_[0.0, 0.0, 0.5 * math.pi, 0.1, 0.0, 0.0, 0.0, 0.0]
#: Newton iterations of the transitions here (fewer than the recognizer's)
NEWTON_ITERATIONS = 8


def _transition(ocps, library, cluster_size=16):
    """Build a transition: chord, Newton and exact tiers, NEWTON_ITERATIONS Newton iterations."""
    newton = NewtonTier(ocps, NEWTON_ITERATIONS)
    chord = ChordTier(ocps, RecognizerConfig.chord_steps, newton=newton,
                      cluster_size=cluster_size)
    return RecedingHorizonTransition(ocps, library, REST, [chord, newton, ExactTier(library)])


@pytest.fixture(scope='module')
def library():
    return load_library()


@pytest.fixture(scope='module')
def parts(library):
    """Arm (1.75 m, 70 kg), its M = 21 problem and a transition with the chord tier."""
    from ocr_nodes.core.model.arms import arm_model
    from ocr_nodes.core.recognition.recognizer import build_ocps
    arm = arm_model(library.arm, 1.75, 70.0)
    ocps = build_ocps(arm, library, horizon_points=21, tf_min_s=0.1)
    return arm, ocps, _transition(ocps, library)


def _plans(transition, n, seed, noise=(0.01, 0.1)):
    """States along the nominal plans at random times plus noise; rows of parameters."""
    rng = np.random.default_rng(seed)
    ocp = transition.mode_ocps[0]
    modes = rng.integers(0, transition.n_modes, n)
    times = rng.uniform(0.0, 0.8, n)
    x = np.array([ocp.state_at(REST, transition.nominal_z[m], t) for m, t in zip(modes, times)])
    x += rng.standard_normal(x.shape) * np.r_[[noise[0]] * 4, [noise[1]] * 4]
    z = transition.nominal_z[modes].copy()
    z[:, -1] = np.log(np.maximum(np.exp(z[:, -1]) - times, 0.1))
    params = transition.params(ocp, x, modes)
    return x, modes, z, params


def test_batch_gradient_matches_the_problem_derivatives(parts):
    _, ocps, transition = parts
    ocp = ocps['reach']
    x, _, z, params = _plans(transition, 37, seed=0)   # 37: one padded map
    z = z + 0.02 * np.random.default_rng(1).standard_normal(z.shape)
    grad = BatchGradient(ocp)
    j, g = grad(z, params)
    for i in range(z.shape[0]):
        j_ref, g_ref, _ = ocp._derivatives(z[i], params[i])
        assert j[i] == pytest.approx(j_ref, rel=1e-10, abs=1e-10)
        np.testing.assert_allclose(g[i], g_ref, rtol=1e-8, atol=1e-8 * max(1.0, abs(j_ref)))


def test_modified_hessian_replaces_eigenvalues_by_their_moduli():
    rng = np.random.default_rng(2)
    a = rng.standard_normal((5, 6, 6))
    h = a + np.swapaxes(a, 1, 2)
    hm = modified_hessian(h)
    for k in range(5):
        eig, vec = np.linalg.eigh(h[k])
        np.testing.assert_allclose(np.linalg.eigvalsh(hm[k]), np.sort(np.abs(eig)),
                                   rtol=1e-10, atol=1e-10)
        # same eigenvectors: hm commutes with h
        np.testing.assert_allclose(hm[k] @ h[k], h[k] @ hm[k], atol=1e-9)
    pd = a @ np.swapaxes(a, 1, 2) + np.eye(6)
    np.testing.assert_allclose(modified_hessian(pd), pd, rtol=1e-10, atol=1e-10)


def test_chord_solutions_agree_with_the_exact_solver(library, parts):
    _, ocps, transition = parts
    ocp = ocps['reach']
    dt = 1.0 / 30.0
    x, modes, z, params = _plans(transition, 40, seed=3)
    # converged plans from nearby states, their Hessians, then a fresh noise perturbation
    z_ref = np.empty_like(z)
    for m in np.unique(modes):
        sel = modes == m
        z_ref[sel], ok = ocp.solve_batch(x[sel], library.targets[m], transition.w_p[m],
                                         transition.w_v[m], z[sel])
        assert np.all(ok)
    _, _, h = transition.ocps['reach'].derivatives_rows(z_ref, params)
    noise_std = np.r_[[0.01] * 4, [0.1] * 4]
    x_new = x + np.random.default_rng(4).standard_normal(x.shape) * noise_std
    p_new = transition.params(ocp, x_new, modes)
    chord = transition.tier('chord').solvers['reach']
    z_c, ok, _, error, evaluations = chord.solve(z_ref, p_new, modified_hessian(h), x_new, dt,
                                                 steps=16)
    assert np.mean(ok) >= 0.8 and evaluations <= 16 * x.shape[0]
    gaps = []
    for i in np.flatnonzero(ok):
        m = modes[i]
        z_e, good = ocp.solve_batch(x_new[i:i + 1], library.targets[m], transition.w_p[m],
                                    transition.w_v[m], z_c[i:i + 1])
        assert good[0]
        gap = np.max(np.abs(ocp.state_at(x_new[i], z_e[0], dt)
                            - ocp.state_at(x_new[i], z_c[i], dt)))
        # the estimate rho / (1 - rho) |change| is not a bound (BFGS steps converge faster
        # than linearly, so rho varies; it was up to 10x optimistic here): the accepted
        # states are within ten tolerances, and typically within one
        assert error[i] <= chord.state_tol and gap <= 10.0 * chord.state_tol
        gaps.append(gap)
        assert ocp.kkt_error(z_c[i], x_new[i], library.targets[m], transition.w_p[m],
                             transition.w_v[m]) < 1e-3 * max(1.0, ocp.objective(
                                 z_c[i], x_new[i], library.targets[m], transition.w_p[m],
                                 transition.w_v[m]))
    assert np.median(gaps) <= chord.state_tol


def test_vectorised_path_check_equals_the_per_particle_one(parts):
    _, ocps, transition = parts
    x, _, z, _ = _plans(transition, 25, seed=5, noise=(0.3, 3.0))
    z = z + np.random.default_rng(6).standard_normal(z.shape) * 2.0
    ocp = ocps['reach']
    chord = ChordNewton(ocp, BatchGradient(ocp))
    a = chord.path_violation(z, x)
    # reference: the problem's own constraints, one particle at a time
    b = np.array([max(0.0, -float(np.min(ocp.path.constraints(zi, xi,
                                                              *ocp.path_bounds_for(xi)))))
                  for zi, xi in zip(z, x)])
    assert np.any(a > 0.0)   # the perturbation violates some bounds
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)
    newton = transition.tier('newton').solvers['reach']
    np.testing.assert_array_equal(newton.path_violation(z, x), a)
    # the compiled check (PathCheck, used when a C compiler is there) against the numpy one
    from ocr_nodes.core.ocp.path_bounds import path_violation_numpy
    assert getattr(ocp, '_ocr_path_check').compiled
    np.testing.assert_allclose(a, path_violation_numpy(ocp, z, x), rtol=1e-12, atol=1e-12)


def test_transition_uses_the_chord_tier_and_counts_its_fallbacks(library, parts):
    _, ocps, transition = parts
    ocp = ocps['reach']
    dt = 1.0 / 30.0
    x, modes, z, _ = _plans(transition, 60, seed=7)
    memory = transition.initial_memory(60)
    memory['z'][np.arange(60), modes] = z
    memory['plan_mode'][:] = modes
    x1, memory, info1 = transition(x, modes, memory, dt)
    # no Hessian in the memory yet: chord steps only from the representatives' plans
    assert info1['chord_share'] == info1['borrowed_share'] and info1['newton_share'] > 0.0
    assert np.all(np.isfinite(memory['hess']))
    noise_std = np.r_[[0.01] * 4, [0.1] * 4]
    x2 = x1 + np.random.default_rng(8).standard_normal(x1.shape) * noise_std
    warm = transition.warm_starts(memory, modes, dt)
    x_next, mem2, info2 = transition(x2, modes, memory, dt)
    assert info2['chord_share'] >= 0.8
    assert 0.0 <= info2['fallback_share'] <= 1.0 - info2['chord_share']
    for m in np.unique(modes):
        sel = np.flatnonzero(modes == m)
        z_e, ok = ocp.solve_batch(x2[sel], library.targets[m], transition.w_p[m],
                                  transition.w_v[m], warm[sel])
        good = sel[ok]
        np.testing.assert_allclose(x_next[good], ocp.state_at(x2[good], z_e[ok], dt),
                                   atol=1e-5)


def test_fast_filter_posteriors_follow_the_exact_filter(library, parts):
    from ocr_nodes.bench.recognizer import _stream, fidelity
    arm, ocps, _ = parts
    times, hand = _stream(library, ocps['reach'], arm, 30.0, 7, np.random.default_rng(0))
    out = fidelity(library, arm, ocps, times, hand, 40, 30.0, seed=1, samples_per_step=8)
    assert out['exact_resolve_success'] == 1.0
    assert out['control_rel_rms'] < 1e-2 and out['control_rel_max'] < 5e-2
    assert out['posterior_tv'] <= 0.02
    # the Monte-Carlo spread beside it: two exact filters of different seeds
    assert 0.0 <= out['posterior_tv_seeds_mean'] <= out['posterior_tv_seeds'] <= 1.0
    assert out['speedup_vs_exact'] > 1.0


def _corner_plan(transition, x, mode):
    """
    Plan with the final joint angles in the corner of their box, the rest optimised.

    With the gradient pointing out of the box in all four angles this is a KKT point of the
    box-constrained problem, a local optimum far above the global one.
    """
    ocp = transition.ocps['reach']
    p = transition.params(ocp, x[None], np.array([mode]))
    z = np.r_[ocp.z_upper[0], ocp.z_lower[1], ocp.z_upper[2], ocp.z_upper[3], [0.0] * 5]
    free = slice(4, 9)
    for _ in range(40):
        _, g, h = ocp.derivatives_rows(z[None], p)
        d = -np.linalg.solve(h[0][free, free], g[0][free])
        d *= min(1.0, 0.5 / np.max(np.abs(d)))
        z[free] = np.clip(z[free] + d, ocp.z_lower[free], ocp.z_upper[free])
    j, g, h = ocp.derivatives_rows(z[None], p)
    return z, j[0], g[0], h[0]


def test_chord_solutions_uphill_of_the_warm_start_are_rejected(library, parts):
    # On bags/demo_reach_30hz (1000 particles, seed 0) the chord tier accepted plans with
    # all four final joint angles at their bounds, J 300 .. 1200 above the particle's own
    # warm start: undamped chord steps (no line search) jump into the corner of the joint
    # box, where the projected iteration has a fixed point. The donor path then spread
    # them to the particles entering the mode (80.6 % frame accuracy against 95.9 % without
    # the chord tier).
    _, ocps, transition = parts
    ocp = ocps['reach']
    dt = 1.0 / 30.0
    mode = 2
    target, w_p, w_v = library.targets[mode], transition.w_p[mode], transition.w_v[mode]
    x = ocp.state_at(REST, transition.nominal_z[mode], 0.1)
    z_c, j_c, g_c, h_c = _corner_plan(transition, x, mode)
    assert g_c[0] < 0.0 and g_c[1] > 0.0 and g_c[2] < 0.0 and g_c[3] < 0.0
    assert np.max(np.abs(g_c[4:])) < 1e-8
    offset = 1e-3 * np.r_[1.0, -1.0, 1.0, 1.0, 10.0, 10.0, -10.0, 10.0]
    states = np.stack([x + offset, x - offset])
    z_min, ok = ocp.solve_batch(states[1:], target, w_p, w_v, transition.nominal_z[mode][None])
    j_min = ocp.objective(z_min[0], states[1], target, w_p, w_v)
    j_warm = ocp.objective(transition.nominal_z[mode], states[1], target, w_p, w_v)
    assert ok[0] and j_c > j_warm + 100.0
    # from the corner, the chord map converges to the corner of a nearby state; it is
    # accepted only against its own start, not against a lower warm start
    chord = transition.tier('chord').solvers['reach']
    p1 = transition.params(ocp, states[1:], np.array([mode]))
    hm = modified_hessian(h_c[None])
    _, accepted, _, _, _ = chord.solve(z_c[None], p1, hm, states[1:], dt, steps=16)
    _, capped, _, _, _ = chord.solve(z_c[None], p1, hm, states[1:], dt, steps=16,
                                     j_max=np.array([j_warm]))
    assert accepted[0] and not capped[0]
    # particle 0's lineage planned the corner (shifted by dt it is the corner again);
    # particle 1, in a nearby state, enters the mode and borrows particle 0's plan
    memory = transition.initial_memory(2)
    memory['z'][0, mode] = z_c
    memory['z'][0, mode, -1] = math.log(math.exp(z_c[-1]) + dt)
    memory['plan_mode'][0] = mode
    memory['hess'][0] = hm[0]
    memory['plan_mode'][1] = 0
    x_next, memory, info = transition(states, np.array([mode, mode]), memory, dt)
    assert info['chord_share'] >= 0.5
    # particle 1 gets what the Newton tier gets from its own warm start
    j_1 = ocp.objective(memory['z'][1, mode], states[1], target, w_p, w_v)
    assert j_1 == pytest.approx(j_min, rel=1e-6)
    np.testing.assert_allclose(x_next[1], ocp.state_at(states[1], z_min[0], dt), atol=1e-5)


def _recorded_chord_calls(library, n_particles=300, n_steps=12):
    """Record the chord solves of the last step of a seeded recognizer on the demo bag."""
    from ocr_nodes.core.files.bags import read_skeleton_bag
    from ocr_nodes.core.recognition.offline import track_observations
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    import pathlib
    bag = pathlib.Path(__file__).resolve().parents[2] / 'bags' / 'demo_reach_30hz'
    obs = track_observations(read_skeleton_bag(str(bag)))
    config = RecognizerConfig(n_particles=n_particles, height_m=round(float(obs.height_m), 3))
    rec = Recognizer(library, config, np.random.default_rng(0))
    calls = []
    for action, chord in rec.transition.tier('chord').solvers.items():
        def record(*args, chord=chord, solve=chord.solve, **kwargs):
            calls.append((chord, args, kwargs))
            return solve(*args, **kwargs)
        chord.solve = record
    for i in range(n_steps):
        calls.clear()
        rec.step(obs.times[i], obs.hand[i])
    for chord in rec.transition.tier('chord').solvers.values():
        del chord.solve   # the class's method again
    return calls


def test_fused_chord_step_reproduces_the_numpy_iteration(library, parts):
    # the iteration in generated C (ChordDriver: gradient, ChordStep, acceptance rules)
    # against the numpy reference on the batches of a real recognizer step (seeded): same
    # accepted particles, same iterates up to the rounding of the linear solve (Cholesky in
    # C against LAPACK's LU), same evaluation count
    calls = _recorded_chord_calls(library)
    assert calls and all(chord.fused is not None for chord, _, _ in calls)
    accepted = 0
    for chord, args, kwargs in calls:
        z_f, ok_f, h_f, err_f, ev_f = chord.solve(*args, **kwargs)
        z_n, ok_n, h_n, err_n, ev_n = chord.solve_numpy(*args, **kwargs)
        np.testing.assert_array_equal(ok_f, ok_n)
        assert ev_f == ev_n
        np.testing.assert_allclose(z_f, z_n, rtol=0.0, atol=1e-9)
        np.testing.assert_allclose(z_f[ok_f], z_n[ok_n], rtol=0.0, atol=1e-12)
        # the BFGS update of the last, tiny secant pair (|s| ~ 1e-8) carries the rounding
        # of the iterates into H~ at ~1e-6 relative; H~ sets only the rate of later solves
        scale = np.max(np.abs(h_n), axis=(1, 2), keepdims=True)
        assert np.all(np.abs(h_f - h_n) <= 1e-5 * scale)
        np.testing.assert_array_equal(np.isfinite(err_f), np.isfinite(err_n))
        fin = np.isfinite(err_n) & ok_n
        np.testing.assert_allclose(err_f[fin], err_n[fin], rtol=1e-6, atol=1e-12)
        accepted += int(np.count_nonzero(ok_f))
    assert accepted >= 200


def test_buffered_gradient_equals_the_converting_call(parts):
    _, ocps, transition = parts
    x, _, z, params = _plans(transition, 70, seed=8)   # one full map and one padded
    buffered = BatchGradient(ocps['reach'])
    plain = BatchGradient(ocps['reach'], buffered=False)
    assert buffered._buffers is not None and plain._buffers is None
    for rows in (slice(0, 70), slice(3, 9), slice(5, 6)):
        j_b, g_b = buffered(z[rows], params[rows])
        j_p, g_p = plain(z[rows], params[rows])
        np.testing.assert_array_equal(j_b, j_p)
        np.testing.assert_array_equal(g_b, g_p)


def test_a_chord_that_cannot_meet_its_cap_stops_early(library, parts):
    # give_up: J more than max(1, |cap|) above the cap after a step is another basin, not a
    # late convergence; the particle is left to the next tier after two gradients (a cap
    # of -1 gives up at any J > 0)
    _, ocps, transition = parts
    x, modes, z, params = _plans(transition, 12, seed=9)
    _, _, h = transition.ocps['reach'].derivatives_rows(z, params)
    chord = transition.tier('chord').solvers['reach']
    j0 = chord.gradient(z, params)[0]
    assert np.all(j0 > 0.0)
    _, ok, _, _, evaluations = chord.solve(z, params, modified_hessian(h), x, 1.0 / 30.0,
                                           steps=16, j_max=np.full(12, -1.0))
    assert not np.any(ok) and evaluations <= 2 * 12
    _, ok_n, _, _, ev_n = chord.solve_numpy(z, params, modified_hessian(h), x, 1.0 / 30.0,
                                            steps=16, j_max=np.full(12, -1.0))
    assert not np.any(ok_n) and ev_n == evaluations


def test_representatives_are_farthest_points_and_owners_the_nearest(parts):
    _, _, transition = parts
    rng = np.random.default_rng(10)
    x = rng.standard_normal((90, 8)) * np.r_[[0.1] * 4, [1.0] * 4]
    modes = rng.integers(0, 3, 90)
    index = np.flatnonzero(rng.random(90) < 0.8)
    scale = np.r_[[1.0] * 4, [0.1] * 4]
    reps, owner = farthest_point_representatives(x, modes, index, 10, scale)
    assert np.all(owner[np.setdiff1d(np.arange(90), index)] == -1)
    for mode in np.unique(modes[index]):
        rows = index[modes[index] == mode]
        mine = reps[modes[reps] == mode]
        assert mine.size == math.ceil(rows.size / 10) and np.all(np.isin(mine, rows))
        d = np.sum(((x[rows, None, :] - x[None, mine, :]) * scale) ** 2, axis=2)
        np.testing.assert_array_equal(owner[rows], mine[np.argmin(d, axis=1)])
        # farthest-point order: each representative was the farthest from those before it
        for k in range(1, mine.size):
            dk = np.min(np.sum(((x[rows, None, :] - x[None, mine[:k], :]) * scale) ** 2,
                               axis=2), axis=1)
            assert np.sum(((x[mine[k]] - x[mine[:k]]) * scale) ** 2, axis=1).min() == \
                pytest.approx(dk.max())


def test_particles_entering_a_mode_far_from_its_plans_go_through_representatives(
        library, parts):
    # 40 particles enter mode 1 from mode 0, far from the mode's nominal plan and with no
    # particle solved in mode 1: three representatives (one per 16) go through the Newton
    # tier (8 iterations here, which leave them within ~3e-5 of the optimum but short of its
    # test), all 40 then converge by chord steps from their representative's iterate
    _, ocps, transition = parts
    ocp = ocps['reach']
    dt = 1.0 / 7.0
    mode = 1
    rng = np.random.default_rng(11)
    x_b = ocp.state_at(REST, transition.nominal_z[0], 0.3)
    states = x_b + rng.standard_normal((40, 8)) * np.r_[[0.01] * 4, [0.1] * 4]
    memory = transition.initial_memory(40)
    memory['plan_mode'][:] = 0
    modes = np.full(40, mode)
    x_next, memory, info = transition(states, modes, memory, dt)
    assert info['hessian_refresh_share'] == pytest.approx(3 / 40)
    assert info['borrowed_share'] == 1.0 and info['fallback_share'] == 0.0
    assert info['gradients_per_solve'] <= 8.0
    z_e, ok = ocp.solve_batch(states, library.targets[mode], transition.w_p[mode],
                              transition.w_v[mode], transition.nominal_z[modes])
    assert np.all(ok)
    np.testing.assert_allclose(x_next, ocp.state_at(states, z_e, dt), atol=1e-5)
    # without the representatives the same particles need the Newton tier or the exact one
    plain = _transition(ocps, library, cluster_size=0)
    memory = plain.initial_memory(40)
    memory['plan_mode'][:] = 0
    _, _, info_plain = plain(states, modes, memory, dt)
    assert info_plain['borrowed_share'] == 0.0
    assert info_plain['newton_share'] + info_plain['fallback_share'] >= 0.5


def test_recognizer_entry_points_use_one_blas_thread():
    # one core per recognizer: the node, ocr recognize and the benchmark limit BLAS
    import subprocess
    import sys
    code = ('import threadpoolctl\n'
            'from ocr_nodes.core.blas import limit_process\n'
            'before = {i["internal_api"]: i["num_threads"] for i in '
            'threadpoolctl.threadpool_info() if i["user_api"] == "blas"}\n'
            'assert limit_process() and limit_process()\n'
            'after = [i["num_threads"] for i in threadpoolctl.threadpool_info() '
            'if i["user_api"] == "blas"]\n'
            'print(before, after)\n'
            'assert after and all(n == 1 for n in after)\n'
            # the libraries the filter loads later (scipy's own OpenBLAS) are limited too
            'import ocr_nodes.core.recognition.filter\n'
            'late = [i["num_threads"] for i in threadpoolctl.threadpool_info() '
            'if i["user_api"] == "blas"]\n'
            'assert len(late) >= len(after) and all(n == 1 for n in late), late\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120)
    assert out.returncode == 0, out.stderr


def test_hand_written_chord_step_equals_the_symbolic_step(parts):
    # ChordDriver's step in hand-written C (in lanes) against ChordStep.function (CasADi)
    # on packed columns of real problems: first and later iterations, variables held at
    # bounds, BFGS updates taken and skipped; same flags, numbers equal up to rounding
    _, ocps, transition = parts
    chord = transition.tier('chord').solvers['reach']
    driver, step = chord.fused, chord.fused.step
    assert driver is not None and driver.hand_step and driver.lanes > 1
    x, _, z, params = _plans(transition, 64, seed=11)   # a multiple of 2, 4 and 8 lanes
    rng = np.random.default_rng(12)
    z_prev = chord.ocp.clip(z + 0.01 * rng.standard_normal(z.shape))
    z[:10, 0] = chord.lower[0]           # held where the gradient points out
    z[10:20, -1] = chord.upper[-1]
    _, g, h = chord.ocp.derivatives_rows(z, params)
    _, g_prev, _ = chord.ocp.derivatives_rows(z_prev, params)
    cols = np.zeros((64, step.n_in))
    cols[:, step.inp['z']] = z
    cols[:, step.inp['h']] = modified_hessian(h).reshape(64, -1)
    cols[:, step.inp['g']] = g
    cols[:, step.inp['j']] = chord.gradient(z, params)[0][:, None]
    cols[:, step.inp['z_prev']] = z_prev
    cols[:, step.inp['g_prev']] = np.where(np.arange(64)[:, None] % 3 == 0, g, g_prev)
    cols[:, step.inp['n_prev']] = rng.uniform(0.0, 1.0, 64)[:, None]
    cols[:, step.inp['x_cur']] = x + 1e-4 * rng.standard_normal(x.shape)
    cols[:, step.inp['x0']] = x
    cols[:, step.inp['cap']] = cols[:, step.inp['j']] + rng.uniform(-1.0, 1.0, (64, 1))
    flags = [step.out[k].start for k in ('keep', 'done', 'descent')]
    for first in (1.0, 0.0):
        const = np.r_[chord.lower, chord.upper, 1.0 / 30.0, first, 0.5, 10.0, 10.0, 1e3,
                      0.5, 1e-9]
        hand = driver.step_lanes(cols, const)
        symbolic = np.asarray(step.function.map(64)(cols.T, const)).T
        np.testing.assert_array_equal(hand[:, flags], symbolic[:, flags])
        finite = np.isfinite(symbolic)   # est is infinite where rho >= 1 (first steps)
        np.testing.assert_array_equal(np.isfinite(hand), finite)
        np.testing.assert_array_equal(hand[~finite], symbolic[~finite])
        scale = np.maximum(1.0, np.abs(symbolic[finite]))
        assert np.all(np.abs(hand[finite] - symbolic[finite]) <= 1e-9 * scale)
    assert 0 < np.count_nonzero(hand[:, flags[1]]) < 64   # some done, some not


def test_fused_newton_reproduces_the_numpy_iteration(parts):
    # BatchedNewton in generated C (NewtonDriver: Jacobi eigen-decomposition, damping,
    # Armijo, state test) against the numpy reference: same converged problems, same
    # derivative evaluations, iterates equal up to the rounding of the eigen-decomposition
    from ocr_nodes.core.recognition.tiers.newton import BatchedNewton
    _, ocps, transition = parts
    x, _, z, params = _plans(transition, 40, seed=13)
    z = z + 0.05 * np.random.default_rng(14).standard_normal(z.shape)
    newton = BatchedNewton(ocps['reach'])
    assert newton.fused is not None
    for iterations, kwargs in ((8, {'x0': x, 'dt': 1.0 / 30.0}), (3, {'x0': x, 'dt': 0.15}),
                               (6, {})):
        z_f, ok_f, ev_f = newton.solve(z, params, iterations, 1e-3, **kwargs)
        z_n, ok_n, ev_n = newton.solve_numpy(z, params, iterations, 1e-3, **kwargs)
        np.testing.assert_array_equal(ok_f, ok_n)
        assert ev_f == ev_n
        np.testing.assert_allclose(z_f, z_n, rtol=0.0, atol=1e-9)
    assert np.count_nonzero(ok_f) >= 20


def test_threaded_chord_driver_gives_the_single_thread_results(parts):
    # solver_threads: the batch split into contiguous chunks, one ctypes call per thread;
    # every problem is solved by the same code, so the results are the same bit for bit
    from ocr_nodes.core.ocp.path_bounds import path_check
    from ocr_nodes.core.recognition.tiers.chord_driver import ChordDriver
    _, ocps, transition = parts
    chord = transition.tier('chord').solvers['reach']
    one = chord.fused
    two = ChordDriver(chord.gradient.function, one.step, chord.ocp.n_params,
                      path=path_check(chord.ocp), threads=2)
    x, _, z, params = _plans(transition, 300, seed=15)
    _, _, h = chord.ocp.derivatives_rows(z, params)
    hm = modified_hessian(h)
    const = np.r_[chord.lower, chord.upper, 1.0 / 30.0, 1.0, chord.rho_max, chord.ztol,
                  chord.state_tol, chord.kkt_tol, chord.max_first_step, chord.descent_tol]
    a = one(z, hm, x, None, params, const, 16, chord.give_up)
    b = two(z, hm, x, None, params, const, 16, chord.give_up)
    assert two._pool is not None   # it did split the batch
    for u, v in zip(a, b):
        np.testing.assert_array_equal(u, v)
    assert np.count_nonzero(a[2]) >= 100


def _lane_library(fun, mvec):
    """Compile ``lane_source(fun)`` with a loop over blocks of lanes; return (lib, lanes)."""
    import ctypes

    from ocr_nodes.core.codegen import compile_fast_source, lane_source
    n_in, n_out = fun.n_in(), fun.n_out()
    ins = ', '.join('const double *i%d' % i for i in range(n_in))
    outs = ', '.join('double *o%d' % i for i in range(n_out))
    call = ', '.join(['i%d + b * %d * OCR_LANES' % (i, fun.nnz_in(i)) for i in range(n_in)]
                     + ['o%d + b * %d * OCR_LANES' % (i, fun.nnz_out(i)) for i in range(n_out)])
    source = (('#define OCR_USE_MVEC 1\n' if mvec else '') + lane_source(fun, 'f_lanes')
              + 'int lanes(void) { return OCR_LANES; }\n'
              + 'void blocks(long n, %s, %s) {\n  long b;\n' % (ins, outs)
              + '  for (b = 0; b < n; ++b) f_lanes(%s);\n}\n' % call)
    path = compile_fast_source('test_lanes', source, libraries=('-lmvec',) if mvec else ())
    if path is None:
        return None, 0
    lib = ctypes.CDLL(path)
    return lib, int(lib.lanes())


@pytest.mark.parametrize('mvec', [True, False])
def test_lane_source_evaluates_the_function_in_every_lane(mvec):
    # lane_source: one vector statement per SX instruction, problems in the lanes; against
    # CasADi's own evaluation of the same function at random points (libmvec's sin / cos /
    # exp / log within a few ulp of libm's, the rest, fmin / fmax / fabs included, the same
    # operations per lane)
    import ctypes
    import casadi as ca
    from ocr_nodes.core.codegen import lane_source
    x, p = ca.SX.sym('x', 3), ca.SX.sym('p', 2)
    expr = ca.vertcat(ca.sin(x[0]) * p[0] + 2.5 * ca.cos(x[1] - x[2]) / (1.0 + x[0] ** 2),
                      ca.exp(-x[1]) * ca.log(1.5 + ca.fabs(x[2])) - ca.sqrt(2.0 + p[1] ** 2),
                      -x[0] / (3.0 + p[1]) + 1.0 / (2.0 + x[2] ** 2),
                      ca.fmin(x[0], p[0]) + ca.fmax(x[1] * p[1], -0.3))
    fun = ca.Function('lane_test', [x, p], [expr, ca.dot(expr, expr)])
    lib, lanes = _lane_library(fun, mvec)
    if lib is None:
        pytest.skip('no C compiler (or no libmvec) here')
    assert lanes in (2, 4, 8)
    rng = np.random.default_rng(3)
    blocks = 5
    xs = rng.uniform(-2.0, 2.0, (blocks * lanes, 3))
    ps = rng.uniform(-1.0, 1.0, (blocks * lanes, 2))

    def soa(a):     # (blocks * lanes, k) -> blocks of (k, lanes)
        return np.ascontiguousarray(a.reshape(blocks, lanes, -1).transpose(0, 2, 1))
    o0, o1 = np.empty((blocks, 4, lanes)), np.empty((blocks, 1, lanes))
    ptr = ctypes.POINTER(ctypes.c_double)
    xs_b, ps_b = soa(xs), soa(ps)
    lib.blocks(ctypes.c_long(blocks), *(a.ctypes.data_as(ptr) for a in (xs_b, ps_b, o0, o1)))
    got0 = o0.transpose(0, 2, 1).reshape(-1, 4)
    got1 = o1.reshape(-1)
    w0, w1 = (np.asarray(v) for v in fun.map(blocks * lanes)(xs.T, ps.T))
    np.testing.assert_allclose(got0, w0.T, rtol=1e-13, atol=1e-14)
    np.testing.assert_allclose(got1, w1.ravel(), rtol=1e-13, atol=1e-14)
    with pytest.raises(ValueError, match='not an SX'):
        mx = ca.MX.sym('m')
        lane_source(ca.Function('m', [mx], [2 * mx]), 'm_lanes')


def test_lane_gradient_driver_reproduces_the_one_by_one_driver(parts):
    # the chord driver with the gradient, the step and the path check evaluated for
    # OCR_LANES problems at once against the driver without lanes (the gradient problem by
    # problem, the generated code of the symbolic step): the same accepted problems and
    # gradient counts, iterates equal up to rounding (libmvec's sin / cos among it)
    from ocr_nodes.core.ocp.path_bounds import path_check
    from ocr_nodes.core.recognition.tiers.chord_driver import ChordDriver
    _, ocps, transition = parts
    chord = transition.tier('chord').solvers['reach']
    lanes = chord.fused
    one = ChordDriver(chord.gradient.function, lanes.step, chord.ocp.n_params,
                      path=path_check(chord.ocp), lanes=False)
    assert lanes.lanes in (2, 4, 8) and one.lanes == 1
    x, _, z, params = _plans(transition, 203, seed=16)   # not a multiple of the lanes
    _, _, h = chord.ocp.derivatives_rows(z, params)
    hm = modified_hessian(h)
    rng = np.random.default_rng(17)
    x = x + np.r_[np.full(4, 0.01), np.full(4, 0.1)] * rng.standard_normal(x.shape)
    const = np.r_[chord.lower, chord.upper, 1.0 / 30.0, 1.0, chord.rho_max, chord.ztol,
                  chord.state_tol, chord.kkt_tol, chord.max_first_step, chord.descent_tol]
    a = lanes(z, hm, x, None, params, const, 16, chord.give_up)
    b = one(z, hm, x, None, params, const, 16, chord.give_up)
    np.testing.assert_array_equal(a[2], b[2])
    assert a[4] == b[4]
    np.testing.assert_allclose(a[0], b[0], rtol=0.0, atol=1e-10)
    assert np.count_nonzero(a[2]) >= 100


def _donors_by_loop(x0, modes, solved, index, scale, max_donors):
    """nearest_donors by its definition, one particle and one candidate at a time."""
    out = []
    for i in index:
        cand = [j for j in range(x0.shape[0]) if solved[j] and modes[j] == modes[i]]
        if len(cand) > max_donors:
            cand = [cand[k] for k in np.linspace(0, len(cand) - 1, max_donors).astype(int)]
        d2 = [float(np.sum(((x0[i] - x0[j]) * scale) ** 2)) for j in cand]
        out.append(cand[int(np.argmin(d2))] if cand else -1)
    return np.array(out, dtype=int)


@pytest.mark.parametrize('fused', [True, False])
def test_nearest_donors_against_the_definition(fused, monkeypatch):
    import ocr_nodes.core.recognition.tiers.chord as chord
    # the one-block path for a step's few open particles, the per-mode blocks for many
    monkeypatch.setattr(chord, '_FUSED_DONOR_PAIRS', 1 << 40 if fused else 0)
    rng = np.random.default_rng(11)
    scale = np.r_[np.ones(4), np.full(4, 0.1)]
    for n, k, max_donors in ((40, 3, 1024), (300, 5, 16), (200, 1, 7), (50, 6, 1024)):
        x0 = rng.standard_normal((n, 8))
        modes = rng.integers(0, k, n)
        solved = rng.random(n) < 0.6
        solved[modes == k - 1] = False              # a mode without a donor
        index = np.flatnonzero(~solved)
        got = chord.nearest_donors(x0, modes, solved, index, scale, max_donors)
        want = _donors_by_loop(x0, modes, solved, index, scale, max_donors)
        # the expansion |a|^2 + |b|^2 - 2 a.b may order a near tie differently: compare the
        # distances of the chosen donors
        assert np.array_equal(got < 0, want < 0)
        has = want >= 0
        d_got = np.sum(((x0[index[has]] - x0[got[has]]) * scale) ** 2, axis=1)
        d_want = np.sum(((x0[index[has]] - x0[want[has]]) * scale) ** 2, axis=1)
        np.testing.assert_allclose(d_got, d_want, rtol=1e-12, atol=1e-14)
        assert np.all(modes[got[has]] == modes[index[has]]) and np.all(solved[got[has]])
    assert chord.nearest_donors(x0, modes, np.zeros(n, bool), index, scale).tolist() == \
        [-1] * index.size
