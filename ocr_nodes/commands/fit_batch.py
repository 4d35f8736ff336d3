"""
Fit the cost weights of many bags on Dask (a local cluster by default): one results table.

MANIFEST is a CSV (or YAML) file with one row per bag: bag, action, target_x, target_y,
target_z, and optionally topic, body_id, height, mass, start, end, subject, label (empty =
the default; relative bag paths are relative to the manifest). RESULTS gets one row per
fitted movement: the manifest's columns, row, bag_path, input_key, then method, movement,
success, error, message, log10_wp, log10_wv, cluster, tf, segment_start, segment_end,
frames, the residuals of eqs. (3.3)-(3.6), condition_number, wp_identifiable,
wv_identifiable, model_height, model_mass and fit_ms; CSV, or Parquet by the extension.

Without --scheduler an embedded Dask LocalCluster runs one worker process per core (one
thread each); with --scheduler tcp://host:8786 the rows go to an existing cluster (`dask
scheduler`, `dask worker tcp://host:8786 --nthreads 1` on each machine; every worker needs
ocr_nodes installed and the bags under the same paths). --workers 0 fits in this process.

Nothing is lost: a bad row or bag is a row with success false, its error kind (input, bag,
fit, internal, engine) and message. Running the same command again skips the rows already
in RESULTS with the same inputs (engine failures are retried); Ctrl-C leaves RESULTS whole
and sorted. A progress line goes to stderr; at the end a summary per action, subject and
label (median and IQR of the weights, clusters) is printed and the estimates are drawn over
the cluster map (PNG, thesis Figs. 3.14-3.18). The exit status is 0 when every row has its
result (failed fits included), 1 when the engine failed, 2 for a bad manifest or RESULTS
path, 130 when interrupted.

Example: ocr fit-batch study/manifest.csv --out study/results.csv
"""
import os
import pathlib
import signal
import sys

from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD, METHODS


def _workers(text):
    import argparse
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'{text!r} is not a whole number') from None
    if value < 0:
        raise argparse.ArgumentTypeError('--workers must be >= 0')
    return value


def add_arguments(parser):
    """Declare the options of ``ocr fit-batch``."""
    parser.add_argument('manifest', help='CSV or YAML manifest, one row per bag')
    parser.add_argument('--out', required=True, metavar='RESULTS',
                        help='results table: .csv or .parquet (resumed when it exists)')
    parser.add_argument('--scheduler', default=None, metavar='ADDRESS',
                        help='Dask scheduler of an existing cluster, e.g. tcp://host:8786 '
                             '(default: an embedded LocalCluster)')
    parser.add_argument('--workers', type=_workers, default=None, metavar='N',
                        help='LocalCluster worker processes (default: one per core; 0: fit '
                             'in this process); with --scheduler: wait for N workers')
    parser.add_argument('--all-movements', action='store_true',
                        help='one result row per movement of each window (today the '
                             'window is one movement)')
    parser.add_argument('--method', choices=METHODS, default=DEFAULT_METHOD,
                        help=f'estimator (default {DEFAULT_METHOD})')
    parser.add_argument('--plot', default=None, metavar='PNG',
                        help='estimates over the cluster map (default: beside RESULTS, '
                             '<name>_on_cluster_map.png; "none": no plot)')


def _raise_interrupt(signum, frame):
    raise KeyboardInterrupt


def _report_problems(rows, stream, limit=10):
    bad = [r for r in rows if r.get('problem')]
    if not bad:
        return
    print(f'fit-batch: {len(bad)} manifest row(s) cannot be fitted (recorded as failures):',
          file=stream)
    for r in bad[:limit]:
        print(f'  row {r["row"]}: {r["problem"]}', file=stream)
    if len(bad) > limit:
        print(f'  ... and {len(bad) - limit} more (see the message column)', file=stream)


def run(args):
    """Run ``ocr fit-batch``; return the exit status."""
    from ocr_nodes.core.batch import manifest, results, summary
    from ocr_nodes.core.ioc import batch
    from ocr_nodes.engine.cluster import DaskEngine, EngineError, SerialEngine
    from ocr_nodes.engine.progress import Progress
    err = sys.stderr
    try:
        results.results_format(args.out)
        rows, extra = manifest.read_manifest(args.manifest)
        existing = results.read_results(args.out)
    except (manifest.ManifestError, results.ResultsError) as exc:
        print(f'ocr fit-batch: {exc}', file=err)
        return 2
    results.assign_keys(rows, args.method, args.all_movements)
    for row in rows:
        row['problem'] = batch.check_row(row)
    todo, kept, stale = results.plan_resume(rows, existing)
    columns = results.result_columns(extra)
    known = {name for name, _ in columns}
    old_extra = [k for r in existing for k in r if k not in known]
    columns += tuple((k, str) for k in dict.fromkeys(old_extra))
    current = {r['input_key'] for r in rows}
    print(f'fit-batch: {len(rows)} manifest rows, {len(rows) - len(todo)} already in '
          f'{args.out} (skipped), {len(todo)} to fit', file=err)
    if stale:
        print(f'fit-batch: {len(stale)} result rows of {args.out} match no row of this '
              'manifest; kept at the end of the file', file=err)
    _report_problems(todo, err)
    fit_rows = [r for r in todo if not r['problem']]
    status = 0
    previous = signal.signal(signal.SIGTERM, _raise_interrupt)
    progress = Progress(len(todo), stream=err)
    writer = results.ResultsWriter(args.out, columns, kept + stale, current)
    try:
        bad = [batch.failure(r, r['problem'], 'input') for r in todo if r['problem']]
        writer.add(bad)
        progress.update(len(bad), len(bad), draw=False)
        if fit_rows:
            actions = {r['action'] for r in fit_rows}
            if args.workers == 0 and not args.scheduler:
                engine = SerialEngine(actions, args.method)
            else:
                engine = DaskEngine(args.scheduler, args.workers, actions, args.method)
            with engine:
                print(f'fit-batch: engine: {engine.description}', file=err)
                progress.restart_clock()
                for _, out in engine.run(fit_rows, args.all_movements):
                    writer.add(out)
                    progress.update(1, int(not all(r['success'] for r in out)))
        if todo:
            progress.finish()
    except KeyboardInterrupt:
        progress.finish()
        status = 130
    except EngineError as exc:
        progress.finish()
        print(f'ocr fit-batch: {exc}', file=err)
        status = 1
    finally:
        writer.close()
        signal.signal(signal.SIGTERM, previous)
    ours = [r for r in writer.rows if r.get('input_key') in current]
    n_done = len({r['input_key'] for r in ours})
    failed = sum(1 for r in ours if not r.get('success'))
    print(f'fit-batch: {args.out}: {len(ours)} result rows for {n_done} of {len(rows)} '
          f'manifest rows, {failed} failed', file=err)
    if status == 130:
        print('fit-batch: interrupted; run the same command again to fit the rest', file=err)
        return status
    _summary(args, ours, summary)
    return status


def _summary(args, rows, summary):
    """Print the summary table and draw the estimates over the cluster map."""
    if not rows:
        return
    print(summary.format_summary(summary.summarize(rows)))
    plot = args.plot
    if plot is None:
        out = pathlib.Path(args.out)
        plot = str(out.with_name(out.stem + '_on_cluster_map.png'))
    if plot.lower() != 'none':
        os.makedirs(os.path.dirname(os.path.abspath(plot)), exist_ok=True)
        drawn = summary.plot_summary(rows, plot)
        print(f'fit-batch: {drawn} estimates drawn over the cluster map: {plot}',
              file=sys.stderr)
