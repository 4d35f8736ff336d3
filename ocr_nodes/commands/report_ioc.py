"""
Validate inverse optimal control on simulated data (thesis Tables 3.1 and 3.6, Figs. 3.3/3.19).

1. Noise-free tables: for the 10 reach weight pairs of Table 3.1 and the 11 punch pairs of
   Table 3.6 the forward solver (CubicOCP, sec. 2.1.1) computes the optimal motion of the
   default problem (``ocr sweep``'s start and target; :mod:`ocr_nodes.core.sim.cubic_motion`),
   which is sampled as a tracker would (:func:`ocr_nodes.core.sim.tracker.skeleton_track`:
   skeleton joints in a rotated, translated world frame, --rate Hz) and fitted through the
   whole data path (body frame, IK, smoothing, torques, estimator) with each --methods
   estimator. Printed: actual and estimated log10 weights (and the thesis's estimates),
   the residual blocks of eqs. (3.3)-(3.6), clusters of truth and estimate on the shipped
   cluster map, and per method the median |error| and the share in the right cluster.
2. Where the thesis's bias comes from (reach): the thesis's KKT least squares on data of
   the cubic parameterisation vs. on data of the trapezoidal transcription itself
   (--trapezoidal, IPOPT, ~5 s per pair); and the sensitivity of each method to the segment
   end (t_f from the data shifted by one 30 Hz frame).
3. Noise study: --trials noisy trials per pair, subject (--subjects H:m), rate (--rates) and
   noise level (--noise, metres per coordinate), default method: spread of the estimates
   (median and 90th percentile |error|, share in the right cluster).

4. Whole recordings (--whole): the same pairs as a whole recording (--rest s of stillness
   before and after the motion), fitted on the movement the segmentation finds, noise-free
   and with --noise: the error of the estimates, the right cluster, the detected onset.
5. Real motion capture (--real DIR, --punches DIR: clips of the layout of
   ``shared/data/mocap``, :mod:`ocr_nodes.core.ioc.recorded`): every clip fitted whole, the
   detected movement against the annotated one, the weights with their flags, and with
   --real-noise the spread under tracker noise and a rerun (same input, same answer).
   With --real or --punches only these sections run.
6. Calibration (--calibration): the pairs as whole recordings at 60 Hz with 1 / 3 / 10 mm of
   tracker noise (--trials seeds), the movement found on the hand speed: per weight, how
   many fits are called successful with the weight identifiable, how many of those are off
   by more than 0.3 decade, and the median |error| / standard error (0.67 if the standard
   errors were right). Only this section runs.

--plot writes a PNG of the estimates over the cluster maps; --json prints every figure.

Example: ocr report-ioc --plot out/ioc_report.png
         ocr report-ioc --real ../shared/data/mocap/smartbody --plot out/real_reaches.png
"""
import json
import math
import sys
import time

import numpy as np
from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD, METHODS
from ocr_nodes.core.sim.cubic_motion import MAP_SUBJECT, optimal_motion, solver_for
from ocr_nodes.core.sim.tracker import skeleton_track

#: Table 3.1 (reach): actual log10 (w_p, w_v) and the thesis's estimates
TABLE_3_1 = [((0.5, 2.0), (0.207, 1.996)), ((0.0, 1.0), (0.000, 0.926)),
             ((3.0, 0.0), (2.714, 0.000)), ((3.0, 2.0), (2.712, 1.352)),
             ((1.0, 1.0), (0.703, 0.428)), ((2.0, 1.5), (1.675, 0.619)),
             ((3.0, 0.5), (2.712, 0.612)), ((3.5, 3.0), (3.182, 1.948)),
             ((2.0, 2.5), (1.675, 2.011)), ((3.0, 1.0), (2.712, 0.352))]
#: Table 3.6 (punch)
TABLE_3_6 = [((1.0, 1.0), (0.936, -0.344)), ((2.0, 0.5), (1.546, 0.300)),
             ((2.0, 2.0), (1.500, 1.816)), ((3.0, -1.0), (2.673, -0.785)),
             ((3.0, 0.0), (2.587, 0.091)), ((3.0, 0.5), (2.702, 0.403)),
             ((4.0, 1.0), (3.437, 0.406)), ((4.0, 3.0), (3.827, 2.633)),
             ((5.0, 0.0), (4.576, 0.077)), ((5.0, 1.0), (4.436, 0.396)),
             ((6.0, 1.5), (5.016, 0.395))]
TABLES = {'reach': TABLE_3_1, 'punch': TABLE_3_6}


def add_arguments(parser):
    """Declare the options of ``ocr report-ioc``."""
    parser.add_argument('--actions', nargs='+', choices=('reach', 'punch'),
                        default=['reach', 'punch'])
    parser.add_argument('--methods', nargs='+', choices=METHODS, default=list(METHODS))
    parser.add_argument('--rate', type=float, default=120.0,
                        help='frame rate of the noise-free data, Hz (default 120)')
    parser.add_argument('--trials', type=int, default=2,
                        help='noisy trials per pair/subject/rate/noise (default 2; 0 = skip)')
    parser.add_argument('--noise', nargs='+', type=float, default=[0.01, 0.02],
                        help='tracker noise per coordinate, m (default 0.01 0.02)')
    parser.add_argument('--rates', nargs='+', type=float, default=[30.0, 60.0, 120.0],
                        help='frame rates of the noisy data, Hz (default 30 60 120)')
    parser.add_argument('--subjects', nargs='+', default=['1.60:60', '1.75:70', '1.90:90'],
                        help='subjects H:m of the noisy data (default 1.60:60 1.75:70 1.90:90)')
    parser.add_argument('--noise-method', choices=METHODS, default=DEFAULT_METHOD,
                        help=f'estimator of the noise study (default {DEFAULT_METHOD})')
    parser.add_argument('--trapezoidal', action='store_true',
                        help='also fit data of the trapezoidal transcription (slow)')
    parser.add_argument('--whole', action='store_true',
                        help='also fit the pairs as whole recordings (segmentation)')
    parser.add_argument('--rest', type=float, default=0.5,
                        help='stillness before and after the motion of --whole, s (0.5)')
    parser.add_argument('--real', default=None, metavar='DIR',
                        help='fit the real reaches of DIR (CSV clips + segments.json)')
    parser.add_argument('--punches', default=None, metavar='DIR',
                        help='fit the real punches of DIR (CSV + segments.json)')
    parser.add_argument('--real-noise', nargs='*', type=float, default=[0.01, 0.02],
                        help='tracker noise added to the real clips, m (default 0.01 0.02)')
    parser.add_argument('--calibration', action='store_true',
                        help='only the calibration of the success and identifiability flags '
                             '(whole 60 Hz recordings, 1 / 3 / 10 mm of noise, --trials '
                             'seeds)')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--plot', default=None, help='write a PNG of the estimates')
    parser.add_argument('--json', action='store_true', help='print all figures as JSON')


def _cluster(action, log_wp, log_wv):
    from ocr_nodes.core.ocp.clusters import lookup_cluster
    return lookup_cluster(action, log_wp, log_wv)


# ----------------------------------------------------------------------------- sections
def table_section(action, methods, rate):
    """Noise-free estimates for the thesis's table of an action."""
    from ocr_nodes.core.ioc.track import fit_track
    height, mass = MAP_SUBJECT[action]
    rows = []
    for (lwp, lwv), thesis in TABLES[action]:
        sol, fit, target, arm = optimal_motion(action, lwp, lwv, height, mass)
        row = {'actual': (lwp, lwv), 'thesis': thesis, 'solver_success': bool(sol.success),
               'cluster_actual': _cluster(action, lwp, lwv), 'methods': {}}
        if sol.success:
            track, hold = skeleton_track(arm, fit, rate)
            for m in methods:
                res = fit_track(track, action, target, height, mass, movement='window', start=hold,
                                end=hold + fit.tf, method=m,
                                ml_options={'global_check': True} if m == 'ml' else None)
                row['methods'][m] = {
                    'log10_wp': res.log10_wp, 'log10_wv': res.log10_wv,
                    'residuals': res.residuals, 'cluster': res.cluster,
                    'wp_identifiable': res.wp_identifiable,
                    'wv_identifiable': res.wv_identifiable, 'fit_ms': res.fit_ms,
                    'active_bounds': len(res.extra.get('active_bounds', []))}
        rows.append(row)
    summary = {}
    for m in methods:
        errs_p = [abs(r['methods'][m]['log10_wp'] - r['actual'][0]) for r in rows
                  if m in r['methods']]
        errs_v = [abs(r['methods'][m]['log10_wv'] - r['actual'][1]) for r in rows
                  if m in r['methods']]
        same = [r['methods'][m]['cluster'] == r['cluster_actual'] for r in rows
                if m in r['methods'] and r['cluster_actual'] is not None]
        summary[m] = {'median_abs_err_log10_wp': float(np.median(errs_p)),
                      'median_abs_err_log10_wv': float(np.median(errs_v)),
                      'max_abs_err_log10_wp': float(np.max(errs_p)),
                      'max_abs_err_log10_wv': float(np.max(errs_v)),
                      'same_cluster': (int(sum(same)), len(same))}
    thesis_p = [abs(r['thesis'][0] - r['actual'][0]) for r in rows]
    thesis_v = [abs(r['thesis'][1] - r['actual'][1]) for r in rows]
    summary['thesis'] = {'median_abs_err_log10_wp': float(np.median(thesis_p)),
                         'median_abs_err_log10_wv': float(np.median(thesis_v)),
                         'max_abs_err_log10_wp': float(np.max(thesis_p)),
                         'max_abs_err_log10_wv': float(np.max(thesis_v))}
    return {'rows': rows, 'summary': summary}


def bias_section(trapezoidal, pairs=((3.0, 2.0), (2.0, 1.5), (3.0, 0.0))):
    """KKT on cubic vs trapezoidal data, and the sensitivity to the segment end."""
    from ocr_nodes.core.ioc.fit import models
    from ocr_nodes.core.ioc.track import fit_track
    from ocr_nodes.core.ocp.costs import weights_from_log10
    from ocr_nodes.core.ocp.sweep import default_problem
    from ocr_nodes.core.ocp.trapezoidal import TrapezoidalOCP
    height, mass = MAP_SUBJECT['reach']
    arm, _, kkt = models('reach', height, mass)
    x0 = np.asarray(default_problem('reach')[0], dtype=float)
    out = []
    for lwp, lwv in pairs:
        sol, fit, target, _ = optimal_motion('reach', lwp, lwv, height, mass)
        row = {'actual': (lwp, lwv)}
        # the cubic sampled on the thesis's grid of the KKT conditions
        grid = solver_for('reach', height, mass)[1].trajectory(sol.x0, sol.z,
                                                               n_points=kkt.n_points)
        x = np.concatenate([grid['q'], grid['qd']], axis=1)
        est = kkt.estimate(x, grid['u'], sol.tf, target)
        row['kkt_on_cubic'] = (est.log10_wp, est.log10_wv, est.residuals)
        if trapezoidal:
            t0 = time.perf_counter()
            trap_ocp = TrapezoidalOCP(arm, 'reach', tf_max=4.0)
            trap = trap_ocp.solve(x0, target, *weights_from_log10(lwp, lwv),
                                  warm=trap_ocp.pack(grid['q'], grid['qd'], grid['u'], sol.tf))
            est = kkt.estimate(np.concatenate([trap.q, trap.qd], axis=1), trap.u, trap.tf,
                               target)
            row['kkt_on_trapezoidal'] = (est.log10_wp, est.log10_wv, est.residuals,
                                         float(trap.tf), bool(trap.success),
                                         time.perf_counter() - t0)
        track, hold = skeleton_track(arm, fit, 30.0)
        shifts = {}
        for m in ('ml', 'cubic', 'kkt'):
            vals = []
            for dt in (-1.0 / 30.0, 0.0, 1.0 / 30.0):
                res = fit_track(track, 'reach', target, height, mass, movement='window',
                                start=hold, end=hold + fit.tf + dt, method=m)
                vals.append((res.log10_wp, res.log10_wv))
            shifts[m] = vals
        row['segment_end_shift'] = shifts
        out.append(row)
    return out


def _table_motions(action):
    """Yield (log10 w_p, log10 w_v, fit, target, arm) of the table's pairs that solve."""
    height, mass = MAP_SUBJECT[action]
    for (lwp, lwv), _ in TABLES[action]:
        sol, fit, target, arm = optimal_motion(action, lwp, lwv, height, mass)
        if sol.success:
            yield lwp, lwv, fit, target, arm


def whole_section(action, rate, noises, rest, seed):
    """Fit the table pairs as whole recordings: the movement found, then fitted (ml)."""
    from ocr_nodes.core.ioc.fit import FitError
    from ocr_nodes.core.ioc.track import fit_track
    rng = np.random.default_rng(seed)
    height, mass = MAP_SUBJECT[action]
    rows = []
    for lwp, lwv, fit, target, arm in _table_motions(action):
        for noise in [0.0] + list(noises):
            track, hold = skeleton_track(arm, fit, rate, noise, rng, rest_s=rest)
            row = {'actual': (lwp, lwv), 'noise': noise,
                   'cluster_actual': _cluster(action, lwp, lwv)}
            try:
                res = fit_track(track, action, target)
                row.update({'log10_wp': res.log10_wp, 'log10_wv': res.log10_wv,
                            'success': res.success, 'cluster': res.cluster,
                            'onset_error_s': res.segment['start_s'] - hold,
                            'tf_error_s': res.tf - fit.tf, 'fit_ms': res.fit_ms})
            except FitError as exc:
                row.update({'success': False, 'error': str(exc)})
            rows.append(row)
    summary = {}
    for noise in [0.0] + list(noises):
        cell = [r for r in rows if r['noise'] == noise and 'log10_wp' in r]
        dwp = np.array([abs(r['log10_wp'] - r['actual'][0]) for r in cell])
        dwv = np.array([abs(r['log10_wv'] - r['actual'][1]) for r in cell])
        same = [r['cluster'] == r['cluster_actual'] for r in cell]
        summary[str(noise)] = {
            'n': len(cell), 'max_abs_dlog10_wp': float(dwp.max()) if dwp.size else None,
            'median_abs_dlog10_wp': float(np.median(dwp)) if dwp.size else None,
            'max_abs_dlog10_wv': float(dwv.max()) if dwv.size else None,
            'same_cluster': float(np.mean(same)) if same else None,
            'success': int(sum(r['success'] for r in cell))}
    return {'rows': rows, 'summary': summary, 'rate': rate, 'rest_s': rest}


def print_whole(action, section, out=sys.stdout):
    """Print the whole-recording section."""
    print(f'\n{action}: the pairs as whole recordings ({section["rest_s"]:g} s of rest, '
          f'{section["rate"]:g} Hz), the detected movement fitted (ml)', file=out)
    for noise, s in section['summary'].items():
        print(f'  noise {float(noise) * 100:g} cm: {s["n"]} fits, {s["success"]} succeeded; '
              f'|d log10 w_p| median {_fmt(s["median_abs_dlog10_wp"], 5, 3)}, max '
              f'{_fmt(s["max_abs_dlog10_wp"], 5, 3)}; |d log10 w_v| max '
              f'{_fmt(s["max_abs_dlog10_wv"], 5, 3)}; right cluster '
              f'{_fmt(None if s["same_cluster"] is None else 100 * s["same_cluster"], 4, 0)} %',
              file=out)


def real_section(folder, punches, noises, seed):
    """Real motion capture, fitted whole; noise spread and a rerun."""
    from ocr_nodes.core.ioc.recorded import fit_punch_folder, fit_reach_folder
    rng = np.random.default_rng(seed)
    fit = fit_punch_folder if punches else fit_reach_folder
    rows = fit(folder)
    again = fit(folder)
    repeat = all(a.get('log10_wp') == b.get('log10_wp') and a.get('log10_wv') ==
                 b.get('log10_wv') for a, b in zip(rows, again))
    spread = {}
    for noise in noises:
        noisy = fit(folder, noise_m=noise, rng=rng)
        d = np.array([abs(n['log10_wp'] - r['log10_wp']) for n, r in zip(noisy, rows)
                      if 'log10_wp' in n and 'log10_wp' in r
                      and np.isfinite(n['log10_wp']) and np.isfinite(r['log10_wp'])])
        spread[str(noise)] = {
            'median_abs_dlog10_wp': float(np.median(d)) if d.size else None,
            'p90_abs_dlog10_wp': float(np.percentile(d, 90)) if d.size else None,
            'success': int(sum(bool(n.get('success')) for n in noisy)), 'rows': noisy}
    ok_wp = [r for r in rows if r.get('success') and 0.5 <= r['log10_wp'] <= 4.5]
    return {'folder': str(folder), 'kind': 'punch' if punches else 'reach', 'rows': rows,
            'identical_on_rerun': bool(repeat), 'noise': spread,
            'succeeded': int(sum(bool(r.get('success')) for r in rows)),
            'wp_in_0.5_4.5_and_ok': len(ok_wp),
            'segment_within_2_frames': int(sum(
                abs(r.get('onset_error_frames', 99)) <= 2 and abs(r.get('end_error_frames', 99))
                <= 2 for r in rows))}


def print_real(section, out=sys.stdout):
    """Print the table of the real clips."""
    kind = section['kind']
    print(f'\nreal {kind}es: {section["folder"]} (each fitted whole; target = the hand at '
          f'the end of the movement)', file=out)
    print(f'{"clip":>26} {"log10 w_p":>9} {"log10 w_v":>9} {"ok":>3} {"rel.res":>7} '
          f'{"onset":>5} {"end":>4}  flags', file=out)
    for r in section['rows']:
        name = r['clip'] + (f' #{r["punch"]}' if 'punch' in r else '')
        if 'log10_wp' not in r:
            print(f'{name:>26}  {r["message"]}', file=out)
            continue
        flags = ', '.join(['w_p ' + b for b in r['at_bound'][:1] if b]
                          + ['w_v ' + b for b in r['at_bound'][1:] if b]
                          + ([] if r['converged'] else ['not converged'])
                          + [w.split(';')[0] for w in r['warnings']])
        print(f'{name:>26} {r["log10_wp"]:9.2f} {r["log10_wv"]:9.2f} '
              f'{"yes" if r["success"] else "no":>3} {r["relative_residual"]:7.2f} '
              f'{r["onset_error_frames"]:+5d} {r["end_error_frames"]:+4d}  {flags}', file=out)
    n = len(section['rows'])
    print(f'  {section["succeeded"]} of {n} fits succeed; {section["wp_in_0.5_4.5_and_ok"]} '
          f'with log10 w_p in 0.5-4.5 and no flag; segment within 2 frames of the '
          f'annotation: {section["segment_within_2_frames"]} of {n}; identical on a rerun: '
          f'{section["identical_on_rerun"]}', file=out)
    for noise, s in section['noise'].items():
        print(f'  with {float(noise) * 100:g} cm tracker noise: |d log10 w_p| median '
              f'{_fmt(s["median_abs_dlog10_wp"], 5, 2)}, p90 {_fmt(s["p90_abs_dlog10_wp"], 5, 2)}'
              f'; {s["success"]} succeed', file=out)


def parse_subjects(items):
    """'H:m' strings -> [(H, m)]."""
    out = []
    for item in items:
        h, m = item.split(':')
        out.append((float(h), float(m)))
    return out


def noise_section(action, trials, noises, rates, subjects, method, seed):
    """Spread of the estimates with tracker noise, per noise level and rate."""
    from ocr_nodes.core.ioc.fit import FitError
    from ocr_nodes.core.ioc.track import fit_track
    rng = np.random.default_rng(seed)
    cells = []
    for (lwp, lwv), _ in TABLES[action]:
        truth_cluster = _cluster(action, lwp, lwv)
        for height, mass in subjects:
            sol, fit, target, arm = optimal_motion(action, lwp, lwv, height, mass)
            if not sol.success:
                continue
            for noise in noises:
                for rate in rates:
                    for _ in range(trials):
                        track, hold = skeleton_track(arm, fit, rate, noise, rng)
                        cell = {'actual': (lwp, lwv), 'subject': (height, mass),
                                'noise': noise, 'rate': rate, 'cluster_actual': truth_cluster}
                        try:
                            res = fit_track(track, action, target, height, mass,
                                            movement='window', start=hold, end=hold + fit.tf,
                                            method=method)
                            cell.update({'log10_wp': res.log10_wp, 'log10_wv': res.log10_wv,
                                         'cluster': res.cluster, 'fit_ms': res.fit_ms,
                                         'success': res.success,
                                         'wp_identifiable': res.wp_identifiable})
                        except FitError as exc:
                            cell.update({'success': False, 'error': str(exc)})
                        except Exception as exc:  # a bug: record it, keep the study going
                            cell.update({'success': False, 'error': repr(exc)})
                        cells.append(cell)
    groups = {}
    for noise in noises:
        for rate in rates:
            sel = [c for c in cells if c['noise'] == noise and c['rate'] == rate
                   and c.get('success')]
            if not sel:
                continue
            # every fit that gave an estimate, successful or not: the successes alone are a
            # set that moves with the success test
            fitted = [c for c in cells if c['noise'] == noise and c['rate'] == rate
                      and 'log10_wp' in c]
            ep_all = np.array([abs(c['log10_wp'] - c['actual'][0]) for c in fitted])
            ep = np.array([abs(c['log10_wp'] - c['actual'][0]) for c in sel])
            ev = np.array([abs(c['log10_wv'] - c['actual'][1]) for c in sel])
            right = [c['cluster'] == c['cluster_actual'] for c in sel
                     if c['cluster_actual'] is not None]
            groups[f'{noise:g} m, {rate:g} Hz'] = {
                'n': len(sel), 'failed': sum(1 for c in cells if c['noise'] == noise and
                                             c['rate'] == rate and not c.get('success')),
                'median_abs_err_log10_wp': float(np.median(ep)),
                'p90_abs_err_log10_wp': float(np.percentile(ep, 90)),
                'n_fitted': len(fitted),
                'median_abs_err_log10_wp_all': float(np.median(ep_all)),
                'median_abs_err_log10_wv': float(np.median(ev)),
                'p90_abs_err_log10_wv': float(np.percentile(ev, 90)),
                'right_cluster': (int(sum(right)), len(right)),
                'median_fit_ms': float(np.median([c['fit_ms'] for c in sel]))}
    return {'cells': cells, 'groups': groups, 'method': method}


#: the calibration's noise levels (m per coordinate), rate (Hz) and the error (decades) a
#: fit called successful with an identifiable weight should stay within
CALIBRATION_NOISE = (0.001, 0.003, 0.01)
CALIBRATION_RATE_HZ = 60.0
CALIBRATION_OFF_DECADES = 0.3


def calibration_section(action, trials, seed, noises=CALIBRATION_NOISE,
                        rate=CALIBRATION_RATE_HZ):
    """
    Whether the flags of ``ml`` fits mean what they say, on whole simulated recordings.

    Parameters
    ----------
    action : str
        'reach' or 'punch' (its table's pairs, the map's subject).
    trials : int
        Seeds per pair and noise level.
    seed : int
        First seed.
    noises : sequence of float
        Tracker noise, m per coordinate.
    rate : float
        Frame rate, Hz.

    Returns
    -------
    dict
        'cells' (one per fit) and 'groups' per noise level and weight: 'n' fits,
        'success', 'trusted' (called successful with the weight identifiable), 'off' (of
        those, off by more than ``CALIBRATION_OFF_DECADES``), 'median_z' (median |error| /
        standard error of the trusted fits).

    """
    from ocr_nodes.core.ioc.fit import FitError
    from ocr_nodes.core.ioc.track import fit_track
    height, mass = MAP_SUBJECT[action]
    cells = []
    for lwp, lwv, fit, target, arm in _table_motions(action):
        for noise in noises:
            for k in range(trials):
                rng = np.random.default_rng(seed + k)
                track, _ = skeleton_track(arm, fit, rate, noise, rng, rest_s=0.5)
                cell = {'actual': (lwp, lwv), 'noise': noise, 'seed': seed + k}
                try:
                    res = fit_track(track, action, target, height, mass)
                    cell.update({'estimate': (res.log10_wp, res.log10_wv),
                                 'success': bool(res.success),
                                 'identifiable': (bool(res.wp_identifiable),
                                                  bool(res.wv_identifiable)),
                                 'se_log10': tuple(float(v) for v in res.extra['se_log10'])})
                except FitError as exc:
                    cell.update({'success': False, 'error': str(exc)})
                cells.append(cell)
    groups = {}
    for noise in noises:
        sel = [c for c in cells if c['noise'] == noise]
        for j, name in enumerate(('w_p', 'w_v')):
            trusted = [c for c in sel if c['success'] and c['identifiable'][j]]
            err = np.array([abs(c['estimate'][j] - c['actual'][j]) for c in trusted])
            se = np.array([c['se_log10'][j] for c in trusted])
            groups[f'{noise * 1e3:g} mm, {name}'] = {
                'n': len(sel), 'success': sum(1 for c in sel if c['success']),
                'trusted': len(trusted),
                'off': int(np.count_nonzero(err > CALIBRATION_OFF_DECADES)),
                'median_z': float(np.median(err / se)) if len(trusted) else math.nan}
    return {'cells': cells, 'groups': groups, 'rate_hz': rate}


def print_calibration(action, section, out=sys.stdout):
    """Print the calibration of the flags."""
    print(f'\nCalibration ({action}, ml; whole {section["rate_hz"]:g} Hz recordings of the '
          'table pairs, the movement found on the hand speed): fits called successful with '
          f'the weight identifiable ("trusted"), those off by more than '
          f'{CALIBRATION_OFF_DECADES:g} decade, median |error| / standard error (0.67 if '
          'the errors were Gaussian with those standard errors)', file=out)
    for key, g in section['groups'].items():
        print(f'  {key:>11}: {g["n"]} fits, {g["success"]} successful, {g["trusted"]} '
              f'trusted, {g["off"]} of them off; median |error| / se {g["median_z"]:.2f}',
              file=out)


# ----------------------------------------------------------------------------- output
def _fmt(v, width=7, prec=3):
    return f'{v:{width}.{prec}f}' if v is not None and math.isfinite(v) else ' ' * (
        width - 3) + 'nan'


def print_table(action, section, methods, out=sys.stdout):
    """Print the noise-free table of an action."""
    name = 'Table 3.1 (reach)' if action == 'reach' else 'Table 3.6 (punch)'
    print(f'\n{name}: noise-free data of the forward solver, fitted through the tracker '
          'path', file=out)
    head = '  actual wp/wv   thesis wp/wv  cl |'
    for m in methods:
        head += f' {m:>5}: wp      wv   cl |'
    print(head + '  residuals of the first method (state costate control terminal)',
          file=out)
    for r in section['rows']:
        line = (f'  {_fmt(r["actual"][0], 5, 2)} {_fmt(r["actual"][1], 5, 2)}   '
                f'{_fmt(r["thesis"][0], 6)} {_fmt(r["thesis"][1], 6)} '
                f'{str(r["cluster_actual"]):>3} |')
        for m in methods:
            e = r['methods'].get(m)
            if e is None:
                line += '   (solver failed)       |'
                continue
            flag = '' if e['wp_identifiable'] and e['wv_identifiable'] else '*'
            line += (f' {_fmt(e["log10_wp"], 7)} {_fmt(e["log10_wv"], 7)}{flag:1}'
                     f'{str(e["cluster"]):>3} |')
        if r['methods']:
            res = r['methods'][methods[0]]['residuals']
            keys = ('state', 'costate', 'control', 'terminal')
            line += '  ' + ' '.join(f'{res[k]:.2e}' for k in keys)
        print(line, file=out)
    print('  (* = flagged not identifiable; cl = cluster on the shipped map)', file=out)
    for m, s in section['summary'].items():
        extra = ''
        if 'same_cluster' in s:
            extra = f', same cluster {s["same_cluster"][0]}/{s["same_cluster"][1]}'
        print(f'  {m:>6}: median |err| log10 w_p {s["median_abs_err_log10_wp"]:.3f}, '
              f'log10 w_v {s["median_abs_err_log10_wv"]:.3f} (max {s["max_abs_err_log10_wp"]:.3f}'
              f', {s["max_abs_err_log10_wv"]:.3f}){extra}', file=out)


def print_bias(rows, out=sys.stdout):
    """Print the bias analysis."""
    print("\nWhere the thesis's bias comes from (reach, KKT least squares of sec. 3.1):",
          file=out)
    for r in rows:
        a = r['actual']
        k = r['kkt_on_cubic']
        print(f'  actual {a[0]:.2f}/{a[1]:.2f}: KKT on cubic-parameterised data '
              f'{k[0]:.3f}/{k[1]:.3f} (costate residual {k[2]["costate"]:.2e})', file=out)
        if 'kkt_on_trapezoidal' in r:
            t = r['kkt_on_trapezoidal']
            print(f'      KKT on trapezoidal-transcription data (IPOPT, tf {t[3]:.2f} s) '
                  f'{t[0]:.4f}/{t[1]:.4f} (costate residual {t[2]["costate"]:.2e})',
                  file=out)
        for m, vals in r['segment_end_shift'].items():
            print(f'      {m:>5}, segment end -1/0/+1 frame (30 Hz): ' + '  '.join(
                f'{v[0]:.2f}/{v[1]:.2f}' for v in vals), file=out)


def print_noise(action, section, out=sys.stdout):
    """Print the noise study."""
    print(f'\nNoise study ({action}, method {section["method"]}; subjects, all table '
          'pairs):', file=out)
    for key, g in section['groups'].items():
        failed = f'; {g["failed"]} failed' if g['failed'] else ''
        print(f'  {key:>14}: n {g["n"]:3d}  |err| log10 w_p median '
              f'{g["median_abs_err_log10_wp"]:.2f} p90 {g["p90_abs_err_log10_wp"]:.2f};  '
              f'w_v median {g["median_abs_err_log10_wv"]:.2f} p90 '
              f'{g["p90_abs_err_log10_wv"]:.2f};  right cluster {g["right_cluster"][0]}/'
              f'{g["right_cluster"][1]};  fit {g["median_fit_ms"]:.0f} ms{failed}; '
              f'all {g["n_fitted"]} estimates: w_p median '
              f'{g["median_abs_err_log10_wp_all"]:.2f}', file=out)


def plot_real(report, path):
    """Real-clip estimates (and their noisy refits) over the shipped map's axes."""
    from ocr_nodes.core.files.figures import pyplot
    from ocr_nodes.core.ocp.clusters import load_cluster_map
    plt = pyplot()
    sections = [report[k] for k in ('real_reaches', 'real_punches') if k in report]
    fig, axes = plt.subplots(1, len(sections), figsize=(6.5 * len(sections), 5.5),
                             squeeze=False)
    for ax, section in zip(axes[0], sections):
        loaded = load_cluster_map(section['kind'])
        if loaded is not None:
            gp, gv, labels = loaded
            for lab in sorted(set(labels.ravel()) - {-1}):
                ii, jj = np.nonzero(labels == lab)
                ax.scatter(gv[jj], gp[ii], s=18, facecolors='none',
                           edgecolors=plt.cm.tab10(lab % 10), alpha=0.4)
        for noise, s in section['noise'].items():
            pts = np.array([(r['log10_wv'], r['log10_wp']) for r in s['rows']
                            if 'log10_wp' in r and np.isfinite(r['log10_wp'])])
            if pts.size:
                ax.scatter(pts[:, 0], pts[:, 1], marker='.', s=12, alpha=0.5,
                           label=f'{float(noise) * 100:g} cm noise')
        for ok, style, label in ((True, 'rx', 'fit succeeded'), (False, 'k+', 'fit failed')):
            pts = np.array([(r['log10_wv'], r['log10_wp']) for r in section['rows']
                            if 'log10_wp' in r and bool(r['success']) == ok])
            if pts.size:
                ax.plot(pts[:, 0], pts[:, 1], style, ms=8, label=label)
        ax.set_xlabel('log10 w_v')
        ax.set_ylabel('log10 w_p')
        ax.set_title(f'real {section["kind"]}es (map: the default problem, for reference)',
                     fontsize=9)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot(report, path):
    """Estimates over the cluster maps (Figs. 3.3, 3.19; estimates as crosses)."""
    from ocr_nodes.core.files.figures import pyplot
    from ocr_nodes.core.ocp.clusters import load_cluster_map
    plt = pyplot()
    actions = list(report['tables'])
    fig, axes = plt.subplots(1, len(actions), figsize=(6.5 * len(actions), 5.5),
                             squeeze=False)
    markers = 'osD^v<>ph*'
    for ax, action in zip(axes[0], actions):
        loaded = load_cluster_map(action)
        rows = report['tables'][action]['rows']
        act = np.array([r['actual'][::-1] for r in rows])
        if loaded is not None:
            gp, gv, labels = loaded
            for lab in sorted(set(labels.ravel()) - {-1}):
                ii, jj = np.nonzero(labels == lab)
                ax.scatter(gv[jj], gp[ii], marker=markers[lab % len(markers)], s=22,
                           facecolors='none', edgecolors=plt.cm.tab10(lab % 10), alpha=0.6,
                           label=f'cluster {lab}')
            x_lo, x_hi = float(gv.min()) - 0.75, float(gv.max()) + 0.25
            y_lo, y_hi = float(gp.min()) - 0.75, float(gp.max()) + 0.25
        else:
            x_lo, x_hi = act[:, 0].min() - 1.0, act[:, 0].max() + 1.0
            y_lo, y_hi = act[:, 1].min() - 1.0, act[:, 1].max() + 1.0

        def clip(pts):
            # estimates outside the map (e.g. a weight at its bound 0, log10 = -6) are
            # drawn on the frame
            return np.stack([np.clip(pts[:, 0], x_lo + 0.1, x_hi - 0.05),
                             np.clip(pts[:, 1], y_lo + 0.1, y_hi - 0.05)], axis=1)

        noise = report.get('noise', {}).get(action)
        if noise:
            pts = np.array([(c['log10_wv'], c['log10_wp']) for c in noise['cells']
                            if c.get('success')])
            if pts.size:
                pts = clip(pts)
                ax.scatter(pts[:, 0], pts[:, 1], marker='.', s=14, c='0.3', alpha=0.6,
                           label=f'noisy trials ({noise["method"]})')
        ax.scatter(act[:, 0], act[:, 1], s=140, facecolors='none', edgecolors='b',
                   linewidths=1.5, label='actual')
        for m, style in (('ml', 'rx'), ('cubic', 'm+'), ('kkt', 'g1')):
            est = np.array([(r['methods'][m]['log10_wv'], r['methods'][m]['log10_wp'])
                            for r in rows if m in r['methods']])
            if est.size:
                est = clip(est)
                ax.plot(est[:, 0], est[:, 1], style, ms=9, mew=1.6, ls='none',
                        label=f'estimate ({m}, noise-free)')
        th = clip(np.array([r['thesis'][::-1] for r in rows]))
        ax.plot(th[:, 0], th[:, 1], 'k^', ms=5, ls='none', label='thesis estimate')
        ax.set_xlim(x_lo, x_hi)
        ax.set_ylim(y_lo, y_hi)
        ax.set_xlabel('log10 w_v')
        ax.set_ylabel('log10 w_p')
        ax.set_title(f'{action}: estimates over the cluster map (frame = out of range)')
        ax.legend(fontsize=7, loc='lower right')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run(args):
    """Run ``ocr report-ioc``; return the exit status."""
    t0 = time.perf_counter()
    report = {'tables': {}, 'noise': {}}
    methods = list(dict.fromkeys(args.methods))
    try:
        subjects = parse_subjects(args.subjects)
    except ValueError:
        print('ocr report-ioc: --subjects takes H:m pairs, e.g. 1.75:70', file=sys.stderr)
        return 2
    out = sys.stderr if args.json else sys.stdout
    if args.calibration:
        report['calibration'] = {}
        for action in args.actions:
            report['calibration'][action] = calibration_section(action, max(args.trials, 1),
                                                                args.seed)
            print_calibration(action, report['calibration'][action], out)
        return _finish(report, t0, out, args.json)
    if args.real or args.punches:
        for folder, punches in ((args.real, False), (args.punches, True)):
            if folder:
                key = 'real_punches' if punches else 'real_reaches'
                report[key] = real_section(folder, punches, args.real_noise, args.seed)
                print_real(report[key], out)
        if args.plot:
            plot_real(report, args.plot)
            print(f'\nplot: {args.plot}', file=out)
        return _finish(report, t0, out, args.json)
    for action in args.actions:
        report['tables'][action] = table_section(action, methods, args.rate)
        print_table(action, report['tables'][action], methods, out)
    if 'reach' in args.actions:
        report['bias'] = bias_section(args.trapezoidal)
        print_bias(report['bias'], out)
    if args.whole:
        report['whole'] = {}
        for action in args.actions:
            report['whole'][action] = whole_section(action, args.rate, args.noise,
                                                    args.rest, args.seed)
            print_whole(action, report['whole'][action], out)
    if args.trials > 0:
        for action in args.actions:
            report['noise'][action] = noise_section(action, args.trials, args.noise,
                                                    args.rates, subjects, args.noise_method,
                                                    args.seed)
            print_noise(action, report['noise'][action], out)
    if args.plot:
        plot(report, args.plot)
        print(f'\nplot: {args.plot}', file=out)
    return _finish(report, t0, out, args.json,
                   default=lambda v: v.tolist() if hasattr(v, 'tolist') else str(v))


def _finish(report, t0, out, as_json, default=str):
    """Print the report's wall time (and the report as JSON); return exit status 0."""
    report['wall_s'] = time.perf_counter() - t0
    print(f'\nreport-ioc took {report["wall_s"]:.0f} s', file=out)
    if as_json:
        print(json.dumps(report, indent=1, default=default))
    return 0
