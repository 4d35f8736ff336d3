"""
Run the benchmarks: forward solver, inverse fit, recognizer (figures and ratios).

Each prints a table with a baseline measured in the same run; ``--json`` prints the figures
as one JSON object instead (``all``: one object per benchmark).
"""
import importlib
import json

BENCHMARKS = ('forward', 'ioc', 'recognizer')


def add_arguments(parser):
    """Add the bench options."""
    parser.add_argument('which', choices=BENCHMARKS + ('all',))
    parser.add_argument('--json', action='store_true', help='print figures as JSON')
    parser.add_argument('--quick', action='store_true', help='fewer repetitions')
    parser.add_argument('--particles', type=int, nargs='*', default=None,
                        help='recognizer: particle counts')
    parser.add_argument('--rate', type=float, default=30.0, help='recognizer: frame rate, Hz')
    parser.add_argument('--modes', type=int, default=4, help='recognizer: number of modes')
    parser.add_argument('--seed', type=int, default=0)


def run(args):
    """Run the chosen benchmark(s)."""
    names = BENCHMARKS if args.which == 'all' else (args.which,)
    results = {}
    for name in names:
        module = importlib.import_module(f'ocr_nodes.bench.{name}')
        results[name] = module.run_benchmark(args)
    if args.json:
        print(json.dumps(results if args.which == 'all' else results[args.which],
                         indent=2, default=float))
    return 0
