"""
Scaling table: what one host sustains in real time, by particles, bodies and frame rate.

For each particle count (``--particles``, default 100 300 1000 3000 10000) and frame rate
(``--rates``, default 7 30 120 Hz) the benchmark measures, in this process, the wall-clock
time of a recognizer step (:meth:`Recognizer.step_frames`) that folds K frames
(K = 1, 2, 4, 8) of a simulated person (:mod:`ocr_nodes.core.sim.demo_data`) sampled at that
rate, one BLAS thread, as a recognizer process runs. From these it derives, for B bodies
(``--bodies``, default 1 2 4 8) in one recognizer process each on the host's C cores, the
fewest frames per step that keep up: a body's step, slowed by ``max(1, B / C)`` when the
processes share the cores, must fit in the span of its K frames (K / rate). The table
shows K (the node folds that many frames into each step; every observation is used), or
``cut`` where even the recognizer's ``max_fold_frames`` frames per step do not keep up
(the node then reduces particles, :mod:`ocr_nodes.core.recognition.realtime`). The table is
derived from measured step times, not from a run of the nodes (``ocr bench soak`` is that);
it ignores the middleware's share of the CPU (a few per cent per body). Prints the CPU model
and the load average: the step times depend on the host and on what else runs.

    ocr bench scaling [--particles 100 1000] [--rates 30 120] [--bodies 1 4] [--quick] [--json]
"""
import math
import os
import sys
import time

import numpy as np
from ocr_nodes.bench.soak import cpu_model

FOLDS = (1, 2, 4, 8)


def _stream(library, rate_hz, seconds, seed):
    """Hand positions of a simulated person at ``rate_hz`` (body frame, 2 cm noise)."""
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.sim.demo_data import PersonConfig, sample_stream, simulate_person
    from ocr_nodes.core.sim.tracker import TrackerConfig
    person = PersonConfig(duration_s=seconds)
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, 'reach', M=41)
    motion = simulate_person(library, person, np.random.default_rng(seed), ocp=ocp)
    stream = sample_stream(motion, ocp, arm, TrackerConfig(
        rate_hz=rate_hz, hand_dropout_prob=0.0, outlier_prob=0.0),
        np.random.default_rng(seed + 1))
    hand = stream.hand_body + 0.02 * np.random.default_rng(seed + 2).standard_normal(
        stream.hand_body.shape)
    return stream.times, hand


def step_times_ms(library, base, particles, rate_hz, fold, steps, seed):
    """Median wall time (ms) of steps folding ``fold`` frames, after 3 warm-up steps."""
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    rec = Recognizer(library, RecognizerConfig(n_particles=particles, nominal_rate_hz=rate_hz),
                     np.random.default_rng(seed), arm=base.arm, ocps=base.ocps)
    seconds = (steps + 4) * fold / rate_hz + 1.0
    times, hand = _stream(library, rate_hz, seconds, seed)
    rec.step(times[0], hand[0])
    ms = []
    for k in range(steps + 3):
        sel = slice(1 + k * fold, 1 + (k + 1) * fold)
        res = rec.step_frames(times[sel], list(hand[sel]))
        if k >= 3:
            ms.append(res.step_time_ms)
    return float(np.median(ms))


def frames_per_step(step_ms, rate_hz, bodies, cores, max_fold):
    """Fewest K in FOLDS (<= max_fold) whose shared step fits in K frames, or None."""
    slow = max(1.0, bodies / cores)
    for k in FOLDS:
        if k <= max_fold and slow * step_ms[k] <= 1e3 * k / rate_hz:
            return k
    return None


def run_benchmark(args):
    """Measure the step times, print the scaling table; return the figures as a dict."""
    from ocr_nodes.core.blas import limit_process
    from ocr_nodes.core.recognition.primitives import load_library
    from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
    limit_process()
    quick = bool(getattr(args, 'quick', False))
    particles = list(args.particles or (100, 300, 1000, 3000, 10000))
    rates = list(getattr(args, 'rates', None) or (7.0, 30.0, 120.0))
    bodies = list(getattr(args, 'bodies_list', None) or (1, 2, 4, 8))
    cores = os.cpu_count() or 1
    steps = 3 if quick else 8
    max_fold = RecognizerConfig.max_fold_frames
    library = load_library()
    base = Recognizer(library, RecognizerConfig(n_particles=10), np.random.default_rng(0))
    talk = not getattr(args, 'json', False)
    measured = {}
    start = time.perf_counter()
    for rate in rates:
        for n in particles:
            row = {}
            for k in FOLDS:
                row[k] = step_times_ms(library, base, n, rate, k, steps, int(args.seed))
            measured[(rate, n)] = row
            if talk:
                print(f'  {rate:5.0f} Hz {n:6d} particles: step ms by frames per step '
                      + ', '.join(f'K={k} {v:.1f}' for k, v in row.items()), file=sys.stderr)
    table = {}
    for rate in rates:
        for n in particles:
            for b in bodies:
                table[(rate, n, b)] = frames_per_step(measured[(rate, n)], rate, b, cores,
                                                      max_fold)
    load = os.getloadavg()
    result = {'cpu': cpu_model(), 'cores': cores, 'load_average': load,
              'max_fold_frames': max_fold, 'seconds': time.perf_counter() - start,
              'step_ms': [dict(rate_hz=r, particles=n,
                               **{f'fold_{k}': v for k, v in row.items()})
                          for (r, n), row in measured.items()],
              'frames_per_step': [{'rate_hz': r, 'particles': n, 'bodies': b,
                                   'frames_per_step': k}
                                  for (r, n, b), k in table.items()]}
    if talk:
        print(f'scaling on {result["cpu"]} ({cores} cores), load average '
              f'{load[0]:.2f} {load[1]:.2f} {load[2]:.2f}: frames folded per step to keep '
              f'up (1 = every frame its own step; cut = more than {max_fold}: particles '
              'reduced), one recognizer process per body')
        head = 'rate Hz  particles | ' + ' '.join(f'{b:>3d} bod' for b in bodies)
        print(head)
        print('-' * len(head))
        for rate in rates:
            for n in particles:
                cells = []
                for b in bodies:
                    k = table[(rate, n, b)]
                    cells.append(f'{"cut" if k is None else k:>7}')
                ms = measured[(rate, n)][1]
                print(f'{rate:7.0f}  {n:9d} | ' + ' '.join(cells)
                      + f'   (step {ms:.1f} ms alone, {math.ceil(rate)} frames/s)')
    return result
