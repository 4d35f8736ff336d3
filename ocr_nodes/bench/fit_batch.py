"""
Benchmark of ``ocr fit-batch``: bags per second on Dask with 1 and 2 workers, against a loop.

Measured in one run, on the same simulated bags (forward-optimal reaches of
``ocr simulate reach ... --bag`` at 30 Hz between 0.5 s of rest, each fitted whole with the
default method, on the reach the segmentation finds):

* the baseline: a serial loop of ``ocr fit BAG ... --json`` processes (what a lab does
  today), on the first few bags; each process pays the interpreter, CasADi and the models;
* the rows fitted in this process one after the other, after a warm-up (``--workers 0``:
  the fits alone);
* the Dask engine with an embedded LocalCluster of 1 and of 2 worker processes (one thread
  each): the start-up (cluster and warm-up) and the steady rate (first submission to last
  result) apart, and end to end.

The targets are >= 1.7x from 1 to 2 workers (steady rates, 2 cores) and >= 10x over the
serial ``ocr fit`` loop (end to end, start-up included). The CPU model and the load average
before and after are printed: on a shared machine the figures are only as good as the
load lets them be.
"""
import contextlib
import io
import os
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

#: (log10 w_p, log10 w_v) grid of the simulated bags, cycled
WEIGHTS = tuple((wp, wv) for wp in (1.5, 2.0, 2.5, 3.0, 3.5) for wv in (0.5, 1.5, 2.5))
TARGETS = ((0.35, -0.10, -0.25), (0.40, -0.05, -0.20), (0.30, -0.15, -0.30))
HOLD_S = 0.5


def _cpu_model():
    try:
        with open('/proc/cpuinfo') as handle:
            for line in handle:
                if line.startswith('model name'):
                    return line.split(':', 1)[1].strip()
    except OSError:
        pass
    import platform
    return platform.processor() or 'unknown'


def _load():
    try:
        return tuple(round(v, 2) for v in os.getloadavg())
    except OSError:
        return None


def _simulated_bags(folder, n):
    """Write n simulated reach bags; return their manifest rows (dicts) and true weights."""
    from ocr_nodes.cli import main
    lines = []
    for k in range(n):
        wp, wv = WEIGHTS[k % len(WEIGHTS)]
        target = TARGETS[k % len(TARGETS)]
        bag = os.path.join(folder, f'reach{k:03d}')
        with contextlib.redirect_stdout(io.StringIO()):
            status = main(['simulate', 'reach', '--log-wp', str(wp), '--log-wv', str(wv),
                           '--target', *map(str, target), '--bag', bag,
                           '--hold', str(HOLD_S)])
        if status != 0:
            raise RuntimeError(f'ocr simulate failed for {wp}, {wv}')
        lines.append({'bag': bag, 'target': target, 'truth': (wp, wv)})
    return lines


def _manifest(folder, bags):
    path = os.path.join(folder, 'manifest.csv')
    with open(path, 'w') as handle:
        handle.write('bag,action,target_x,target_y,target_z,label\n')
        for b in bags:
            x, y, z = b['target']
            handle.write(f'{b["bag"]},reach,{x},{y},{z},bench\n')
    return path


def _serial_ocr_fit(bags):
    """Seconds for a loop of `ocr fit` processes over the bags."""
    exe = shutil.which('ocr') or os.path.join(os.path.dirname(sys.executable), 'ocr')
    t0 = time.perf_counter()
    for b in bags:
        proc = subprocess.run(
            [exe, 'fit', b['bag'], '--action', 'reach', '--target', *map(str, b['target']),
             '--json'], capture_output=True, text=True, timeout=120)
        if proc.returncode not in (0, 1):   # 1: a fit that failed honestly, still a fit
            raise RuntimeError(f'ocr fit failed: {proc.stderr.strip()}')
    return time.perf_counter() - t0


def _rows(path):
    from ocr_nodes.core.batch import manifest, results
    from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD
    rows, _ = manifest.read_manifest(path)
    return results.assign_keys(rows, DEFAULT_METHOD, False)


def _engine_run(engine, rows):
    """(start-up s, run s, results) of an engine over the rows."""
    t0 = time.perf_counter()
    with engine:
        t1 = time.perf_counter()
        out = {row['row']: res for row, res in engine.run(rows)}
        t2 = time.perf_counter()
    return t1 - t0, t2 - t1, out


def run_benchmark(args):
    """
    Run the batch benchmark and print its table.

    Parameters
    ----------
    args : argparse.Namespace
        ``quick``: 24 bags and 3 `ocr fit` processes instead of 72 and 6.

    Returns
    -------
    dict
        CPU model, cores, load before/after, bags, and per engine: seconds, bags/s; the
        ratios against the targets; the largest weight difference between the engines.

    """
    from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD
    from ocr_nodes.engine.cluster import DaskEngine, local_core_count, SerialEngine
    quick = bool(getattr(args, 'quick', False))
    n_bags, n_serial = (24, 3) if quick else (72, 6)
    load_before = _load()
    folder = tempfile.mkdtemp(prefix='ocr-bench-fit-batch-')
    try:
        bags = _simulated_bags(folder, n_bags)
        rows = _rows(_manifest(folder, bags))
        figures = {'cpu': _cpu_model(), 'cores': local_core_count(),
                   'load_before': load_before, 'bags': n_bags, 'method': DEFAULT_METHOD}
        print(f'fit-batch benchmark: {n_bags} simulated reach bags (30 Hz), method '
              f'{DEFAULT_METHOD}; CPU {figures["cpu"]}, {figures["cores"]} cores, load '
              f'average {load_before}')
        serial_s = _serial_ocr_fit(bags[:n_serial])
        loop_rate = n_serial / serial_s
        figures['ocr_fit_loop'] = {'bags': n_serial, 's': serial_s, 'bags_per_s': loop_rate}
        _, run_s, serial_out = _engine_run(SerialEngine({'reach'}, DEFAULT_METHOD), rows)
        figures['in_process'] = {'s': run_s, 'bags_per_s': n_bags / run_s}
        engines = {}
        for workers in (1, 2):
            start_s, run_s, out = _engine_run(
                DaskEngine(workers=workers, actions={'reach'}, method=DEFAULT_METHOD), rows)
            engines[workers] = out
            figures[f'dask_{workers}'] = {
                'startup_s': start_s, 'run_s': run_s, 'steady_bags_per_s': n_bags / run_s,
                'end_to_end_bags_per_s': n_bags / (start_s + run_s)}
        figures['load_after'] = _load()
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    diffs = []
    ok = 0
    for k, res in serial_out.items():
        for other in engines.values():
            a, b = res[0], other[k][0]
            if a['success'] and b['success']:
                diffs.append(max(abs(a['log10_wp'] - b['log10_wp']),
                                 abs(a['log10_wv'] - b['log10_wv'])))
        ok += int(res[0]['success'])
    figures['max_weight_difference'] = float(max(diffs)) if diffs else None
    figures['successful_fits'] = ok
    d1, d2 = figures['dask_1'], figures['dask_2']
    figures['scaling_1_to_2'] = d2['steady_bags_per_s'] / d1['steady_bags_per_s']
    figures['speedup_vs_ocr_fit_loop'] = d2['end_to_end_bags_per_s'] / loop_rate
    figures['steady_speedup_vs_ocr_fit_loop'] = d2['steady_bags_per_s'] / loop_rate
    print(f'{"engine":>34} | {"start-up s":>10} {"fits s":>8} | {"steady bags/s":>13} '
          f'{"end-to-end bags/s":>17}')
    print(f'{"serial loop of `ocr fit` (%d)" % n_serial:>34} | {"":>10} {serial_s:8.2f} | '
          f'{"":>13} {loop_rate:17.2f}')
    print(f'{"this process, one after another":>34} | {"":>10} '
          f'{figures["in_process"]["s"]:8.2f} | {figures["in_process"]["bags_per_s"]:13.2f} '
          f'{"":>17}')
    for workers in (1, 2):
        d = figures[f'dask_{workers}']
        print(f'{"Dask LocalCluster, %d worker(s)" % workers:>34} | {d["startup_s"]:10.2f} '
              f'{d["run_s"]:8.2f} | {d["steady_bags_per_s"]:13.2f} '
              f'{d["end_to_end_bags_per_s"]:17.2f}')
    print(f'1 -> 2 workers (steady): {figures["scaling_1_to_2"]:.2f}x (target >= 1.7x); '
          f'2 workers over the `ocr fit` loop: {figures["speedup_vs_ocr_fit_loop"]:.1f}x end '
          f'to end, {figures["steady_speedup_vs_ocr_fit_loop"]:.1f}x steady (target >= 10x)')
    print(f'{ok}/{n_bags} fits successful; largest difference of the weights between the '
          f'engines: {figures["max_weight_difference"]:.2g} (log10); load average after '
          f'{figures["load_after"]}')
    return {k: (v if not isinstance(v, np.floating) else float(v)) for k, v in figures.items()}
