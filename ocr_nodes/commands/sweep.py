"""
Sweep the cost weights (log10 w_p x log10 w_v), cluster the optimal trajectories (K-means).

Thesis sec. 2.2.3 (reaching, Figs. 2.6-2.7) and sec. 2.3 (punching, Fig. 2.14). Solves the
forward optimal control problem on every grid cell for every subject (all combinations of
--heights and --masses; the first combination is the subject of the cluster map), in
--jobs worker processes, appending each cell to a JSON-lines cache in --out (rerun with
--resume to skip the cells already solved), then clusters the trajectories and writes the
cluster map (JSON) and, with --plot, a PNG.

Example: ocr sweep reach --jobs 2 --out out/sweep --map config/cluster_map_reach.json
         --plot config/cluster_map_reach.png --resume
"""
import json
import os
import sys

import numpy as np
from ocr_nodes.core.ocp import THESIS_GRID_POINTS

DEFAULTS = {
    'reach': {'log_wp': (0.0, 4.0, 0.5), 'log_wv': (0.0, 3.0, 0.5), 'k': '6'},
    'punch': {'log_wp': (0.0, 6.0, 0.5), 'log_wv': (-1.0, 6.0, 0.5), 'k': 'auto'},
}


def add_arguments(parser):
    """Declare the options of ``ocr sweep``."""
    parser.add_argument('action', choices=sorted(DEFAULTS),
                        help='reach: eq. (2.7) on the 3D arm; punch: eq. (2.8), planar arm')
    parser.add_argument('--log-wp', nargs=3, type=float, metavar=('A', 'B', 'STEP'),
                        help='log10 w_p axis from A to B (inclusive) in steps of STEP '
                             '(default reach 0 4 0.5, punch 0 6 0.5)')
    parser.add_argument('--log-wv', nargs=3, type=float, metavar=('A', 'B', 'STEP'),
                        help='log10 w_v axis (default reach 0 3 0.5, punch -1 6 0.5)')
    parser.add_argument('--heights', nargs='+', type=float, default=[1.75, 1.60],
                        help='body heights in m (default 1.75 1.60)')
    parser.add_argument('--masses', nargs='+', type=float, default=[70.0, 85.0],
                        help='body masses in kg (default 70 85)')
    parser.add_argument('--jobs', type=int, default=1, help='worker processes (default 1)')
    parser.add_argument('--out', default=os.path.join('out', 'sweep'),
                        help='directory of the cache and outputs (default out/sweep)')
    parser.add_argument('--resume', action='store_true',
                        help='reuse the cells already in the cache (otherwise the cache is '
                             'moved to .bak and everything is solved again)')
    parser.add_argument('--passes', type=int, default=3,
                        help='passes in all: cold solves, then continuation passes that '
                             're-solve each cell from the solutions of its neighbours and keep '
                             'the cheapest (default 3)')
    parser.add_argument('--k', default=None,
                        help="number of clusters, or 'auto' = fewest clusters whose "
                             'within-cluster variance is below 5%% (default reach 6, punch '
                             'auto)')
    parser.add_argument('--k-max', type=int, default=10,
                        help='largest k of the variance curve (default 10)')
    parser.add_argument('--points', type=int, default=THESIS_GRID_POINTS,
                        help='time grid points M of the transcription (default %(default)s)')
    parser.add_argument('--samples', type=int, default=25,
                        help='normalised-time samples of the hand path per feature vector')
    parser.add_argument('--duration-weight', type=float, default=1.0,
                        help='weight of the duration tf in the features, 1/s (default 1)')
    parser.add_argument('--map', default=None,
                        help='cluster map JSON to write (default OUT/cluster_map_ACTION.json)')
    parser.add_argument('--plot', default=None, help='PNG of the cluster map to write')
    parser.add_argument('--solver-tag', default='',
                        help='solver version of the cache to use (default: the current '
                             'sources); lets a cache made by an earlier solver be '
                             're-clustered and plotted without solving again')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    parser.add_argument('--json', action='store_true', help='print the summary as JSON')


def _command_line(args, log_wp, log_wv):
    """Equivalent command line of a run (for the provenance of a shipped map)."""
    def axis(values):
        step = values[1] - values[0] if len(values) > 1 else 1.0
        return f'{values[0]:g} {values[-1]:g} {step:g}'

    return (f'ocr sweep {args.action} --log-wp {axis(log_wp)} --log-wv {axis(log_wv)} '
            f'--heights {" ".join(f"{h:g}" for h in args.heights)} '
            f'--masses {" ".join(f"{m:g}" for m in args.masses)} '
            f'--k {args.k or DEFAULTS[args.action]["k"]} --points {args.points} '
            f'--samples {args.samples} --duration-weight {args.duration_weight:g} '
            f'--passes {args.passes}')


def run(args):
    """Run the sweep, cluster it and write the map (and plot); returns the exit code."""
    from ocr_nodes.core.ocp import clusters, sweep

    defaults = DEFAULTS[args.action]
    log_wp = sweep.grid_axis(*(args.log_wp or defaults['log_wp']))
    log_wv = sweep.grid_axis(*(args.log_wv or defaults['log_wv']))
    subjects = tuple((float(h), float(m)) for h in args.heights for m in args.masses)
    start, target = sweep.default_problem(args.action)
    spec = sweep.SweepSpec(action=args.action, log_wp=log_wp, log_wv=log_wv,
                           subjects=subjects, start=start, target=target,
                           n_points=args.points, solver_tag=args.solver_tag)
    os.makedirs(args.out, exist_ok=True)
    cache = os.path.join(args.out, f'{args.action}_{spec.fingerprint}.jsonl')
    progress = None if args.quiet else sys.stderr
    result = sweep.run_sweep(spec, cache, jobs=args.jobs, resume=args.resume,
                             progress=progress, passes=args.passes)
    records = result.records
    n_failed = sum(1 for r in records if not r['success'])
    k_arg = args.k or defaults['k']
    k_fixed = None if k_arg == 'auto' else int(k_arg)
    try:
        clustering = clusters.cluster_sweep(result, spec, k=k_fixed, k_max=args.k_max,
                                            n_samples=args.samples,
                                            duration_weight=args.duration_weight)
    except ValueError as exc:
        print(f'ocr sweep: cannot cluster: {exc} (cache kept in {cache})', file=sys.stderr)
        return 1
    solve_ms = np.array([r['solve_ms'] for r in records], dtype=float)
    summary = {
        'action': args.action,
        'cells': len(records),
        'grid': [len(log_wp), len(log_wv)],
        'subjects': len(subjects),
        'solved_now': result.solved,
        'reused_from_cache': result.reused,
        'failed': n_failed,
        'jobs': result.jobs,
        'wall_s': round(result.wall_s, 2),
        'solver_cpu_s': round(result.cpu_s, 1),
        'passes_run': 1 + max(r.get('pass', 0) for r in records),
        'improved_by_continuation': sum(1 for r in records if r.get('warm_from')),
        'solve_ms_median': float(np.median(solve_ms)),
        'solve_ms_max': float(np.max(solve_ms)),
        'k': clustering.k,
        'variance_curve': [round(v, 4) for v in clustering.variance_curve],
        'subject_agreement': clustering.subject_agreement,
        'cache': cache,
    }
    cmap = clusters.cluster_map(spec, clustering, n_samples=args.samples,
                                duration_weight=args.duration_weight,
                                extra={'sweep': {k: summary[k] for k in (
                                    'cells', 'subjects', 'failed', 'solve_ms_median',
                                    'solver_cpu_s', 'passes_run')},
                                       'command': _command_line(args, log_wp, log_wv)})
    map_path = args.map or os.path.join(args.out, f'cluster_map_{args.action}.json')
    clusters.write_cluster_map(map_path, cmap)
    summary['map'] = map_path
    if args.plot:
        per_subject = len(log_wp) * len(log_wv)
        clusters.plot_cluster_map(cmap, args.plot, records=records[:per_subject])
        summary['plot'] = args.plot
    if args.json:
        print(json.dumps(summary, indent=1))
    else:
        for key, value in summary.items():
            print(f'{key:>18}: {value}')
        print('cluster map (rows log10 w_p, columns log10 w_v):')
        print('        ' + ' '.join(f'{b:5.2f}' for b in log_wv))
        for a, row in zip(log_wp, cmap['labels']):
            print(f'{a:6.2f}  ' + ' '.join(f'{lab:5d}' for lab in row))
    return 0
