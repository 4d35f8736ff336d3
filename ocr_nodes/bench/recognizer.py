"""
Recognizer step time versus number of particles (thesis sec. 4.3 uses 1000 particles).

Simulates a short stream of a person reaching between the library's primitives (the same
receding-horizon model, sampled at ``--rate``), then runs the recognizer on it with each
particle count and reports the median / p90 / p99 / max step time, the share of the frame
interval it uses (real-time factor) and the ratio to the smallest particle count measured in
the same run (the baseline).
"""
import math
import time

import numpy as np


def _library(n_modes):
    from dataclasses import replace

    from ocr_nodes.core.primitives import load_library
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
    from ocr_nodes.core.demo_data import (
        PersonConfig, sample_stream, simulate_person, TrackerConfig)
    duration = (frames + 1) / float(rate_hz)
    person = PersonConfig(height_m=arm.params.height, mass_kg=arm.params.mass,
                          duration_s=duration, control_rate_hz=max(rate_hz, 10.0),
                          dwell_s=(0.5 * duration, 0.6 * duration))
    motion = simulate_person(library, person, rng, ocp=ocp)
    stream = sample_stream(motion, ocp, arm, TrackerConfig(rate_hz=rate_hz,
                                                           hand_dropout_prob=0.0,
                                                           outlier_prob=0.0), rng)
    return stream.times[:frames], stream.hand_body[:frames] + 0.015 * rng.standard_normal(
        stream.hand_body[:frames].shape)


def run_benchmark(args):
    """
    Measure recognizer step times; print a table unless ``args.json``.

    Parameters
    ----------
    args : argparse.Namespace
        ``particles`` (list of counts, default 100 1000), ``rate`` (Hz, default 30),
        ``modes`` (default 4), ``seed``, ``quick`` (fewer frames), ``json``.

    Returns
    -------
    dict
        Per particle count: median/p90/p99/max step time (ms), real-time factor, ratio to
        the baseline (smallest count); plus build time and frames.

    """
    from ocr_nodes.core.offline_recognition import timing_stats
    from ocr_nodes.core.recognizer import build_ocps, Recognizer, RecognizerConfig, _build_arm
    counts = sorted(getattr(args, 'particles', None) or [100, 1000])
    rate = float(getattr(args, 'rate', 30.0) or 30.0)
    n_modes = int(getattr(args, 'modes', 4) or 4)
    seed = int(getattr(args, 'seed', 0) or 0)
    quick = bool(getattr(args, 'quick', False))
    frames = 12 if quick else 40
    library = _library(n_modes)
    start = time.perf_counter()
    arm = _build_arm(library, library.subject.height_m, library.subject.mass_kg)
    ocps = build_ocps(arm, library)
    build_s = time.perf_counter() - start
    rng = np.random.default_rng(seed)
    times, hand = _stream(library, ocps[library.primitives[0].action], arm, rate, frames, rng)
    rows = {}
    for n in counts:
        rec = Recognizer(library, RecognizerConfig(n_particles=int(n), nominal_rate_hz=rate),
                         np.random.default_rng(seed), arm=arm, ocps=ocps)
        results = rec.run(times, hand)
        stats = timing_stats([r.step_time_ms for r in results[1:]])
        stats['realtime_factor'] = (stats['median'] * 1e-3 * rate
                                    if stats['median'] is not None else math.nan)
        stats['fallback_share_mean'] = float(np.mean([r.exact_fallback_share
                                                      for r in results[1:]]))
        rows[int(n)] = stats
    base = rows[counts[0]]['median']
    for n in counts:
        rows[n]['ratio_to_baseline'] = rows[n]['median'] / base if base else math.nan
    out = {'rate_hz': rate, 'modes': n_modes, 'frames': int(len(times)),
           'build_s': build_s, 'baseline_particles': int(counts[0]),
           'particles': {str(n): rows[n] for n in counts}}
    if not getattr(args, 'json', False):
        print('recognizer: %d modes, %d frames at %g Hz (frame interval %.1f ms); solvers '
              'built in %.1f s' % (n_modes, len(times), rate, 1e3 / rate, build_s))
        print('%10s %10s %10s %10s %10s %12s %10s %10s' % (
            'particles', 'median ms', 'p90 ms', 'p99 ms', 'max ms', 'x frame time',
            'vs %d' % counts[0], 'fallback'))
        for n in counts:
            r = rows[n]
            print('%10d %10.1f %10.1f %10.1f %10.1f %12.2f %10.2f %10.3f' % (
                n, r['median'], r['p90'], r['p99'], r['max'], r['realtime_factor'],
                r['ratio_to_baseline'], r['fallback_share_mean']))
    return out
