"""
The recognizer's observation and process noise by maximum likelihood on recorded bags.

Runs ``ocr recognize``'s filter over every BAG for each combination of the candidate
settings (--obs-std, --process-std-q, --process-std-qd; Sigma_n and Sigma_w of eqs.
(4.6)-(4.7); --mean-dwell-steps, tau of the switching chain (4.2); --likelihood, the form
of p(y | x)) with the same seed, and
ranks them by the total log p(y_1:T), the sum of the
filter's per-frame log p(y_k | y_1:k-1) (rejected frames scored at the outlier floor;
ocr_nodes.core.recognition.tuning). Prints the table and the recognizer.yaml lines of the
best setting. The subject is the median of the tracks' heights (from the tracked arm)
unless --height is given. No labels are needed.

Example: ocr fit-noise bags/demo_reach_30hz --particles 300 --obs-std 0.01 0.015 0.025 0.04
"""
import json
import sys


def add_arguments(parser):
    """Declare the options of ``ocr fit-noise``."""
    from ocr_nodes.core.recognition.filter import LIKELIHOODS
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    defaults = RecognizerConfig()
    parser.add_argument('bags', nargs='+', help='bags with a Skeleton3D stream')
    parser.add_argument('--primitives', default=None, help='primitive library YAML')
    parser.add_argument('--particles', type=int, default=300,
                        help='particles of each run (default %(default)s: the ranking, not '
                             'the recognition, needs them)')
    parser.add_argument('--seed', type=int, default=0, help='seed of every run (default 0)')
    parser.add_argument('--obs-std', type=float, nargs='+', default=[defaults.obs_std_m],
                        help="candidates of obs_std, m (default: the recognizer's)")
    parser.add_argument('--process-std-q', type=float, nargs='+',
                        default=[defaults.process_std_q],
                        help='candidates of process_std_q, rad/sqrt(s)')
    parser.add_argument('--process-std-qd', type=float, nargs='+',
                        default=[defaults.process_std_qd],
                        help='candidates of process_std_qd, rad/s/sqrt(s)')
    parser.add_argument('--mean-dwell-steps', type=float, nargs='+', default=None,
                        help="candidates of tau (> 1, steps of the library's step_rate_hz; "
                             "default: the library's, not varied)")
    parser.add_argument('--likelihood', nargs='+', choices=LIKELIHOODS,
                        default=[defaults.likelihood],
                        help="candidates of the likelihood's form (default: the recognizer's)")
    parser.add_argument('--height', type=float, default=None,
                        help='subject height, m (default: the median of the tracks)')
    parser.add_argument('--json', action='store_true', help='print the ranking as JSON')


def run(args):
    """Run ``ocr fit-noise``; return the exit status."""
    from dataclasses import replace

    import numpy as np
    from ocr_nodes.core.files.bags import BagError, read_skeleton_bag
    from ocr_nodes.core.recognition.offline import track_observations
    from ocr_nodes.core.recognition.primitives import load_library, PrimitiveLibraryError
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    from ocr_nodes.core.recognition.tuning import noise_grid_search
    if args.particles < 1:
        print('ocr fit-noise: --particles must be >= 1', file=sys.stderr)
        return 2
    grid = {'obs_std_m': args.obs_std, 'process_std_q': args.process_std_q,
            'process_std_qd': args.process_std_qd, 'likelihood': args.likelihood}
    if args.mean_dwell_steps:
        grid['mean_dwell_steps'] = args.mean_dwell_steps
    try:
        library = load_library(args.primitives)
        observations = [track_observations(read_skeleton_bag(bag)) for bag in args.bags]
        heights = [o.height_m for o in observations if np.isfinite(o.height_m)]
        height = args.height or (round(float(np.median(heights)), 3) if heights else None)
        config = replace(RecognizerConfig(n_particles=args.particles), height_m=height)
        rows = noise_grid_search([(o.times, o.hand) for o in observations], library, grid,
                                 config=config, seed=args.seed)
    except (BagError, PrimitiveLibraryError, ValueError) as exc:
        print(f'ocr fit-noise: {exc}', file=sys.stderr)
        return 2
    best = rows[0]
    if args.json:
        print(json.dumps({'rows': rows, 'best': best, 'height_m': height}, indent=2))
        return 0
    tau = library.mean_dwell_steps
    header = ('obs_std', 'process_std_q', 'process_std_qd', 'tau', 'likelihood',
              'log p(y_1:T)', 'per frame', 'frames', 'rejected')
    print('%10s %14s %15s %6s %10s %14s %12s %8s %9s' % header)
    for r in rows:
        print('%10.4g %14.4g %15.4g %6.3g %10s %14.1f %12.3f %8d %9d' % (
            r['obs_std_m'], r['process_std_q'], r['process_std_qd'],
            r.get('mean_dwell_steps', tau), r['likelihood'], r['log_likelihood'],
            r['per_frame'], r['frames'], r['rejected']))
    print('best (recognizer.yaml): obs_std: %g, process_std_q: %g, process_std_qd: %g, '
          'mean_dwell_steps: %g, likelihood: %s (subject H = %s m, %d particles, seed %d)'
          % (best['obs_std_m'], best['process_std_q'], best['process_std_qd'],
             best.get('mean_dwell_steps', tau), best['likelihood'], height, args.particles,
             args.seed))
    return 0
