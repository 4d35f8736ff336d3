"""
Benchmark of the inverse fit (thesis ch. 3): one fit from a skeleton track.

Measured in one run, on one core (BLAS limited to one thread inside the fit):

* ``fit_track`` wall-clock time per method of a warm fit (the solvers built; the window,
  body frame, segmentation, IK, smoothing, torques, estimation and the residual blocks
  included) on whole recordings (0.5 s of rest, the motion, 0.5 s of rest) of a noise-free
  60 Hz reach, a 1 cm-noise 60 Hz reach and a noise-free 60 Hz punch, on the real reaches
  of ``--real DIR`` (default ``shared/data/mocap/smartbody`` beside the checkout, when it is
  there; the median over the clips), and the time of the steps of the default data path;
* the thesis's least squares, eqs. (3.4)-(3.10) (1205 equations, 802 unknowns for the 3D
  arm), solved (a) by this package's banded elimination of the multipliers plus the
  2-column non-negative least squares and (b) densely as a baseline: the same bounded least
  squares on the full matrix with ``scipy.optimize.lsq_linear`` (BVLS), and unbounded with
  ``numpy.linalg.lstsq``. The estimates agree; the medians and the speed-up are printed.
"""
import json
import pathlib
import statistics
import time

import numpy as np


def _median_ms(fun, reps):
    times = []
    out = None
    for _ in range(reps):
        t0 = time.perf_counter()
        out = fun()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times), out


def run_benchmark(args):
    """
    Run the IOC benchmark and print a table.

    Parameters
    ----------
    args : argparse.Namespace
        ``quick`` (fewer repetitions) and ``seed`` are used.

    Returns
    -------
    dict
        Median times (ms) per case and method, the least-squares baseline and ratio.

    """
    from scipy.optimize import lsq_linear

    from ocr_nodes.core.blas import single_thread
    from ocr_nodes.core.files.resources import SOURCE_ROOT
    from ocr_nodes.core.ioc.diagnostics import nnls_small
    from ocr_nodes.core.ioc.fit import models
    from ocr_nodes.core.ioc.kkt import KKTIOC
    from ocr_nodes.core.ioc.recorded import fit_reach_folder
    from ocr_nodes.core.ioc.track import fit_track, track_window, window_movements
    from ocr_nodes.core.sim.cubic_motion import MAP_SUBJECT, optimal_motion
    from ocr_nodes.core.sim.tracker import skeleton_track
    from ocr_nodes.core.tracking.ik import arm_angles
    from ocr_nodes.core.tracking.smoothing import smooth

    quick = bool(getattr(args, 'quick', False))
    reps = 3 if quick else 15
    rng = np.random.default_rng(int(getattr(args, 'seed', 0) or 0))
    figures = {'fit_ms': {}, 'steps_ms': {}, 'least_squares_ms': {}}
    cases = []
    for action, log_w, noise in (('reach', (3.0, 2.0), 0.0), ('reach', (3.0, 2.0), 0.01),
                                 ('punch', (3.0, 0.5), 0.0)):
        height, mass = MAP_SUBJECT[action]
        sol, fit, target, arm = optimal_motion(action, *log_w, height, mass)
        track, hold = skeleton_track(arm, fit, 60.0, noise, rng, rest_s=0.5)
        cases.append((f'{action} {log_w[0]:g}/{log_w[1]:g}, {noise * 100:g} cm, 60 Hz',
                      action, track, hold, fit, target, height, mass, sol))
    print('IOC benchmark: a warm fit of a whole recording (median wall-clock, ms; kkt on the '
          "thesis's 101-point grid, cubic and ml on their Gauss rule)")
    print(f'{"case":>32} | {"ml":>8} {"cubic":>8} {"kkt":>8} | estimates (log10 w_p / w_v)')
    for name, action, track, hold, fit, target, h, m, _ in cases:
        row = {}
        ests = []
        for method in ('ml', 'cubic', 'kkt'):
            fit_track(track, action, target, h, m, method=method)   # build the solvers
            ms, res = _median_ms(lambda: fit_track(track, action, target, h, m,
                                                   method=method), reps)
            row[method] = ms
            ests.append(f'{method} {res.log10_wp:.2f}/{res.log10_wv:.2f}')
        figures['fit_ms'][name] = row
        print(f'{name:>32} | {row["ml"]:8.1f} {row["cubic"]:8.1f} {row["kkt"]:8.1f} | '
              + ', '.join(ests))
    folder = getattr(args, 'real', None) or str(
        SOURCE_ROOT.parent / 'shared' / 'data' / 'mocap' / 'smartbody')
    if pathlib.Path(folder, 'segments.json').is_file():
        clips = None
        if quick:   # the first three clips
            clips = [c['clip'] for c in json.loads(
                pathlib.Path(folder, 'segments.json').read_text())[:3]]
        fit_reach_folder(folder, clips=clips)                   # build the solvers
        rows = fit_reach_folder(folder, clips=clips)
        ms = [r['fit_ms'] for r in rows if 'fit_ms' in r]
        figures['real_reaches'] = {'folder': folder, 'clips': len(rows),
                                   'fit_ms_median': statistics.median(ms),
                                   'fit_ms_max': max(ms),
                                   'succeeded': int(sum(r['success'] for r in rows))}
        print(f'{"real reaches (median, " + str(len(rows)) + " clips)":>32} | '
              f'{statistics.median(ms):8.1f} {"":>8} {"":>8} | max {max(ms):.0f} ms, '
              f'{figures["real_reaches"]["succeeded"]} fits succeed')
    # steps of the data path (noise-free reach case)
    name, action, track, hold, fit, target, h, m, sol = cases[0]
    arm, cubic, kkt = models(action, h, m)
    with single_thread():
        window = track_window(track)
        moves = window_movements(window, action)
        sel = slice(moves[0].start_index - 1, moves[0].end_index + 2)
        points = {k: v[sel] for k, v in window.points.items()}
        steps = {
            'window + body frame': _median_ms(lambda: track_window(track), reps)[0],
            'segmentation': _median_ms(lambda: window_movements(window, action), reps)[0],
            'IK': _median_ms(lambda: arm_angles(points, action), reps)[0],
        }
        t = window.t[sel] - window.t[sel][0]
        q = arm_angles(points, action)
        steps['smoothing (GCV, 4 joints)'] = _median_ms(lambda: smooth(t, q), reps)[0]
        x = np.concatenate([sol.q, sol.qd], axis=1)
        steps['KKT assembly (3.8)-(3.10)'] = _median_ms(
            lambda: kkt.assemble(x, sol.u, sol.tf, target), reps)[0]
    figures['steps_ms'] = steps
    print('\nsteps (reach, noise-free):')
    for key, val in steps.items():
        print(f'  {key:>28}: {val:7.2f} ms')
    # the least squares: banded elimination vs dense baselines, same system
    system = kkt.assemble(x, sol.u, sol.tf, target)
    dense = np.concatenate([system.a_psi, system.a_lam.toarray()], axis=1)
    lb = np.r_[0.0, 0.0, np.full(dense.shape[1] - 2, -np.inf)]

    def banded():
        g, r, lam_of = KKTIOC.reduce(system)
        psi = nnls_small(g, r)
        return psi, lam_of(psi)

    def dense_bvls():
        return lsq_linear(dense, system.rhs, bounds=(lb, np.inf), method='bvls').x

    def dense_lstsq():
        return np.linalg.lstsq(dense, system.rhs, rcond=None)[0]

    with single_thread():
        t_band, (psi, _) = _median_ms(banded, reps)
        t_bvls, x_bvls = _median_ms(dense_bvls, max(2, reps // 5))
        t_lstsq, x_lstsq = _median_ms(dense_lstsq, max(2, reps // 3))
    figures['least_squares_ms'] = {
        'shape': list(dense.shape), 'banded_elimination': t_band, 'dense_bvls': t_bvls,
        'dense_lstsq_unbounded': t_lstsq, 'speedup_vs_bvls': t_bvls / t_band,
        'speedup_vs_lstsq': t_lstsq / t_band,
        'psi_banded': psi.tolist(), 'psi_dense_bvls': x_bvls[:2].tolist(),
        'psi_dense_lstsq': x_lstsq[:2].tolist()}
    print(f'\nthesis least squares (3.4)-(3.10), {dense.shape[0]} x {dense.shape[1]}:')
    print(f'  banded elimination + 2-column NNLS: {t_band:8.2f} ms   w = {psi}')
    print(f'  dense BVLS (scipy lsq_linear)     : {t_bvls:8.2f} ms   w = {x_bvls[:2]}  '
          f'(x{t_bvls / t_band:.0f})')
    print(f'  dense lstsq, unbounded (numpy)    : {t_lstsq:8.2f} ms   w = {x_lstsq[:2]}  '
          f'(x{t_lstsq / t_band:.0f})')
    default_ms = figures['fit_ms'][cases[0][0]]['ml']
    real = figures.get('real_reaches')
    print(f'\ngoal: a warm fit <= 100 ms median, real clips included: ml on the noise-free '
          f'reach {default_ms:.1f} ms, with 1 cm noise {figures["fit_ms"][cases[1][0]]["ml"]:.1f}'
          f' ms, punch (incl. its multi-start global check) '
          f'{figures["fit_ms"][cases[2][0]]["ml"]:.1f} ms'
          + (f', real reaches {real["fit_ms_median"]:.1f} ms' if real else
             ' (no real clips found: --real DIR)'))
    return figures
