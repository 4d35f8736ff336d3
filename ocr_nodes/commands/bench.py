"""
Run the benchmarks: forward solver, inverse fit, recognizer (figures and ratios), soak, batch.

Each prints a table with a baseline measured in the same run; ``--json`` prints the figures
as one JSON object instead (``all``: one object per benchmark; ``all`` leaves out the
10-minute ``soak``, which runs the nodes on a live 2-body stream, ``fit-batch``, which
starts Dask clusters and a loop of ``ocr fit`` processes, and ``scaling``, the real-time
table by particles, bodies and frame rate).
"""
import importlib
import json

from ocr_nodes.commands.recognize import _number, _TierNames

BENCHMARKS = ('forward', 'ioc', 'recognizer')
EXTRA = ('soak', 'fit-batch', 'scaling')


def add_arguments(parser):
    """Add the bench options (the recognizer's defaults: ``RecognizerConfig``'s)."""
    from ocr_nodes.core.ocp.cubic import PATH_FAMILIES
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    from ocr_nodes.core.recognition.transition import TIER_NAMES
    parser.add_argument('which', choices=BENCHMARKS + EXTRA + ('all',))
    parser.add_argument('--json', action='store_true', help='print figures as JSON')
    parser.add_argument('--quick', action='store_true',
                        help='fewer repetitions (fit-batch: 24 bags, not 72)')
    parser.add_argument('--particles', type=int, nargs='*', default=None,
                        help='recognizer: particle counts')
    parser.add_argument('--rate', type=float, default=30.0, help='recognizer: frame rate, Hz')
    parser.add_argument('--modes', type=int, default=4, help='recognizer: number of modes')
    parser.add_argument('--seed', type=int, default=0)
    parser.add_argument('--real', default=None, metavar='DIR',
                        help='ioc: folder of real reach clips (default: shared/data/mocap/'
                             'smartbody beside the checkout, when it is there)')
    parser.add_argument('--solver-tiers', nargs='+', choices=TIER_NAMES, action=_TierNames,
                        default=None, metavar='TIER',
                        help='recognizer: solver tiers of the fast filter, exact last '
                             '(default: %s)' % ' '.join(RecognizerConfig.solver_tiers))
    parser.add_argument('--chord-steps', type=_number(int, at_least=2), default=None,
                        help='recognizer: gradient evaluations per chord solve '
                             '(default %d)' % RecognizerConfig.chord_steps)
    parser.add_argument('--solver-threads', type=_number(int, at_least=1), default=None,
                        help='recognizer: threads of the chord solves of the fast filter '
                             '(default %d; wall time of one body, not CPU time)'
                        % RecognizerConfig.solver_threads)
    parser.add_argument('--plan-path', choices=PATH_FAMILIES, default=None,
                        help='recognizer: family of the plans (default %s)'
                        % RecognizerConfig.plan_path)
    parser.add_argument('--velocity-window', type=_number(float, at_least=0.0), default=None,
                        metavar='S', help="recognizer: observe the hand's velocity over S "
                        'seconds (default %g)' % RecognizerConfig.velocity_window_s)
    parser.add_argument('--duration', type=float, default=None,
                        help='soak: seconds of stream (default 600; 60 with --quick)')
    parser.add_argument('--sample-s', type=float, default=None,
                        help='soak: seconds between RSS samples (default 10)')
    parser.add_argument('--bodies', type=_number(int, at_least=1), default=2,
                        help='soak: number of bodies in the stream (default 2)')
    parser.add_argument('--per-body', action='store_true',
                        help='soak: one recognizer process per body (namespaced)')
    parser.add_argument('--rates', type=float, nargs='+', default=None,
                        help='scaling: frame rates, Hz (default 7 30 120)')
    parser.add_argument('--bodies-list', type=int, nargs='+', default=None,
                        help='scaling: numbers of bodies (default 1 2 4 8)')


def run(args):
    """Run the chosen benchmark(s)."""
    names = BENCHMARKS if args.which == 'all' else (args.which,)
    results = {}
    for name in names:
        module = importlib.import_module(f'ocr_nodes.bench.{name.replace("-", "_")}')
        results[name] = module.run_benchmark(args)
    if args.json:
        print(json.dumps(results if args.which == 'all' else results[args.which],
                         indent=2, default=float))
    return 0
