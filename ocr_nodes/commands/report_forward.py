"""
Reproduce chapter 2 (forward optimal control): reach trends and punch tables, with notes.

Reach (sec. 2.2.3, eq. (2.7), 3D arm): from the arm hanging at rest to a target 0.58-0.65 m
from the start hand position, for three subjects (H 1.6-1.8 m, m 65-85 kg), on a log10 w_p x
log10 w_v grid: the scaled terminal position error (Fig. 2.2), the final hand speed
(Fig. 2.3), durations, peak speeds, the number of speed peaks and the curvature of the hand
path, and the effect of the inertial parameters (Fig. 2.9). Punch (sec. 2.3, eq. (2.8),
planar arm, H = 1.65 m, m = 60 kg as in the thesis): Tables 2.1 and 2.2 next to the thesis's
values, with the movement type of every cell. Then the full trapezoidal transcription
(2.3)-(2.4) solved with IPOPT next to the cubic solution, and notes on where the numbers
differ from the thesis and why. --quick uses smaller grids and skips the transcription.

Example: ocr report-forward --quick
"""
import json
import sys
import time

import numpy as np

REACH_SUBJECTS = ((1.75, 70.0), (1.6, 65.0), (1.8, 85.0))
REACH_START = (0.0, 0.0, np.pi / 2, 0.0, 0.0, 0.0, 0.0, 0.0)
REACH_TARGET = (0.35, -0.1, -0.25)
PUNCH_SUBJECT = (1.65, 60.0)
#: the punch starts from the arm hanging at rest: the thesis's Table 2.1 shows no movement
#: (scaled error 1.00) at w_p = 1, w_v = 0.1, which only an equilibrium start gives for free
PUNCH_START = (np.pi / 2, 0.0, 0.0, 0.0)
PUNCH_TARGET = (0.6, 0.0)
PUNCH_LOG_WV = (-1.0, 0.0, 0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 6.0)
_T21 = {0: [1.00, 1.49] + [None] * 9 + [1.52], 1: [1.00, 1.45] + [None] * 9 + [1.52],
        2: [0.20, 0.21, 0.27, 1.50] + [None] * 7 + [1.52],
        3: [0.03, 0.03, 0.08, 0.11, 1.36] + [None] * 6 + [1.52],
        4: [0.00, 0.00, 0.01, 0.02, 0.04, 1.05] + [None] * 5 + [1.52],
        5: [0.00, 0.00, 0.00, 0.00, 0.00, 0.01, 0.04, 1.05] + [None] * 3 + [1.52],
        6: [0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.00, 0.01, 0.04, 0.08, 1.35, 1.51]}
_T22 = {0: [-0.06, 5.30] + [None] * 9 + [5.54], 1: [-0.03, 5.28] + [None] * 9 + [5.54],
        2: [0.03, 0.49, 1.79, 5.42] + [None] * 7 + [5.54],
        3: [0.03, 0.58, 1.77, 1.78, 5.47, 5.54] + [None] * 5 + [5.54],
        4: [0.03, 0.59, 1.62, 1.75, 1.76, 5.25] + [None] * 5 + [5.54],
        5: [0.03, 0.59, 1.59, 1.74, 1.74, 1.74, 1.75, 5.25] + [None] * 3 + [5.54],
        6: [-0.05, 0.89, 1.37, 1.74, 1.74, 1.74, 1.74, 1.74, 1.75, 1.77, 5.50, 5.54]}
#: thesis Table 2.1 (scaled final position error) and Table 2.2 (final x velocity, m/s),
#: rows log10 w_p = 0..6, columns ``PUNCH_LOG_WV``; None = not given in the thesis
THESIS_TABLE_2_1 = _T21
THESIS_TABLE_2_2 = _T22


def notes(reach, punch, trans):
    """
    Return the notes on where the numbers differ from the thesis, with this run's figures.

    Parameters
    ----------
    reach, punch : dict
        Figures of :func:`reach_study` and :func:`punch_study`.
    trans : list or None
        Rows of :func:`transcription_study` (None when it was skipped).

    Returns
    -------
    str
        The notes.

    """
    e1 = reach['scaled_error_wp1_range']
    tf = reach['tf_range_wp_ge_100']
    peak = reach['peak_speed_range_wp_ge_100']
    low = punch['reach_like_velocity_range'] or [float('nan')] * 2
    swing = punch['swing_velocity_range'] or [float('nan')] * 2
    back = punch['swing_backswing_range_m'] or [float('nan')] * 2
    lines = [
        'Notes: where the numbers differ from the thesis, and why (figures of this run)',
        '* Method. Joint angles are cubics of t/tf with the start state fixed (sec. 2.1.1), in',
        '  endpoint form z = (q_f, qd_f, log tf); torques from the inverse dynamics, so (2.2)',
        '  holds exactly and (2.3) is evaluated on M = 101 points. Damped projected Newton with',
        '  the exact Hessian from several starts (the thesis: fmincon SQP from 20-40 random',
        '  starts). Loose state bounds (joint ranges; |qd| <= qd_bound at every grid point) by',
        '  an augmented Lagrangian; tf in [0.05, 4] s.',
        f'* Reach, Fig. 2.2: the scaled error at w_p = 1 is {e1[0]:.2f}-{e1[1]:.2f} (thesis',
        '  0.8-0.9): the w_p = 1 optimum is a small, quick movement (tf about 0.26 s) whose size',
        '  is set by gravity against energy. Below 0.025 at w_p = 1e4 '
        f'({reach["scaled_error_wp1e4_max"]:.4f})',
        '  and almost no w_v dependence, as in the thesis.',
        '* Reach, Fig. 2.3: the final speed falls about tenfold per decade of w_v; at w_v >= 100',
        f'  and w_p >= 1e3 it is <= {reach["final_speed_wp_ge_1e3_wv_ge_100_max"]:.4f} m/s '
        '(thesis: below 0.002).',
        f'  Durations {tf[0]:.2f}-{tf[1]:.2f} s for w_p >= 100 (thesis 0.6-1.2 s); peak speeds',
        f'  {peak[0]:.2f}-{peak[1]:.2f} m/s (thesis 0.2-1.3 m/s; Uno et al. 1.2-1.4 m/s for',
        '  70 cm). Speed profiles single peaked '
        f'({reach["speed_peaks_wp_ge_100"]} peaks), like the thesis, not bell-shaped',
        '  (no muscle dynamics). Hand paths curve by '
        f'{reach["path_curvature_range"][0]:.2f}-{reach["path_curvature_range"][1]:.2f} of the',
        '  chord: the hand rises in an arc from the hanging start.',
        '* Inertial parameters change the reach little: hand paths within '
        f'{100 * reach["inertial_path_spread_m"]:.1f} cm',
        f'  of their mean, tf {reach["inertial_tf_range"][0]:.2f}-'
        f'{reach["inertial_tf_range"][1]:.2f} s (Fig. 2.9).',
        '* Punch, low w_v: our optimum reaches the target (errors as in Table 2.1) but keeps a',
        f'  final forward velocity of {low[0]:.2f}-{low[1]:.2f} m/s (thesis 0.03 m/s): without a',
        '  penalty on the final velocity the energy-optimal cubic whips the forearm through the',
        '  target, the elbow extending at its velocity bound. The thesis does not say what',
        '  stopped its hand (local minima of its solver, or unreported bounds).',
        '* Punch, moderate w_v: the countermovements of the thesis at 0.5-1.75 m/s, small errors,',
        '  are not reproduced: our solutions go from reach-like motions through a narrow band of',
        '  faster direct punches (about 2.4 m/s, error about 0.2) to the swing.',
        '* Punch, high w_v: the swinging countermovement (hand swung back '
        f'{back[0]:.2f}-{back[1]:.2f} m, then',
        f'  forward, target given up) at {swing[0]:.2f}-{swing[1]:.2f} m/s. It takes over at the '
        'same w_p-w_v',
        '  diagonal as in Tables 2.1-2.2 (within half a decade). Its plateau is set by the joint',
        f'  velocity bound ({punch["qd_bound"]:g} rad/s for the punch): the plateau of the thesis',
        '  5.25-5.54 m/s for every w_p, is the signature of an active bound it does not give; 5',
        '  rad/s was',
        '  chosen to match it (straight arm: 1.145 x 5 m/s). Our swing ends nearer the target',
        '  (scaled errors up to 1.0; thesis 1.05-1.52), and at very high w_v from the hanging',
        '  start it can degenerate into a quick flick with tf near its lower bound (F).',
    ]
    if trans:
        cub, free, tight = trans[0], trans[1], trans[2]
        lines += [
            '* Full transcription (2.3)-(2.4) with IPOPT: with tf <= 4 s it reaches cost '
            f'{free["cost"]:.3g} (cubic',
            f'  {cub["cost"]:.3g}) with tf = {free["tf"]:.2f} s and |u| <= '
            f'{free["max_abs_torque"]:.2f} N m: a slow, gravity-driven',
            '  (pendulum-like) motion, unlike human reaching; with tf <= 1 s, started from the',
            f'  cubic, cost {tight["cost"]:.3g}, tf = {tight["tf"]:.2f} s. The discrete problem',
            '  has much cheaper solutions than the cubic family; the cubic is a strong prior',
            '  (sec. 2.1.1), and it is what reproduces the trends of the thesis.',
        ]
    return '\n'.join(lines) + '\n'


def add_arguments(parser):
    """Declare the options of ``ocr report-forward``."""
    parser.add_argument('--quick', action='store_true',
                        help='smaller grids, one reach subject fewer, no transcription')
    parser.add_argument('--json', action='store_true', help='print the figures as JSON')
    parser.add_argument('--no-notes', action='store_true', help='omit the notes')


def _fmt(value, width=6, digits=2):
    if value is None or not np.isfinite(value):
        return ' ' * (width - 1) + '-'
    return f'{value:{width}.{digits}f}'


def _countermovement(sol):
    """Backward excursion of the hand along x before it moves forward, m."""
    return float(max(0.0, sol.hand[0, 0] - np.min(sol.hand[:, 0])))


def _speed_peaks(sol):
    v = np.linalg.norm(sol.hand_velocity, axis=1)
    return int(np.count_nonzero((v[1:-1] > v[:-2]) & (v[1:-1] >= v[2:])))


def _curvature(sol):
    chord = sol.hand[-1] - sol.hand[0]
    norm = float(np.linalg.norm(chord))
    if norm < 1e-9:
        return float('nan')
    rel = sol.hand - sol.hand[0]
    off = rel - np.outer(rel @ chord / norm ** 2, chord)
    return float(np.max(np.linalg.norm(off, axis=1)) / norm)


def reach_study(quick, out):
    """Solve the reach grid for the subjects; print Figs. 2.2/2.3 tables; return figures."""
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.costs import weights_from_log10
    from ocr_nodes.core.ocp.cubic import CubicOCP

    log_wp = (0, 1, 2, 3, 4)
    log_wv = (0, 1, 2, 3)
    subjects = REACH_SUBJECTS[:2] if quick else REACH_SUBJECTS
    x0 = np.array(REACH_START)
    c = np.array(REACH_TARGET)
    results = {}
    failures = 0
    for height, mass in subjects:
        ocp = CubicOCP(Arm3D(arm_params(height, mass)), action='reach')
        for a in log_wp:
            for b in log_wv:
                sol = ocp.solve(x0, c, *weights_from_log10(a, b))
                failures += not sol.success
                results[(height, mass, a, b)] = sol
    main = subjects[0]
    print(f'REACH (eq. (2.7), 3D arm): start hanging at rest, target {REACH_TARGET} m', file=out)
    for height, mass in subjects:
        dist = np.linalg.norm(results[(height, mass, 0, 0)].hand[0] - c)
        print(f'  subject H = {height} m, m = {mass} kg: start-target distance {dist:.3f} m',
              file=out)

    def table(title, key, digits):
        print(f'{title} (subject H = {main[0]} m, m = {main[1]} kg); rows log10 w_p, '
              f'columns log10 w_v', file=out)
        print('  lwp ' + ''.join(f'{b:>9}' for b in log_wv), file=out)
        for a in log_wp:
            row = [key(results[(*main, a, b)]) for b in log_wv]
            print(f'  {a:3d} ' + ''.join(_fmt(v, 9, digits) for v in row), file=out)

    table('Scaled final position error |e(tf)-c|/|e(0)-c| (Fig. 2.2; thesis 0.8-0.9 at '
          'w_p = 1, < 0.025 at w_p = 1e4)', lambda s: s.scaled_position_error, 4)
    table('Final hand speed, m/s (Fig. 2.3; thesis < 0.002 at w_v >= 100 for large w_p)',
          lambda s: s.final_hand_speed, 4)
    table('Duration tf, s (thesis 0.6-1.2 s)', lambda s: s.tf, 3)
    table('Peak hand speed, m/s (thesis 0.2-1.3 m/s)', lambda s: s.peak_hand_speed, 3)
    moving = [s for (h, m, a, b), s in results.items() if a >= 2]
    peaks = sorted({_speed_peaks(s) for s in moving})
    curv = [_curvature(s) for s in moving]
    err_wp1 = [s.scaled_position_error for (h, m, a, b), s in results.items() if a == 0]
    err_wp4 = [s.scaled_position_error for (h, m, a, b), s in results.items() if a == 4]
    fast = [s.final_hand_speed for (h, m, a, b), s in results.items() if a >= 3 and b >= 2]
    ref = [results[(h, m, 4, 3)] for h, m in subjects]
    spread = float(np.max(np.linalg.norm(np.array([s.hand for s in ref])
                                         - np.mean([s.hand for s in ref], axis=0), axis=2)))
    tf_ref = [s.tf for s in ref]
    figures = {
        'subjects': [list(s) for s in subjects], 'cells': len(results), 'failures': failures,
        'scaled_error_wp1_range': [min(err_wp1), max(err_wp1)],
        'scaled_error_wp1e4_max': max(err_wp4),
        'final_speed_wp_ge_1e3_wv_ge_100_max': max(fast),
        'speed_peaks_wp_ge_100': peaks,
        'path_curvature_range': [float(np.nanmin(curv)), float(np.nanmax(curv))],
        'tf_range_wp_ge_100': [min(s.tf for s in moving), max(s.tf for s in moving)],
        'peak_speed_range_wp_ge_100': [min(s.peak_hand_speed for s in moving),
                                       max(s.peak_hand_speed for s in moving)],
        'inertial_path_spread_m': spread, 'inertial_tf_range': [min(tf_ref), max(tf_ref)],
        'solve_ms_median': float(np.median([s.solve_ms for s in results.values()])),
    }
    print(f'All subjects: scaled error at w_p = 1 in [{min(err_wp1):.3f}, {max(err_wp1):.3f}]'
          f', at w_p = 1e4 <= {max(err_wp4):.4f}; final speed at w_p >= 1e3, w_v >= 100 <= '
          f'{max(fast):.4f} m/s; speed peaks per profile (w_p >= 100): {peaks}; path '
          f'curvature (max distance from the chord / chord) {np.nanmin(curv):.3f}-'
          f'{np.nanmax(curv):.3f}; tf {figures["tf_range_wp_ge_100"][0]:.2f}-'
          f'{figures["tf_range_wp_ge_100"][1]:.2f} s; peak speed '
          f'{figures["peak_speed_range_wp_ge_100"][0]:.2f}-'
          f'{figures["peak_speed_range_wp_ge_100"][1]:.2f} m/s', file=out)
    print(f'Inertial parameters (w_p = 1e4, w_v = 1e3, Fig. 2.9): hand paths within '
          f'{spread * 100:.1f} cm of their mean, tf {min(tf_ref):.3f}-{max(tf_ref):.3f} s; '
          f'{failures} failed solves of {len(results)}; median solve '
          f'{figures["solve_ms_median"]:.1f} ms', file=out)
    return figures, results


def _regime(sol):
    """Movement type of a punch solution (letters of the report's movement map)."""
    if not sol.success:
        return '?'
    if sol.scaled_position_error > 0.6:
        if sol.final_hand_velocity_x < 3.0:
            return 'N'
        return 'S' if _countermovement(sol) > 0.02 else 'F'
    if _countermovement(sol) > 0.02:
        return 'C'
    return 'R' if sol.scaled_position_error < 0.1 else 'P'


def punch_study(quick, out):
    """Solve the punch grid; print Tables 2.1/2.2 next to the thesis; return figures."""
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm2d import Arm2D
    from ocr_nodes.core.ocp.costs import weights_from_log10
    from ocr_nodes.core.ocp.cubic import CubicOCP

    log_wp = (0, 2, 4, 6) if quick else tuple(range(7))
    log_wv = (-1.0, 0.0, 1.0, 2.0, 3.0, 4.5, 6.0) if quick else PUNCH_LOG_WV
    ocp = CubicOCP(Arm2D(arm_params(*PUNCH_SUBJECT)), action='punch')
    x0 = np.array(PUNCH_START)
    c = np.array(PUNCH_TARGET)
    results = {(a, b): ocp.solve(x0, c, *weights_from_log10(a, b)) for a in log_wp for b in log_wv}
    failures = sum(not s.success for s in results.values())
    print(f'\nPUNCH (eq. (2.8), planar arm, H = {PUNCH_SUBJECT[0]} m, m = {PUNCH_SUBJECT[1]} '
          f'kg): start hanging at rest, target {PUNCH_TARGET} m; |qd| <= {ocp.qd_bound} rad/s',
          file=out)

    def thesis(table, a, b):
        if b not in PUNCH_LOG_WV:
            return None
        return table[a][PUNCH_LOG_WV.index(b)]

    def table(title, key, ref):
        print(f'{title}: ours / thesis; rows log10 w_p, columns log10 w_v', file=out)
        print('  lwp ' + ''.join(f'{b:>12g}' for b in log_wv), file=out)
        for a in log_wp:
            cells = []
            for b in log_wv:
                ours = key(results[(a, b)]) if results[(a, b)].success else None
                cells.append(f'{_fmt(ours, 5)}/{_fmt(thesis(ref, a, b), 5)} ')
            print(f'  {a:3d} ' + ''.join(cells), file=out)

    table('Table 2.1, scaled final position error', lambda s: s.scaled_position_error,
          THESIS_TABLE_2_1)
    table('Table 2.2, final hand velocity along x, m/s', lambda s: s.final_hand_velocity_x,
          THESIS_TABLE_2_2)
    print('Movement type: N little movement, R reach-like (at the target), P direct punch '
          '(error 0.1-0.6), C countermovement (hand back > 2 cm first, error < 0.6), S swing '
          '(backswing, target given up, > 3 m/s), F flick (> 3 m/s without backswing), '
          '? failed', file=out)
    print('  lwp ' + ''.join(f'{b:>5g}' for b in log_wv), file=out)
    for a in log_wp:
        print(f'  {a:3d} ' + ''.join(f'{_regime(results[(a, b)]):>5}' for b in log_wv),
              file=out)
    regimes = {k: _regime(s) for k, s in results.items()}
    swing = [s for k, s in results.items() if regimes[k] in 'SF']
    backswing = [s for k, s in results.items() if regimes[k] == 'S']
    reach_like = [s for k, s in results.items() if regimes[k] == 'R']
    figures = {
        'cells': len(results), 'failures': failures,
        'qd_bound': ocp.qd_bound,
        'regime_counts': {r: sum(v == r for v in regimes.values()) for r in 'NRPCSF?'},
        'swing_velocity_range': ([min(s.final_hand_velocity_x for s in swing),
                                  max(s.final_hand_velocity_x for s in swing)]
                                 if swing else None),
        'swing_backswing_range_m': ([min(_countermovement(s) for s in backswing),
                                     max(_countermovement(s) for s in backswing)]
                                    if backswing else None),
        'reach_like_velocity_range': ([min(s.final_hand_velocity_x for s in reach_like),
                                       max(s.final_hand_velocity_x for s in reach_like)]
                                      if reach_like else None),
        'solve_ms_median': float(np.median([s.solve_ms for s in results.values()])),
        'table_2_1': {f'{a},{b:g}': results[(a, b)].scaled_position_error for a, b in results},
        'table_2_2': {f'{a},{b:g}': results[(a, b)].final_hand_velocity_x for a, b in results},
    }
    print(f'{failures} failed solves of {len(results)}; median solve '
          f'{figures["solve_ms_median"]:.0f} ms', file=out)
    return figures


def transcription_study(out):
    """Compare the cubic solution with IPOPT on the full transcription (2.3)-(2.4)."""
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.ocp.trapezoidal import TrapezoidalOCP

    arm = Arm3D(arm_params(*REACH_SUBJECTS[0]))
    x0 = np.array(REACH_START)
    c = np.array(REACH_TARGET)
    cubic = CubicOCP(arm, action='reach').solve(x0, c, 1e3, 1e2)
    rows = [('cubic (sec. 2.1.1)', cubic)]
    free = TrapezoidalOCP(arm, action='reach', tf_max=4.0)
    rows.append(('trapezoidal, tf <= 4 s, from rest', free.solve(x0, c, 1e3, 1e2)))
    tight = TrapezoidalOCP(arm, action='reach', tf_max=1.0)
    bounded = tight.solve(x0, c, 1e3, 1e2, warm=cubic)
    rows.append(('trapezoidal, tf <= 1 s, from the cubic', bounded))
    print('\nCUBIC vs FULL TRANSCRIPTION (reach, H = 1.75 m, w_p = 1e3, w_v = 1e2, M = 101)',
          file=out)
    print(f'  {"method":40} {"ok":>3} {"cost":>9} {"tf":>6} {"max|u|":>7} {"err":>6} '
          f'{"peak v":>7} {"ms":>7}', file=out)
    figures = []
    for name, s in rows:
        print(f'  {name:40} {"yes" if s.success else "no":>3} {s.cost:9.4f} {s.tf:6.2f} '
              f'{np.max(np.abs(s.u)):7.2f} {s.scaled_position_error:6.3f} '
              f'{s.peak_hand_speed:7.3f} {s.solve_ms:7.0f}', file=out)
        figures.append({'method': name, 'success': bool(s.success), 'cost': s.cost,
                        'tf': s.tf, 'max_abs_torque': float(np.max(np.abs(s.u))),
                        'scaled_position_error': s.scaled_position_error,
                        'peak_hand_speed': s.peak_hand_speed, 'solve_ms': s.solve_ms})
    return figures


def run(args):
    """Run the studies and print the report; returns the exit code."""
    out = sys.stderr if args.json else sys.stdout
    start = time.perf_counter()
    reach, _ = reach_study(args.quick, out)
    punch = punch_study(args.quick, out)
    trans = None if args.quick else transcription_study(out)
    if not args.no_notes:
        print('\n' + notes(reach, punch, trans), file=out)
    figures = {'reach': reach, 'punch': punch, 'transcription': trans,
               'wall_s': time.perf_counter() - start}
    print(f'report-forward: {figures["wall_s"]:.1f} s', file=out)
    if args.json:
        print(json.dumps(figures, default=float))
    return 0 if reach['failures'] == 0 and punch['failures'] == 0 else 1
