"""
Solve one forward optimal control problem (reach, eq. (2.7); punch, eq. (2.8)) and report it.

Reaching uses the 3D arm of appendix A (q = thz, thy, thx, the), punching the planar arm of
appendix B (q = th1, th2); both with the cubic joint-angle parameterisation of sec. 2.1.1,
its energy by the quadrature of ``ocr fit`` ('cubic' and 'ml': the model the estimator
inverts; ``--quadrature trapezoid --points 101`` is the thesis's grid), or with
``--method trapezoidal`` the full transcription (2.3)-(2.4) on M = 101 points with IPOPT,
with tf <= --tf-max. The default problem is the one of ``ocr sweep`` (so
that the cluster of the shipped cluster map applies): reach from the arm hanging at rest at
the side to (0.35, -0.1, -0.25) m from the shoulder (0.63 m from the start hand position for
H = 1.75 m); punch from a guard posture (th1 = 100 deg, th2 = 140 deg) to (0.6, 0.0) m.

With --json one JSON object is printed (trajectories per grid point, figures, cost terms,
solver status, cluster, model parameters in the notation of Table A.1); with --bag the
motion is written as a Skeleton3D stream (r_shoulder, r_elbow, r_wrist, r_hand,
l_shoulder, neck, torso of :func:`ocr_nodes.core.sim.tracker.body_points`, noise-free, in
the unrotated body frame raised to shoulder height) sampled at --rate. The exit status is
1 when the solver did not converge (the result is then reported with success = false and
no bag is written).

Example: ocr simulate reach --log-wp 3 --log-wv 2 --json
"""
import json
import math
import sys

import numpy as np
from ocr_nodes.core.ioc.defaults import CUBIC_POINTS, CUBIC_QUADRATURE
from ocr_nodes.core.ocp import THESIS_GRID_POINTS
from ocr_nodes.core.ocp.costs import QUADRATURES

#: default subjects: the thesis's reach trends (sec. 2.2.3) are for H 1.6-1.8 m, m 65-85 kg;
#: its punch results are for H = 1.65 m, m = 60 kg (sec. 2.3)
DEFAULT_SUBJECT = {'reach': (1.75, 70.0), 'punch': (1.65, 60.0)}
DEFAULT_LOG_WEIGHTS = {'reach': (3.0, 2.0), 'punch': (3.0, 0.5)}


def add_arguments(parser):
    """Declare the options of ``ocr simulate``."""
    parser.add_argument('action', choices=('reach', 'punch'),
                        help='reach: eq. (2.7), 3D arm; punch: eq. (2.8), planar arm')
    parser.add_argument('--log-wp', type=float, default=None,
                        help='log10 w_p, weight on the terminal position error '
                             '(default reach 3, punch 3)')
    parser.add_argument('--log-wv', type=float, default=None,
                        help='log10 w_v, weight on the terminal velocity term '
                             '(default reach 2, punch 0.5)')
    parser.add_argument('--height', type=float, default=None,
                        help='body height H in m (default reach 1.75, punch 1.65)')
    parser.add_argument('--mass', type=float, default=None,
                        help='body mass in kg (default reach 70, punch 60)')
    parser.add_argument('--start', type=float, nargs='+', default=None, metavar='V',
                        help='start joint angles in rad (nq values, at rest) or the full '
                             'state (2 nq values: angles, then velocities in rad/s); '
                             'default: the sweep default of the action')
    parser.add_argument('--target', type=float, nargs='+', default=None, metavar='C',
                        help='target hand position relative to the shoulder, m: x y z '
                             '(reach) or x z (punch)')
    parser.add_argument('--method', choices=('cubic', 'trapezoidal'), default='cubic',
                        help='cubic parameterisation (default) or full trapezoidal '
                             'transcription with IPOPT')
    parser.add_argument('--tf-max', type=float, default=None,
                        help='upper bound on the final time, s (default 4)')
    parser.add_argument('--points', type=int, default=None,
                        help=f"grid points M (default: cubic {CUBIC_POINTS}, the fit's; "
                             f"trapezoidal {THESIS_GRID_POINTS}, the thesis's)")
    parser.add_argument('--quadrature', choices=QUADRATURES, default=CUBIC_QUADRATURE,
                        help="the cubic method's energy quadrature on its M points: "
                             "Gauss-Legendre (default, ocr fit's) or the thesis's trapezoid")
    parser.add_argument('--max-iter', type=int, default=100,
                        help='Newton iterations per start (default 100)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--bag', default=None, help='write the motion to this new bag')
    parser.add_argument('--rate', type=float, default=30.0,
                        help='frame rate of the bag, Hz (default 30)')
    parser.add_argument('--hold', type=float, default=0.5,
                        help='seconds of rest before and after the motion in the bag')
    parser.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3',
                        help='bag storage format (default sqlite3)')
    parser.add_argument('--topic', default='/skeleton', help='Skeleton3D topic of the bag')
    parser.add_argument('--label', default=None,
                        help='ground-truth mode written for every frame of the bag (ModeLabel; '
                             'default: the action), e.g. a library mode for ocr fit-library')


def _problem(args):
    """Resolve the subject, start state, target and weights of the arguments."""
    from ocr_nodes.core.ocp.sweep import default_problem

    action = args.action
    height, mass = DEFAULT_SUBJECT[action]
    height = args.height if args.height is not None else height
    mass = args.mass if args.mass is not None else mass
    nq = 4 if action == 'reach' else 2
    start, target = default_problem(action)
    start = np.asarray(start, dtype=float)
    target = np.asarray(target, dtype=float)
    if args.start is not None:
        values = np.asarray(args.start, dtype=float)
        if values.size == nq:
            start = np.concatenate([values, np.zeros(nq)])
        elif values.size == 2 * nq:
            start = values
        else:
            raise ValueError(f'--start needs {nq} angles or {2 * nq} state values, '
                             f'got {values.size}')
    if args.target is not None:
        target = np.asarray(args.target, dtype=float)
        if target.size != (3 if action == 'reach' else 2):
            raise ValueError(f'--target needs {3 if action == "reach" else 2} values')
    log_wp, log_wv = DEFAULT_LOG_WEIGHTS[action]
    log_wp = args.log_wp if args.log_wp is not None else log_wp
    log_wv = args.log_wv if args.log_wv is not None else log_wv
    if not (np.all(np.isfinite(start)) and np.all(np.isfinite(target))
            and math.isfinite(log_wp) and math.isfinite(log_wv)):
        raise ValueError('start, target and weights must be finite')
    return height, mass, start, target, log_wp, log_wv


def sample_motion(ocp, sol, rate_hz, hold_s):
    """
    Joint angles of a solution at a fixed rate, with rest before and after.

    Parameters
    ----------
    ocp : CubicOCP or TrapezoidalOCP
        The solver (cubic: exact states via ``state_at``; otherwise linear interpolation
        of the grid).
    sol : ForwardSolution
        Solved motion.
    rate_hz : float
        Frame rate.
    hold_s : float
        Rest before the start and after the end, s.

    Returns
    -------
    tuple
        times (T,) from 0 and joint angles (T, nq).

    """
    dt = 1.0 / float(rate_hz)
    motion_t = np.arange(0.0, sol.tf + 0.5 * dt, dt)
    if hasattr(ocp, 'state_at'):
        q_motion = np.stack([ocp.state_at(sol.x0, sol.z, t)[:ocp.nq] for t in motion_t])
    else:
        q_motion = np.stack([np.interp(motion_t, sol.t, sol.q[:, j])
                             for j in range(sol.q.shape[1])], axis=1)
    n_hold = int(round(hold_s / dt))
    q = np.concatenate([np.repeat(sol.q[:1], n_hold, axis=0), q_motion,
                        np.repeat(sol.q[-1:], n_hold, axis=0)])
    return np.arange(q.shape[0]) * dt, q


def run(args):
    """Solve, print and optionally record the motion; returns the exit code."""
    from ocr_nodes.core.model.arms import arm_for
    from ocr_nodes.core.ocp.clusters import ClusterMapError, lookup_cluster
    from ocr_nodes.core.ocp.costs import weights_from_log10
    from ocr_nodes.core.ocp.cubic import CubicOCP, DEFAULT_TF_BOUNDS
    from ocr_nodes.core.ocp.trapezoidal import TrapezoidalOCP

    try:
        height, mass, start, target, log_wp, log_wv = _problem(args)
        arm = arm_for(args.action, height, mass)
    except ValueError as exc:
        print(f'ocr simulate: {exc}', file=sys.stderr)
        return 2
    tf_max = args.tf_max if args.tf_max is not None else DEFAULT_TF_BOUNDS[1]
    w_p, w_v = weights_from_log10(log_wp, log_wv)
    default_points = CUBIC_POINTS if args.method == 'cubic' else THESIS_GRID_POINTS
    points = default_points if args.points is None else args.points
    try:      # the solvers check M, tf's bounds and the quadrature
        if args.method == 'cubic':
            ocp = CubicOCP(arm, action=args.action, M=points,
                           tf_bounds=(DEFAULT_TF_BOUNDS[0], tf_max), max_iter=args.max_iter,
                           quadrature=args.quadrature)
        else:
            cubic = CubicOCP(arm, action=args.action, M=points,
                             tf_bounds=(DEFAULT_TF_BOUNDS[0], tf_max))
            ocp = TrapezoidalOCP(arm, action=args.action, M=points, tf_max=tf_max,
                                 ipopt_options={'ipopt.max_iter': args.max_iter * 30})
    except ValueError as exc:
        print(f'ocr simulate: {exc}', file=sys.stderr)
        return 2
    if args.method == 'cubic':
        sol = ocp.solve(start, target, w_p, w_v)
    else:
        sol = ocp.solve(start, target, w_p, w_v, warm=cubic.solve(start, target, w_p, w_v))
    try:
        cluster = lookup_cluster(args.action, log_wp, log_wv)
    except ClusterMapError as exc:
        print(f'ocr simulate: warning: {exc}', file=sys.stderr)
        cluster = None
    out = {
        'action': args.action, 'method': sol.method, 'arm': '3d' if arm.nq == 4 else '2d',
        'height': height, 'mass': mass, 'log_wp': log_wp, 'log_wv': log_wv,
        'w_p': w_p, 'w_v': w_v, 'start': start.tolist(), 'target': target.tolist(),
        'success': bool(sol.success), 'message': sol.message,
        'tf': sol.tf, 'cost': sol.cost, 'cost_terms': sol.cost_terms,
        'scaled_position_error': sol.scaled_position_error,
        'final_hand_speed': sol.final_hand_speed,
        'final_hand_velocity_x': sol.final_hand_velocity_x,
        'peak_hand_speed': sol.peak_hand_speed,
        'solve_ms': sol.solve_ms, 'iterations': sol.iterations, 'kkt_error': sol.kkt_error,
        'cluster': cluster,
        'model': arm.params.to_dict(),
        't': sol.t.tolist(), 'q': sol.q.tolist(), 'qd': sol.qd.tolist(),
        'u': sol.u.tolist(), 'hand': sol.hand.tolist(),
        'hand_velocity': sol.hand_velocity.tolist(),
    }
    if sol.success and args.bag:
        from ocr_nodes.core.files.bags import write_skeleton_bag
        from ocr_nodes.core.sim.tracker import (body_points, SHOULDER_HEIGHT_FRACTION,
                                                world_transform)
        times, q = sample_motion(ocp, sol, args.rate, args.hold)
        # world frame: the body frame, unrotated, with the shoulder at its height above
        # the floor
        rot, offset = world_transform(0.0, (0.0, 0.0, SHOULDER_HEIGHT_FRACTION * height))
        joints = {name: p @ rot.T + offset for name, p in body_points(arm, q).items()}
        try:
            write_skeleton_bag(args.bag, times, joints, frame_id='world', topic=args.topic,
                               storage=args.storage,
                               labels=[args.label or args.action] * len(times))
        except Exception as exc:  # bag I/O errors are reported, not raised
            print(f'ocr simulate: could not write {args.bag}: {exc}', file=sys.stderr)
            return 1
        out['bag'] = {'path': args.bag, 'frames': int(len(times)), 'rate_hz': args.rate}
    if args.json:
        print(json.dumps(out))
    else:
        status = 'converged' if sol.success else f'FAILED ({sol.message})'
        print(f'{args.action} (H = {height} m, m = {mass} kg), log10 w_p = {log_wp:g}, '
              f'log10 w_v = {log_wv:g}: {status} in {sol.solve_ms:.1f} ms')
        print(f'  tf = {sol.tf:.3f} s, cost = {sol.cost:.6g} '
              + ', '.join(f'{k} {v:.4g}' for k, v in sol.cost_terms.items()))
        print(f'  scaled position error {sol.scaled_position_error:.4f}, final hand speed '
              f'{sol.final_hand_speed:.4f} m/s (x: {sol.final_hand_velocity_x:.4f}), '
              f'peak {sol.peak_hand_speed:.3f} m/s, cluster {cluster}')
        if 'bag' in out:
            print(f'  wrote {args.bag} ({out["bag"]["frames"]} frames at {args.rate:g} Hz)')
    if not sol.success:
        print(f'ocr simulate: solver did not converge: {sol.message}', file=sys.stderr)
        return 1
    return 0
