"""The hand-space family of plans (ocp.hand_path): its states, its problem and its filter."""
import casadi as ca
import numpy as np
from ocr_nodes.core.model.arms import arm_model
from ocr_nodes.core.ocp.cubic import cubic_states, CubicOCP, DEFAULT_JOINT_BOUNDS
from ocr_nodes.core.ocp.hand_path import HandPath
from ocr_nodes.core.recognition.primitives import load_library
from ocr_nodes.core.recognition.recognizer import (build_ocps, family_switching, HAND_KEY,
                                                   Recognizer, RecognizerConfig, REST_Q_3D)
from ocr_nodes.core.recognition.tiers.chord_driver import ChordStep
import pytest

REST = np.array([0.0, 0.0, 0.5 * np.pi, 0.35])
RAISED = np.array([0.3, -0.9, 0.9, 1.2])


@pytest.fixture(scope='module')
def arm():
    return arm_model('3d', 1.75, 70.0)


@pytest.fixture(scope='module')
def family(arm):
    return HandPath(arm)


@pytest.fixture(scope='module')
def hand_ocp(arm):
    """Build the recognizer's problem (6 Gauss points) on hand plans, in the CasADi VM."""
    return CubicOCP(arm, 'reach', M=6, quadrature='gauss', tf_bounds=(0.1, 4.0),
                    use_compiler=False, path='hand')


def _states(family, x0, z, s):
    return [np.asarray(v).ravel() for v in family.function(s, x0, z)]


def _random_states(rng, n):
    lo, hi = (np.asarray(b, dtype=float) for b in DEFAULT_JOINT_BOUNDS[4])
    lo = lo.copy()
    lo[3] = 0.15    # bent elbows: the family keeps away from a straight arm
    for _ in range(n):
        yield (np.r_[rng.uniform(lo, hi), rng.normal(0.0, 1.0, 4)],
               np.r_[rng.uniform(lo, hi), rng.normal(0.0, 1.0, 4), np.log(rng.uniform(0.3, 1.5))])


def test_plans_start_and_end_at_their_states(family):
    rng = np.random.default_rng(3)
    for x0, z in _random_states(rng, 200):
        q0, qd0, _ = _states(family, x0, z, 0.0)
        q1, qd1, _ = _states(family, x0, z, 1.0)
        np.testing.assert_allclose(q0, x0[:4], atol=1e-9)
        np.testing.assert_allclose(qd0, x0[4:], atol=1e-8)
        np.testing.assert_allclose(q1, z[:4], atol=1e-9)
        np.testing.assert_allclose(qd1, z[4:8], atol=1e-8)


def test_rest_to_rest_hand_path_is_straight(arm, family):
    """The point of the family: the joints' cubic between the same states is an arc."""
    x0, z = np.r_[REST, np.zeros(4)], np.r_[RAISED, np.zeros(4), np.log(0.8)]
    s = np.linspace(0.0, 1.0, 41)
    q, _, _ = family.evaluate(x0, z, s)
    q_joint, _, _, _ = cubic_states(x0, z, s, 4)

    def off_line(hand):
        d = hand[-1] - hand[0]
        rel = hand - hand[0]
        return float(np.max(np.linalg.norm(rel - np.outer(rel @ d / (d @ d), d), axis=1)))

    assert off_line(arm.fk(q)) < 1e-9
    assert off_line(arm.fk(q_joint)) > 0.1


def test_velocities_and_accelerations_are_the_derivatives(family):
    """qd, qdd of the symbolic derivatives against central differences of q(s)."""
    rng = np.random.default_rng(4)
    h = 1e-5
    for x0, z in _random_states(rng, 20):
        tf = np.exp(z[-1])
        for s in (0.2, 0.5, 0.8):
            _, qd, qdd = _states(family, x0, z, s)
            qa, qda, _ = _states(family, x0, z, s + h)
            qb, qdb, _ = _states(family, x0, z, s - h)
            np.testing.assert_allclose((qa - qb) / (2 * h) / tf, qd, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose((qda - qdb) / (2 * h) / tf, qdd, rtol=1e-4, atol=1e-4)


def test_numpy_and_symbolic_states_agree(hand_ocp):
    rng = np.random.default_rng(5)
    pairs = list(_random_states(rng, 8))
    x0 = np.array([p[0] for p in pairs])
    z = np.array([p[1] for p in pairs])
    xs, zs, ts = ca.SX.sym('x0', 8), ca.SX.sym('z', 9), ca.SX.sym('t')
    f = ca.Function('f', [xs, zs, ts], [hand_ocp.state_at_sx(xs, zs, ts)])
    for t in (0.0, 0.05, 0.4, 10.0):   # 10 s: clipped to the end state
        batch = hand_ocp.state_at(x0, z, t)
        for i in range(len(pairs)):
            np.testing.assert_allclose(batch[i], np.asarray(f(x0[i], z[i], t)).ravel(),
                                       atol=1e-12)
    np.testing.assert_allclose(hand_ocp.state_at(x0, z, 10.0)[:, :4], z[:, :4], atol=1e-9)
    # one plan at several times, as the joint family broadcasts it
    many = hand_ocp.state_at(x0[0], z[0], np.array([0.0, 0.1, 0.2]))
    assert many.shape == (3, 8)
    np.testing.assert_allclose(many[1], hand_ocp.state_at(x0[0], z[0], 0.1), atol=1e-12)


def test_path_bounds_follow_the_family(hand_ocp):
    """Interior states of the hand plans, and the PHR gradient against differences."""
    rng = np.random.default_rng(6)
    (x0, z), = list(_random_states(rng, 1))
    path = hand_ocp.path
    q, qd = path.states(z, x0)
    q_ref, qd_ref, _ = hand_ocp._hand_path.evaluate(x0, z, hand_ocp.s_grid)
    np.testing.assert_allclose(q, q_ref, atol=1e-12)
    np.testing.assert_allclose(qd, qd_ref, atol=1e-12)
    bounds = hand_ocp.path_bounds_for(x0)
    rows = path.constraints_rows(z[None], x0[None], *(b[None] for b in bounds))
    np.testing.assert_allclose(rows[0], path.constraints(z, x0, *bounds), atol=1e-12)
    # tight bounds so that constraints are active, multipliers 0: value and gradient
    tight = (bounds[0], bounds[1], np.full(4, 0.5))
    lam = np.zeros_like(rows[0])
    value, grad, _ = path.augmentation(z, x0, tight, lam, 10.0)
    assert value > 0.0
    step = 1e-6
    for i in range(9):
        e = np.zeros(9)
        e[i] = step
        diff = (path.augmentation(z + e, x0, tight, lam, 10.0, derivatives=False)
                - path.augmentation(z - e, x0, tight, lam, 10.0, derivatives=False))
        assert diff / (2 * step) == pytest.approx(grad[i], rel=1e-5, abs=1e-6)
    with pytest.raises(ValueError, match='closed forms'):
        path.augmentation_numpy(z, x0, tight, lam, 10.0)


def test_forward_solve_reaches_on_a_straight_line(arm, hand_ocp):
    target = np.array([0.45, -0.15, -0.05])
    x0 = np.r_[REST, np.zeros(4)]
    sol = hand_ocp.solve(x0, target, 10 ** 3.5, 10 ** 2.5)
    assert sol.success, sol.message
    assert np.linalg.norm(sol.hand[-1] - target) < 0.01
    d = sol.hand[-1] - sol.hand[0]
    rel = sol.hand - sol.hand[0]
    # (within the ~0.1 mm that the optimum's small final speed bends it)
    assert np.max(np.linalg.norm(rel - np.outer(rel @ d / (d @ d), d), axis=1)) < 1e-3
    # gradient of the objective against differences (the CasADi graph through the IK)
    p = hand_ocp.params_vector(x0, target, 1e3, 1e2)
    z = sol.z + 0.01
    _, g, _ = hand_ocp._derivatives(z, p)
    for i in range(9):
        e = np.zeros(9)
        e[i] = 1e-6
        fd = (hand_ocp._objective(z + e, p) - hand_ocp._objective(z - e, p)) / 2e-6
        assert fd == pytest.approx(g[i], rel=1e-5, abs=1e-5)


def test_chord_step_plans_with_the_family(hand_ocp):
    """The generated chord step computes its planned state with the family's SX."""
    step = ChordStep(4, hand_ocp.state_at_sx, '_hand')
    rng = np.random.default_rng(7)
    (x0, z), = list(_random_states(rng, 1))
    col = np.zeros(step.n_in)
    names = dict(step.inp)
    col[names['z']] = z
    col[names['z_prev']] = z
    col[names['x0']] = x0
    col[names['h']] = np.eye(9).ravel()
    col[names['g']] = 1e-3 * rng.normal(size=9)
    lo, hi = hand_ocp.z_lower, hand_ocp.z_upper
    const = np.r_[lo, hi, 1.0 / 30.0, 1.0, 0.9, 1e-6, 1e-6, 1e-6, 1.0, 1e-9]
    out = np.asarray(step.function(col, const)).ravel()
    trial = out[step.out['z']]
    np.testing.assert_allclose(out[step.out['x_cur']],
                               hand_ocp.state_at(x0, trial, 1.0 / 30.0), atol=1e-12)


def test_recognizer_runs_on_hand_plans(arm, hand_ocp):
    library = load_library()
    config = RecognizerConfig(n_particles=24, plan_path='hand', solver_tiers=('exact',),
                              rest_mode=False)
    rec = Recognizer(library, config, rng=np.random.default_rng(0), arm=arm,
                     ocps={'reach': hand_ocp})
    assert rec.ocps['reach'].path_family == 'hand'
    hand = arm.fk(np.asarray(REST_Q_3D, dtype=float))
    target = library.targets[0]
    for k in range(8):
        result = rec.step(k / 30.0, hand + (k / 8.0) * (target - hand))
        assert np.all(np.isfinite(result.probabilities))
        assert result.probabilities.sum() == pytest.approx(1.0)


def _behind_and_front(arm):
    """Joint plans (M = 6) and two reaches: behind and overhead, and in front."""
    from dataclasses import replace
    joint_ocp = CubicOCP(arm, 'reach', M=6, quadrature='gauss', tf_bounds=(0.1, 4.0),
                         use_compiler=False)
    base = load_library()
    first = base.primitives[0]
    return joint_ocp, replace(base, primitives=(
        replace(first, name='behind_high', target=(-0.25, -0.15, 0.45)),
        replace(first, name='front', target=(0.45, -0.15, -0.05))))


def test_auto_plans_each_mode_on_its_cheaper_family(arm, hand_ocp):
    """
    plan_path='auto': a reach behind and overhead on the joints' arc, one in front straight.

    From rest the straight line to the first target passes the shoulder at the elbow's
    flexion bound (its optimal hand plan runs to tf's upper bound, at 4 times the cost).
    """
    joint_ocp, library = _behind_and_front(arm)
    config = RecognizerConfig(n_particles=24, plan_path='auto', solver_tiers=('exact',),
                              rest_mode=False)
    rec = Recognizer(library, config, rng=np.random.default_rng(0), arm=arm,
                     ocps={'reach': joint_ocp, HAND_KEY % 'reach': hand_ocp})
    assert rec.mode_families == (('joint',), ('hand',))
    assert rec.transition.mode_ocps[0] is joint_ocp and rec.transition.mode_ocps[1] is hand_ocp
    hand = arm.fk(np.asarray(REST_Q_3D, dtype=float))
    for k in range(6):
        result = rec.step(k / 30.0, hand + (k / 6.0) * (library.targets[1] - hand))
        assert np.all(np.isfinite(result.probabilities))
    with pytest.raises(ValueError, match='3D arm'):
        Recognizer(library, RecognizerConfig(plan_path='auto'), arm=arm_model('2d', 1.75, 70.0))
    with pytest.raises(ValueError, match='another family'):
        Recognizer(library, config, arm=arm, ocps={'reach': hand_ocp})


def test_both_plans_a_mode_on_each_family_and_sums_them(arm, hand_ocp):
    """
    plan_path='both': a mode on each family where its hand plan is an interior optimum.

    The front target plans on both families, the one behind and overhead (whose hand plan
    from rest runs to tf's bound) on the joints' alone; the posterior sums the families.
    """
    joint_ocp, library = _behind_and_front(arm)
    config = RecognizerConfig(n_particles=24, plan_path='both', solver_tiers=('exact',),
                              rest_mode=False)
    rec = Recognizer(library, config, rng=np.random.default_rng(0), arm=arm,
                     ocps={'reach': joint_ocp, HAND_KEY % 'reach': hand_ocp})
    assert rec.mode_families == (('joint',), ('joint', 'hand'))
    assert rec.filter_modes.tolist() == [0, 1, 1]
    assert rec.transition.library.mode_names == ('behind_high', 'front', 'front:hand')
    assert [o.path_family for o in rec.transition.mode_ocps] == ['joint', 'joint', 'hand']
    # the initial particles give each library mode the same share
    _, modes, _ = rec.model.sample_initial(24, np.random.default_rng(1), library.targets[1])
    assert np.bincount(rec.filter_modes[modes]).tolist() == [12, 12]
    hand = arm.fk(np.asarray(REST_Q_3D, dtype=float))
    for k in range(6):
        result = rec.step(k / 30.0, hand + (k / 6.0) * (library.targets[1] - hand))
        inner = rec.filter.mode_probabilities()
        assert result.probabilities.shape == (2,)
        np.testing.assert_allclose(result.probabilities, [inner[0], inner[1] + inner[2]])
        assert result.map_index == int(np.argmax(result.probabilities))
        assert result.predicted_hand_path.shape[1] == 3
    # a second body's recognizer takes the first's families instead of solving them again
    again = Recognizer(library, config, arm=arm, ocps=rec.ocps, mode_families=rec.mode_families)
    assert again.filter_modes.tolist() == [0, 1, 1]
    with pytest.raises(ValueError, match='mode_families'):
        Recognizer(library, config, arm=arm, ocps=rec.ocps, mode_families=(('joint',),))
    with pytest.raises(ValueError, match='3D arm'):
        Recognizer(library, RecognizerConfig(plan_path='both'), arm=arm_model('2d', 1.75, 70.0))


def test_family_switching_keeps_the_modes_chain():
    """Pairs (mode, family): rows sum to one, the modes' marginal chain is eq. (4.2)'s."""
    from ocr_nodes.core.recognition.primitives import switching_matrix
    matrix = switching_matrix(3, 10.0, 2.5)
    public = np.array([0, 1, 2, 1, 2])
    pairs = family_switching(matrix, public)
    np.testing.assert_allclose(pairs.sum(axis=1), 1.0)
    lumped = np.stack([np.bincount(public, weights=row, minlength=3) for row in pairs])
    np.testing.assert_allclose(lumped, matrix[public])
    assert pairs[1, 3] == 0.0 and pairs[3, 1] == 0.0
    assert pairs[1, 1] == matrix[1, 1]
    assert pairs[0, 1] == pytest.approx(matrix[0, 1] / 2)
    np.testing.assert_array_equal(family_switching(matrix, np.arange(3)), matrix)


def test_plan_path_is_checked(arm):
    with pytest.raises(ValueError, match='plan_path'):
        RecognizerConfig(plan_path='elbow')
    with pytest.raises(ValueError, match='path must be one of'):
        CubicOCP(arm, 'reach', M=6, use_compiler=False, path='curved')
    with pytest.raises(ValueError, match='3D arm'):
        build_ocps(arm_model('2d', 1.75, 70.0), load_library(), path='hand')


def test_compiled_evaluation_matches_the_virtual_machine(arm):
    """The generated C of the states (calls of WIDTH plans, padded) against the VM's."""
    vm, fast = HandPath(arm), HandPath(arm)
    if not fast.build_compiled():
        pytest.skip('no C compiler')
    rng = np.random.default_rng(8)
    pairs = list(_random_states(rng, HandPath.WIDTH + 7))
    x0 = np.array([p[0] for p in pairs])
    z = np.array([p[1] for p in pairs])
    s = rng.uniform(0.0, 1.0, len(pairs))
    for a, b in zip(vm.evaluate(x0, z, s), fast.evaluate(x0, z, s)):
        np.testing.assert_allclose(b, a, rtol=1e-9, atol=1e-9)   # FMA rounding
    assert fast.evaluate(x0[:0], z[:0], s[:0])[0].shape == (0, 4)


@pytest.fixture(scope='module')
def hand_recognizer():
    """Build a recognizer on compiled hand plans (~2.5 min to compile on a fresh cache)."""
    library = load_library()
    config = RecognizerConfig(n_particles=150, plan_path='hand', height_m=1.75)
    rec = Recognizer(library, config, rng=np.random.default_rng(1))
    if not rec.ocps['reach'].compiled:
        pytest.skip('no C compiler')
    return rec


def test_generated_solvers_reproduce_their_numpy_references(hand_recognizer):
    """
    Check the generated solvers against the numpy iterations on hand plans.

    The chord driver (its generated step, the family's state) and the Newton driver (the
    problem's compiled state function), on the solves of a seeded recognizer.
    """
    from ocr_nodes.core.recognition.tiers.newton import BatchedNewton
    rec = hand_recognizer
    chord = rec.transition.tier('chord').solvers['reach']
    assert chord.fused is not None and not chord.fused.hand_step
    ocp = rec.ocps['reach']
    newton = BatchedNewton(ocp)
    assert newton.fused is not None and ocp.state_library is not None
    calls = []

    def record(*args, **kwargs):
        calls.append((args, kwargs))
        return type(chord).solve(chord, *args, **kwargs)
    chord.solve = record
    try:
        hand = rec.arm.fk(np.asarray(REST_Q_3D, dtype=float))
        target = rec.library.targets[1]
        for k in range(10):
            a = min(1.0, k / 9.0)
            calls.clear()
            rec.step(k / 30.0, hand + (10 * a ** 3 - 15 * a ** 4 + 6 * a ** 5) * (target - hand))
    finally:
        del chord.solve
    assert calls
    accepted = 0
    for args, kwargs in calls:
        z_f, ok_f, _, _, ev_f = chord.solve(*args, **kwargs)
        z_n, ok_n, _, _, ev_n = chord.solve_numpy(*args, **kwargs)
        np.testing.assert_array_equal(ok_f, ok_n)
        assert ev_f == ev_n
        np.testing.assert_allclose(z_f, z_n, rtol=0.0, atol=1e-8)
        accepted += int(np.count_nonzero(ok_f))
    assert accepted > 0
    z, params, x0 = args[0], args[1], args[3]
    z = z + 0.05 * np.random.default_rng(9).standard_normal(z.shape)
    z_f, ok_f, ev_f = newton.solve(z, params, 6, 1e-3, x0=x0, dt=1.0 / 30.0)
    z_n, ok_n, ev_n = newton.solve_numpy(z, params, 6, 1e-3, x0=x0, dt=1.0 / 30.0)
    np.testing.assert_array_equal(ok_f, ok_n)
    assert ev_f == ev_n
    np.testing.assert_allclose(z_f, z_n, rtol=0.0, atol=1e-8)
