"""
Recognizer step time, fidelity of the fast receding-horizon solves, speed-up and scaling.

Simulates a stream of a person reaching between the library's primitives (the same
receding-horizon model, sampled at ``--rate``) and runs the recognizer of thesis ch. 4 on it
(sec. 4.3 uses 1000 particles). Reported, all measured in the same run:

* per particle count: median / p90 / p99 / max step time, the share of the frame interval it
  uses, the shares of the solve tiers (chord, Newton, exact fallback) of
  :mod:`ocr_nodes.core.recognition.transition`, and the ratio to the smallest count (the baseline);
* fidelity on a segment short enough for the exact filter (every receding-horizon solve of
  eq. (4.3) by ``CubicOCP.solve_batch``): the torques the fast path applies over the first
  ``dt`` against those of a converged solve from the same state (relative RMS), and the total
  variation distance between the mode posteriors (eq. (4.11)) of the fast and the exact filter
  run with the same seed on the same data; the speed-up of the fast filter over the exact one;
* without ``--quick``, a scaling table: particles 100/1000/10000, modes 2/4/8 and horizon grid
  sizes M = 4/6/11 (Gauss points), with the growth exponent d log(time) / d log(size).
"""
import math
import os
import time

import numpy as np


def _library(n_modes):
    from dataclasses import replace

    from ocr_nodes.core.recognition.primitives import load_library
    library = load_library()
    prims = list(library.primitives)
    if n_modes <= len(prims):
        prims = prims[:max(1, int(n_modes))]
    else:
        base = list(prims)
        k = 0
        while len(prims) < n_modes:
            p = base[k % len(base)]
            shift = 0.05 * (1 + k // len(base))
            prims.append(replace(p, name='%s_%d' % (p.name, k),
                                 target=(p.target[0] - shift,) + tuple(p.target[1:])))
            k += 1
    return replace(library, primitives=tuple(prims))


def _stream(library, ocp, arm, rate_hz, frames, rng):
    from ocr_nodes.core.sim.demo_data import PersonConfig, sample_stream, simulate_person
    from ocr_nodes.core.sim.tracker import TrackerConfig
    duration = (frames + 1) / float(rate_hz)
    person = PersonConfig(height_m=arm.params.height, mass_kg=arm.params.mass,
                          duration_s=duration, control_rate_hz=max(rate_hz, 10.0),
                          dwell_s=(min(0.5 * duration, 3.0), min(0.6 * duration, 3.6)))
    motion = simulate_person(library, person, rng, ocp=ocp)
    stream = sample_stream(motion, ocp, arm, TrackerConfig(rate_hz=rate_hz,
                                                           hand_dropout_prob=0.0,
                                                           outlier_prob=0.0), rng)
    return stream.times[:frames], stream.hand_body[:frames] + 0.015 * rng.standard_normal(
        stream.hand_body[:frames].shape)


def plan_controls(ocp, arm, x0, z, dt, n_times=3):
    """
    Torques of planned trajectories over the first sampling interval, eq. (A.17).

    Parameters
    ----------
    ocp : CubicOCP
        The problem (its family of plans: ``CubicOCP.kinematics_at``).
    arm : Arm3D or Arm2D
        Arm model (``f_id``).
    x0 : numpy.ndarray, shape (N, 2 nq)
        Start states.
    z : numpy.ndarray, shape (N, nz)
        Decision vectors.
    dt : float
        Sampling interval (s).
    n_times : int
        Times in [0, dt] at which the torque is evaluated.

    Returns
    -------
    numpy.ndarray, shape (n_times, N, nq)

    """
    f_id = arm.f_id.map(z.shape[0])
    out = []
    for t in np.linspace(0.0, float(dt), int(n_times)):
        q, qd, qdd = ocp.kinematics_at(x0, z, t)
        out.append(np.asarray(f_id(q.T, qd.T, qdd.T)).T)
    return np.stack(out)


#: RecognizerConfig changes of the fast filter measured here (``--solver-tiers``,
#: ``--chord-steps``, ``--solver-threads``, ``--velocity-window``; none = the recognizer's
#: defaults)
_FAST_CHANGES = {}


def _recognizer(library, arm, ocps, n, rate, seed, exact=False):
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    changes = dict(_FAST_CHANGES)
    if exact:
        changes = {'solver_tiers': ('exact',), 'plan_path': changes.get('plan_path', 'joint'),
                   'velocity_window_s': changes.get('velocity_window_s', 0.0)}
    cfg = RecognizerConfig(n_particles=int(n), nominal_rate_hz=rate, **changes)
    return Recognizer(library, cfg, np.random.default_rng(seed), arm=arm, ocps=ocps)


def _timed_run(rec, times, hand, pace_hz=None):
    """
    Run a recognizer: results, solver-tier info and CPU time (ms) of every step.

    ``pace_hz``: step in real time, each step started at its frame's due time (the process
    sleeps in between, as a live recognizer does); None: back to back. A paced step costs
    more here (1.5-1.7x on the 2-core VMs of 2026-12-18): between frames the core runs other
    work or idles, and the step starts with cold caches and branch predictors.
    """
    tiers = []
    orig = rec.model.predict

    def predict(states, modes, memory):
        out = orig(states, modes, memory)
        tiers.append(dict(out[2]))
        return out

    rec.model.predict = predict
    results, cpu_ms = [], []
    start = time.perf_counter()
    for k, (t, y) in enumerate(zip(times, np.asarray(hand, dtype=float))):
        if pace_hz:
            time.sleep(max(0.0, start + k / pace_hz - time.perf_counter()))
        c0 = time.process_time()
        results.append(rec.step(t, y))
        cpu_ms.append(1e3 * (time.process_time() - c0))
    rec.model.predict = orig
    return results, tiers, cpu_ms


def fidelity(library, arm, ocps, times, hand, n, rate, seed, samples_per_step=40):
    """
    Fast against exact filter on one segment: controls, posteriors and speed-up.

    Parameters
    ----------
    library : PrimitiveLibrary
        Modes.
    arm : Arm3D or Arm2D
        Arm model.
    ocps : dict
        action -> CubicOCP, shared by both filters.
    times, hand : numpy.ndarray
        Frame times (T,) and hand observations (T, 3).
    n : int
        Particles of both filters.
    rate : float
        Nominal frame rate (Hz).
    seed : int
        Seed of both filters' generators.
    samples_per_step : int
        Particles per step whose control is compared with a converged exact solve.

    Returns
    -------
    dict
        ``control_rel_rms`` (sqrt(sum |u_fast - u_exact|^2 / sum |u_exact|^2) over the
        sampled particles and 3 times in [0, dt]), ``control_rel_max`` (largest
        per-particle relative error), ``exact_resolve_success`` (share of the converged
        re-solves that met the solver's tolerance), ``posterior_tv`` (largest total
        variation distance between the two filters' mode posteriors over the segment),
        ``posterior_tv_mean``, ``posterior_tv_seeds`` / ``posterior_tv_seeds_mean`` (the
        same between the exact filter and the exact filter of seed + 1: the Monte-Carlo
        spread of the posteriors, which a TV between two filters that have left lockstep
        measures too), ``fast_median_ms``, ``exact_median_ms``,
        ``speedup_vs_exact`` and ``frames``, ``particles``.

    """
    fast = _recognizer(library, arm, ocps, n, rate, seed)
    records = []
    orig = fast.model.predict

    def predict(states, modes, memory):
        out = orig(states, modes, memory)
        idx = np.arange(states.shape[0])
        records.append((np.array(states), np.array(modes), out[1]['z'][idx, modes].copy(),
                        float(fast.model.dt)))
        return out

    fast.model.predict = predict
    fast_results = fast.run(times, hand)
    fast.model.predict = orig
    exact = _recognizer(library, arm, ocps, n, rate, seed, exact=True)
    exact_results = exact.run(times, hand)
    other_seed = _recognizer(library, arm, ocps, n, rate, seed + 1, exact=True)
    other_seed = other_seed.run(times, hand)

    def distances(first, second):
        return [0.5 * float(np.sum(np.abs(a.probabilities - b.probabilities)))
                for a, b in zip(first, second)]
    tv = distances(fast_results, exact_results)
    tv_seeds = distances(exact_results, other_seed)
    num = den = 0.0
    worst = 0.0
    solved = total = 0
    for states, modes, z, dt in records:
        ok_rows = np.flatnonzero(np.all(np.isfinite(states), axis=1)
                                 & np.all(np.isfinite(z), axis=1))
        pick = ok_rows[np.linspace(0, ok_rows.size - 1,
                                   min(samples_per_step, ok_rows.size)).astype(int)]
        for mode in np.unique(modes[pick]):
            sel = pick[modes[pick] == mode]
            ocp = fast.transition.mode_ocps[int(mode)]
            z_exact, success = ocp.solve_batch(
                states[sel], fast.transition.targets[mode], fast.transition.w_p[mode],
                fast.transition.w_v[mode], z[sel])
            solved += int(np.count_nonzero(success))
            total += sel.size
            good = np.asarray(success, dtype=bool)
            if not np.any(good):
                continue
            u_fast = plan_controls(ocp, arm, states[sel][good], z[sel][good], dt)
            u_exact = plan_controls(ocp, arm, states[sel][good], z_exact[good], dt)
            err = np.sum((u_fast - u_exact) ** 2, axis=(0, 2))
            ref = np.sum(u_exact ** 2, axis=(0, 2))
            num += float(np.sum(err))
            den += float(np.sum(ref))
            worst = max(worst, float(np.max(np.sqrt(err / np.maximum(ref, 1e-300)))))
    fast_ms = float(np.median([r.step_time_ms for r in fast_results[1:]]))
    exact_ms = float(np.median([r.step_time_ms for r in exact_results[1:]]))
    return {'particles': int(n), 'frames': int(len(times)),
            'control_rel_rms': math.sqrt(num / den) if den > 0 else math.nan,
            'control_rel_max': worst,
            'exact_resolve_success': solved / total if total else math.nan,
            'posterior_tv': float(np.max(tv)), 'posterior_tv_mean': float(np.mean(tv)),
            'posterior_tv_seeds': float(np.max(tv_seeds)),
            'posterior_tv_seeds_mean': float(np.mean(tv_seeds)),
            'fast_median_ms': fast_ms, 'exact_median_ms': exact_ms,
            'speedup_vs_exact': exact_ms / fast_ms if fast_ms > 0 else math.nan}


def _row(rec, times, hand, rate, paced=False):
    from ocr_nodes.core.recognition.offline import timing_stats
    results, tiers, cpu_ms = _timed_run(rec, times, hand, pace_hz=rate if paced else None)
    steps = [r.step_time_ms for r in results[1:]]
    stats = timing_stats(steps)
    stats['median_ms'], stats['p99_ms'] = stats['median'], stats['p99']
    # CPU time of this process per step: the wall-clock figures include the time other
    # processes on a shared machine hold the core
    cpu = timing_stats(cpu_ms[1:])
    stats['cpu_median_ms'], stats['cpu_p99_ms'] = cpu['median'], cpu['p99']
    stats['first_step_ms'] = float(steps[0]) if steps else math.nan
    stats['realtime_factor'] = (stats['median'] * 1e-3 * rate
                                if stats['median'] is not None else math.nan)
    stats['fallback_share_mean'] = float(np.mean([r.exact_fallback_share
                                                  for r in results[1:]]))
    for key in ('chord_share', 'newton_share', 'gradients_per_solve',
                'hessian_refresh_share'):
        values = [t[key] for t in tiers if key in t]
        stats[key] = float(np.mean(values)) if values else math.nan
    return stats


def _growth(sizes, medians):
    """Return the slope of log(median) against log(size) between the first and last sizes."""
    if len(sizes) < 2 or not (medians[0] > 0 and medians[-1] > 0):
        return math.nan
    return math.log(medians[-1] / medians[0]) / math.log(sizes[-1] / sizes[0])


def scaling(seed, rate, frames, particles=(100, 1000, 10000), modes=(2, 4, 8),
            horizons=(4, 6, 11)):
    """
    Median step time against particles, modes and horizon grid size.

    Parameters
    ----------
    seed : int
        Seed of stream and filters.
    rate : float
        Frame rate (Hz).
    frames : int
        Frames per configuration.
    particles, modes, horizons : tuple of int
        Values scanned (the others held at 1000 particles, 4 modes and the default M).

    Returns
    -------
    dict
        ``particles``, ``modes``, ``horizon_points``: lists of rows (size, median_ms,
        p99_ms, fallback share) and the growth exponent of each.

    """
    from ocr_nodes.core.model.arms import arm_model
    from ocr_nodes.core.recognition.recognizer import build_ocps, RecognizerConfig
    out = {}
    base_library = _library(4)
    arm = arm_model(base_library.arm, base_library.subject.height_m, base_library.subject.mass_kg)
    ocps_default = build_ocps(arm, base_library)
    times, hand = _stream(base_library, ocps_default['reach'], arm, rate, frames,
                          np.random.default_rng(seed))

    def measure(library, ocps, n):
        rec = _recognizer(library, arm, ocps, n, rate, seed)
        row = _row(rec, times, hand, rate)
        return {'median_ms': row['median'], 'p99_ms': row['p99'],
                'cpu_median_ms': row['cpu_median_ms'],
                'fallback_share': row['fallback_share_mean']}

    scans = (('particles', particles, lambda v: (base_library, ocps_default, v)),
             ('modes', modes, lambda v: (_library(v), ocps_default, 1000)),
             ('horizon_points', horizons,
              lambda v: (base_library, ocps_default if v == RecognizerConfig.horizon_points
                         else build_ocps(arm, base_library, horizon_points=v), 1000)))
    for name, values, setup in scans:
        rows = []
        for v in values:
            library, ocps, n = setup(v)
            rows.append(dict(size=int(v), **measure(library, ocps, n)))
        out[name] = {'rows': rows, 'growth_exponent': _growth(
            [r['size'] for r in rows], [r['median_ms'] for r in rows])}
    return out


def run_benchmark(args):
    """
    Measure recognizer step times and fidelity; print a table unless ``args.json``.

    Parameters
    ----------
    args : argparse.Namespace
        ``particles`` (list of counts, default 100 1000), ``rate`` (Hz, default 30),
        ``modes`` (default 4), ``seed``, ``quick`` (fewer frames, no scaling table),
        ``json``, ``solver_tiers``, ``chord_steps`` and ``solver_threads`` of the fast
        filter (None = the recognizer's defaults), ``plan_path`` (the family of plans of
        both filters and of the simulated person; default 'joint'), ``velocity_window``
        (both filters' ``velocity_window_s``; None = the default).

    Returns
    -------
    dict
        Per particle count (``particles``): median/p90/p99/max step time (ms; also as
        ``median_ms``, ``p99_ms``), real-time factor, solver-tier shares, ratio to the
        baseline (smallest count), CPU time per step of this process (``cpu_median_ms``,
        ``cpu_p99_ms``); top level: ``median_ms``, ``p99_ms`` and
        ``exact_fallback_share`` of the largest count, ``control_rel_rms``,
        ``posterior_tv`` and ``speedup_vs_exact`` of the fidelity segment (``fidelity``),
        the load average, the CPU model, core count, solver threads and the chord driver's
        build (``cpu``: whether its SIMD lanes ran), and
        without ``quick`` the ``scaling`` table.

    """
    _FAST_CHANGES.clear()
    if getattr(args, 'solver_tiers', None):
        _FAST_CHANGES['solver_tiers'] = tuple(args.solver_tiers)
    if getattr(args, 'chord_steps', None) is not None:
        _FAST_CHANGES['chord_steps'] = int(args.chord_steps)
    if getattr(args, 'solver_threads', None) is not None:
        _FAST_CHANGES['solver_threads'] = int(args.solver_threads)
    if getattr(args, 'velocity_window', None) is not None:
        _FAST_CHANGES['velocity_window_s'] = float(args.velocity_window)
    plan_path = getattr(args, 'plan_path', None) or 'joint'
    _FAST_CHANGES['plan_path'] = plan_path
    from ocr_nodes.core.blas import limit_process
    from ocr_nodes.core.model.arms import arm_model
    from ocr_nodes.core.recognition.recognizer import build_ocps, RecognizerConfig
    limit_process()   # one core, as the recognizer node (the CPU columns show it)
    counts = sorted(getattr(args, 'particles', None) or [100, 1000])
    rate = float(getattr(args, 'rate', 30.0) or 30.0)
    n_modes = int(getattr(args, 'modes', 4) or 4)
    seed = int(getattr(args, 'seed', 0) or 0)
    quick = bool(getattr(args, 'quick', False))
    # 10 s: the stream reaches the joint bounds (frames 190-198), where a few particles
    # need the exact solver; the p99 must include such frames
    frames = 12 if quick else 300
    load_before = os.getloadavg()
    library = _library(n_modes)
    start = time.perf_counter()
    arm = arm_model(library.arm, library.subject.height_m, library.subject.mass_kg)
    ocps = build_ocps(arm, library, path=plan_path)
    _recognizer(library, arm, ocps, 1, rate, seed)   # compiles the batch gradients
    build_s = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    times, hand = _stream(library, ocps[library.primitives[0].action], arm, rate, frames, rng)
    rows = {}
    for n in counts:
        rows[int(n)] = _row(_recognizer(library, arm, ocps, n, rate, seed), times, hand, rate)
        # the same stream in real time, as live: the figures the targets are checked on
        rows[int(n)]['paced'] = _row(_recognizer(library, arm, ocps, n, rate, seed), times,
                                     hand, rate, paced=True)
    base = rows[counts[0]]['median']
    for n in counts:
        rows[n]['ratio_to_baseline'] = rows[n]['median'] / base if base else math.nan
    fid_n = min(int(counts[-1]), 30 if quick else 1000)
    fid_frames = 6 if quick else 12
    fid = fidelity(library, arm, ocps, times[:fid_frames], hand[:fid_frames], fid_n, rate,
                   seed, samples_per_step=10 if quick else 40)
    top = rows[counts[-1]]['paced']
    interval_ms = 1e3 / rate
    # the 30 Hz targets (33 / 50 ms) are one and 1.5 frame intervals: keeping up with the
    # stream, judged on the paced steps
    realtime = {'frame_interval_ms': interval_ms, 'paced_median_ms': top['median'],
                'paced_p99_ms': top['p99'],
                'median_within_interval': bool(top['median'] <= interval_ms),
                'p99_within_1_5_intervals': bool(top['p99'] <= 1.5 * interval_ms)}
    out = {'rate_hz': rate, 'modes': n_modes, 'rest_mode': bool(RecognizerConfig.rest_mode),
           'seed': seed,
           'frames': int(len(times)),
           'build_s': build_s, 'baseline_particles': int(counts[0]),
           'particles': {str(n): rows[n] for n in counts},
           'median_ms': rows[counts[-1]]['median'], 'p99_ms': rows[counts[-1]]['p99'],
           'paced_median_ms': top['median'], 'paced_p99_ms': top['p99'],
           'exact_fallback_share': rows[counts[-1]]['fallback_share_mean'],
           'control_rel_rms': fid['control_rel_rms'], 'posterior_tv': fid['posterior_tv'],
           'speedup_vs_exact': fid['speedup_vs_exact'], 'fidelity': fid, 'realtime': realtime}
    if not quick:
        out['scaling'] = scaling(seed, rate, 30)
    out['load_average'] = {'before': list(load_before), 'after': list(os.getloadavg())}
    from ocr_nodes.bench.fit_batch import _cpu_model
    tiers = _recognizer(library, arm, ocps, 1, rate, seed).transition.tiers
    drivers = [getattr(s, 'fused', None) for t in tiers if t.name == 'chord'
               for s in t.solvers.values()]
    out['cpu'] = {'model': _cpu_model(), 'cores': os.cpu_count(),
                  'solver_threads': int(_FAST_CHANGES.get('solver_threads', 1)),
                  'plan_path': plan_path,
                  'velocity_window_s': float(_FAST_CHANGES.get(
                      'velocity_window_s', RecognizerConfig.velocity_window_s)),
                  'chord_driver': ', '.join(sorted({d.build for d in drivers if d is not None})
                                            ) or 'numpy'}
    if not getattr(args, 'json', False):
        _print(out, counts, rate, n_modes, build_s)
    return out


def _print(out, counts, rate, n_modes, build_s):
    rows = out['particles']
    print('recognizer: %d modes%s, %d frames at %g Hz (frame interval %.1f ms); solvers '
          'built in %.1f s; load average %.2f before, %.2f after' % (
              n_modes, ' + rest' if out['rest_mode'] else '', out['frames'], rate,
              1e3 / rate, build_s,
              out['load_average']['before'][0], out['load_average']['after'][0]))
    print('cpu: %s, %d cores; solver threads %d; chord driver %s; velocity window %g s (cpu '
          'columns: CPU time of the process per step)' % (
              out['cpu']['model'], out['cpu']['cores'] or 0, out['cpu']['solver_threads'],
              out['cpu']['chord_driver'], out['cpu']['velocity_window_s']))
    print('%10s %10s %10s %10s %10s %12s %10s %9s %9s %9s %9s %9s %9s' % (
        'particles', 'median ms', 'p90 ms', 'p99 ms', 'max ms', 'x frame time',
        'vs %d' % counts[0], 'chord', 'newton', 'fallback', 'grad/sol', 'cpu med', 'cpu p99'))
    for n in counts:
        for label, r in (('', rows[str(n)]), (' paced', rows[str(n)]['paced'])):
            print('%10s %10.1f %10.1f %10.1f %10.1f %12.2f %10.2f %9.3f %9.3f %9.4f %9.2f '
                  '%9.1f %9.1f' % (
                      '%d%s' % (n, label), r['median'], r['p90'], r['p99'], r['max'],
                      r['realtime_factor'], r['median'] / rows[str(counts[0])]['median'],
                      r['chord_share'], r['newton_share'], r['fallback_share_mean'],
                      r['gradients_per_solve'], r['cpu_median_ms'], r['cpu_p99_ms']))
    print('(paced: each step started at the due time of its frame, as live; the others back '
          'to back, with warm caches)')
    rt, top = out['realtime'], rows[str(counts[-1])]['paced']
    print('real time, %d particles at %g Hz, paced: median %.1f ms %s the %.1f ms frame '
          'interval, p99 %.1f ms %s 1.5 intervals (%.1f ms)' % (
              counts[-1], rate, top['median'], 'within' if rt['median_within_interval']
              else 'NOT within', rt['frame_interval_ms'], top['p99'],
              'within' if rt['p99_within_1_5_intervals'] else 'NOT within',
              1.5 * rt['frame_interval_ms']))
    f = out['fidelity']
    print('fidelity (%d particles, %d frames, same seed and data): control rel. RMS %.2e '
          '(max %.2e, exact re-solves converged %.3f); posterior TV max %.4f (mean %.4f); '
          'step median fast %.1f ms, exact %.1f ms: speed-up %.1fx' % (
              f['particles'], f['frames'], f['control_rel_rms'], f['control_rel_max'],
              f['exact_resolve_success'], f['posterior_tv'], f['posterior_tv_mean'],
              f['fast_median_ms'], f['exact_median_ms'], f['speedup_vs_exact']))
    print('  (the Monte-Carlo spread: two exact filters, seeds %d and %d, posterior TV max %.4f, '
          'mean %.4f)' % (out['seed'], out['seed'] + 1, f['posterior_tv_seeds'],
                          f['posterior_tv_seeds_mean']))
    if 'scaling' in out:
        for name, scan in out['scaling'].items():
            print('scaling in %s (growth exponent %.2f):' % (name, scan['growth_exponent']))
            for r in scan['rows']:
                print('  %8d  median %8.1f ms  p99 %8.1f ms  cpu median %8.1f ms  fallback '
                      '%.4f' % (r['size'], r['median_ms'], r['p99_ms'], r['cpu_median_ms'],
                                r['fallback_share']))
