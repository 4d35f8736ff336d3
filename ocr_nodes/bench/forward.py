"""
Benchmark of the forward solver against a plain CasADi Opti + IPOPT transcription.

The same reach (3D arm) and punch (planar arm) problems are solved, in one run, by

(a) the project's :class:`ocr_nodes.core.ocp.cubic.CubicOCP` (cubic joint angles, sec. 2.1.1):
    one start from the standard guess (the "single solve"), the default multi-start solve,
    and a warm-started receding-horizon batch (``solve_batch``, eq. (4.3)) from perturbed
    states along a plan;
(b) the full trapezoidal transcription of eqs. (2.3)-(2.4) written with ``casadi.Opti`` as
    a user would write it: states, torques and tf as variables (free tf in [0.05, 4] s,
    M = 101), the arm's ``f_xdot`` in the defects, start state, target and weights as
    parameters, the resting start state as the initial guess, IPOPT with default options
    except a wall-clock limit of ``OPTI_MAX_CPU_S`` per solve. The Opti problem is built
    once per arm; only the solves are timed.

Medians of the per-solve wall-clock times and their ratio are printed. The two methods
solve different problems (the cubic family is much smaller than the transcription), so the
costs they reach are listed too: the free transcription typically finds slow,
gravity-driven motions with tf at its bound, which is why the cubic method is the default.
"""
import statistics
import sys
import time

import casadi as ca
import numpy as np

from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm2d import Arm2D
from ocr_nodes.core.model.arm3d import Arm3D
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.ocp.costs import cost_class, trapezoid_weights
from ocr_nodes.core.ocp.costs import weights_from_log10
from ocr_nodes.core.ocp.cubic import CubicOCP, DEFAULT_TF_BOUNDS
from ocr_nodes.core.ocp.starts import initial_guesses

REACH_START = (0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0)
PUNCH_START = (np.pi / 2, 0.0, 0.0, 0.0)
REACH_PROBLEMS = [((0.35, -0.1, -0.25), 3.0, 2.0), ((0.45, -0.05, -0.25), 4.0, 3.0),
                  ((0.35, -0.1, -0.25), 2.0, 1.0), ((0.3, -0.3, -0.1), 4.0, 2.0)]
PUNCH_PROBLEMS = [((0.6, 0.0), 4.0, -1.0), ((0.6, 0.0), 3.0, 0.5)]
#: IPOPT's wall-clock limit per baseline solve, s (keeps the benchmark under 2 minutes; a
#: solve that hits it counts as failed and its time as measured)
OPTI_MAX_CPU_S = 8.0


def opti_baseline(arm, action, n_points=THESIS_GRID_POINTS):
    """
    Build the trapezoidal transcription with ``casadi.Opti`` (as a user would write it).

    Parameters
    ----------
    arm : Arm3D or Arm2D
        Arm model (``f_xdot``, ``f_fk``, ``f_hand_vel``).
    action : str
        'reach' or 'punch'.
    n_points : int
        Grid points M.

    Returns
    -------
    callable
        ``solve(x0, target, w_p, w_v) -> dict`` with keys success, cost, tf, ms.

    """
    nq = arm.nq
    opti = ca.Opti()
    X = opti.variable(2 * nq, n_points)
    U = opti.variable(nq, n_points)
    tf = opti.variable()
    x0 = opti.parameter(2 * nq)
    target = opti.parameter(arm.f_fk.size1_out(0))
    w = opti.parameter(2)
    delta = tf / (n_points - 1)
    for k in range(1, n_points):
        opti.subject_to(X[:, k] - X[:, k - 1] - delta / 2 * (
            arm.f_xdot(X[:, k], U[:, k]) + arm.f_xdot(X[:, k - 1], U[:, k - 1])) == 0)
    opti.subject_to(X[:, 0] == x0)
    opti.subject_to(opti.bounded(DEFAULT_TF_BOUNDS[0], tf, DEFAULT_TF_BOUNDS[1]))
    phi = cost_class(action).features(arm, X[:, -1], target)
    c = trapezoid_weights(n_points)
    energy = delta / 2 * sum(c[k] * ca.sumsqr(U[:, k]) for k in range(n_points))
    opti.minimize(w[0] * phi[0] + w[1] * phi[1] + energy)
    opti.solver('ipopt', {'print_time': False},
                {'print_level': 0, 'sb': 'yes', 'max_cpu_time': OPTI_MAX_CPU_S})

    def solve(start, c_target, w_p, w_v):
        opti.set_value(x0, start)
        opti.set_value(target, c_target)
        opti.set_value(w, [w_p, w_v])
        opti.set_initial(X, np.tile(np.asarray(start, dtype=float)[:, None], (1, n_points)))
        opti.set_initial(U, 0.0)
        opti.set_initial(tf, 0.8)
        t0 = time.perf_counter()
        try:
            sol = opti.solve()
            ok, cost, t_f = True, float(sol.value(opti.f)), float(sol.value(tf))
        except RuntimeError:
            ok = False
            cost, t_f = float(opti.debug.value(opti.f)), float(opti.debug.value(tf))
        return {'success': ok, 'cost': cost, 'tf': t_f, 'ms': 1e3 * (time.perf_counter() - t0)}

    return solve


def _median(values):
    return float(statistics.median(values)) if values else float('nan')


def _problems(quick):
    reach = REACH_PROBLEMS[:2] if quick else REACH_PROBLEMS
    punch = PUNCH_PROBLEMS[:1] if quick else PUNCH_PROBLEMS
    return [('reach', REACH_START, c, a, b) for c, a, b in reach] + [
        ('punch', PUNCH_START, c, a, b) for c, a, b in punch]


def run_benchmark(args):
    """
    Run the benchmark, print the table and return the figures.

    Parameters
    ----------
    args : argparse.Namespace
        ``quick`` (fewer problems and repetitions), ``json`` (table to stderr) and ``seed``.

    Returns
    -------
    dict
        Median per-solve times (ms) of each method, their ratio, success counts and costs.

    """
    quick = bool(getattr(args, 'quick', False))
    out = sys.stderr if getattr(args, 'json', False) else sys.stdout
    rng = np.random.default_rng(int(getattr(args, 'seed', 0) or 0))
    repeats = 2 if quick else 5
    arms = {'reach': Arm3D(arm_params(1.75, 70.0)), 'punch': Arm2D(arm_params(1.65, 60.0))}
    t0 = time.perf_counter()
    ocps = {a: CubicOCP(arm, action=a) for a, arm in arms.items()}
    build_cubic_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    baselines = {a: opti_baseline(arm, a) for a, arm in arms.items()}
    build_opti_s = time.perf_counter() - t0
    rows = []
    single_ms, multi_ms, opti_ms = [], [], []
    per_action = {a: {'single': [], 'opti': []} for a in arms}
    for action, start, target, log_wp, log_wv in _problems(quick):
        ocp = ocps[action]
        x0 = np.asarray(start, dtype=float)
        c = np.asarray(target, dtype=float)
        w_p, w_v = weights_from_log10(log_wp, log_wv)
        first = initial_guesses(ocp, x0, c)[:1]
        singles = [ocp.solve(x0, c, w_p, w_v, starts=first) for _ in range(repeats)]
        multi = ocp.solve(x0, c, w_p, w_v)
        base = baselines[action](x0, c, w_p, w_v)
        single_ms += [s.solve_ms for s in singles]
        per_action[action]['single'] += [s.solve_ms for s in singles]
        multi_ms.append(multi.solve_ms)
        opti_ms.append(base['ms'])
        per_action[action]['opti'].append(base['ms'])
        rows.append({'action': action, 'log_wp': log_wp, 'log_wv': log_wv,
                     'target': list(target),
                     'single_ms': _median([s.solve_ms for s in singles]),
                     'single_success': bool(singles[0].success),
                     'single_cost': singles[0].cost, 'multi_ms': multi.solve_ms,
                     'multi_success': bool(multi.success), 'multi_cost': multi.cost,
                     'multi_tf': multi.tf, 'starts': multi.starts,
                     'opti_ms': base['ms'], 'opti_success': base['success'],
                     'opti_cost': base['cost'], 'opti_tf': base['tf']})
    # receding-horizon batch: perturbed states along a reach plan, warm starts shifted
    ocp = ocps['reach']
    x0 = np.asarray(REACH_START, dtype=float)
    c = np.asarray(REACH_PROBLEMS[0][0])
    plan = ocp.solve(x0, c, 1e3, 1e2)
    n_particles = 20 if quick else 50
    dt = 1.0 / 30.0
    x1 = ocp.state_at(x0, plan.z, 3 * dt)
    noise = np.concatenate([0.01 * np.ones(4), 0.2 * np.ones(4)])
    X = x1 + noise * rng.standard_normal((n_particles, 8))
    warm = np.tile(ocp.shift(plan.z, 3 * dt), (n_particles, 1))
    t0 = time.perf_counter()
    _, ok = ocp.solve_batch(X, c, 1e3, 1e2, warm=warm)
    batch_ms = 1e3 * (time.perf_counter() - t0) / n_particles
    figures = {
        'single_solve_ms_median': _median(single_ms),
        'multi_start_solve_ms_median': _median(multi_ms),
        'opti_ipopt_solve_ms_median': _median(opti_ms),
        'ratio_opti_over_single': _median(opti_ms) / _median(single_ms),
        'ratio_opti_over_multi_start': _median(opti_ms) / _median(multi_ms),
        'single_solve_ms_median_reach': _median(per_action['reach']['single']),
        'single_solve_ms_median_punch': _median(per_action['punch']['single']),
        'goal_single_solve_ms': 10.0,
        'single_success': sum(r['single_success'] for r in rows),
        'multi_success': sum(r['multi_success'] for r in rows),
        'opti_success': sum(r['opti_success'] for r in rows),
        'problems': len(rows),
        'batch_ms_per_particle': batch_ms,
        'batch_success': int(np.count_nonzero(ok)), 'batch_particles': n_particles,
        'build_cubic_s': build_cubic_s, 'build_opti_s': build_opti_s,
        'compiled_derivatives': bool(ocps['reach'].compiled),
        'rows': rows,
    }
    print('forward solver benchmark (M = 101, one process; times in ms)', file=out)
    print(f'{"action":6} {"lwp":>4} {"lwv":>5} {"1-start":>8} {"multi":>8} {"Opti":>8} '
          f'{"cost cubic":>11} {"cost Opti":>10} {"tf cubic":>8} {"tf Opti":>8}', file=out)
    for r in rows:
        flag = '' if r['opti_success'] else ' (Opti failed)'
        print(f'{r["action"]:6} {r["log_wp"]:4.1f} {r["log_wv"]:5.1f} {r["single_ms"]:8.1f} '
              f'{r["multi_ms"]:8.1f} {r["opti_ms"]:8.0f} {r["multi_cost"]:11.4g} '
              f'{r["opti_cost"]:10.4g} {r["multi_tf"]:8.3f} {r["opti_tf"]:8.3f}{flag}',
              file=out)
    print(f'median single-start solve {figures["single_solve_ms_median"]:.1f} ms (reach '
          f'{figures["single_solve_ms_median_reach"]:.1f}, punch '
          f'{figures["single_solve_ms_median_punch"]:.1f}; goal <= 10), multi-start '
          f'{figures["multi_start_solve_ms_median"]:.1f} ms, Opti+IPOPT '
          f'{figures["opti_ipopt_solve_ms_median"]:.0f} ms: ratio '
          f'{figures["ratio_opti_over_single"]:.0f}x (single), '
          f'{figures["ratio_opti_over_multi_start"]:.0f}x (multi-start)', file=out)
    print(f'receding-horizon batch: {batch_ms:.2f} ms per particle '
          f'({figures["batch_success"]}/{n_particles} converged); compiled derivatives: '
          f'{figures["compiled_derivatives"]}; build {build_cubic_s:.2f} s (cubic), '
          f'{build_opti_s:.2f} s (Opti)', file=out)
    return figures
