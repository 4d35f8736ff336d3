"""
Simulate a person switching between the reaching primitives and write demo skeleton bags.

The person (height/mass different from the recognizer's defaults) follows the
receding-horizon optimal control of eqs. (4.3)-(4.4) with the library's primitives, holding
each mode for a random dwell time; the motion is sampled at each requested frame rate (7 fps
like the thesis's tele-immersion data, and 30 fps), passed through a tracker model (per-joint
noise, a few lost hands and outliers, a world frame rotated and shifted from the body frame)
and written as a Skeleton3D bag with a ground-truth ModeLabel topic:
OUT/demo_reach_<rate>hz/.
"""
import json
import os
import shutil
import sys
import time


def add_arguments(parser):
    """Declare the command line of ``ocr make-demo-bags``."""
    parser.add_argument('--out', default='bags', help='output directory (default: bags)')
    parser.add_argument('--primitives', default=None,
                        help='primitive library YAML (default: config/primitives.yaml)')
    parser.add_argument('--duration', type=float, default=30.0, help='length in s (default 30)')
    parser.add_argument('--rates', type=float, nargs='+', default=[30.0, 7.0],
                        help='frame rates in Hz (default: 30 7)')
    parser.add_argument('--seed', type=int, default=7, help='random seed (default 7)')
    parser.add_argument('--height', type=float, default=1.82, help='person height (m)')
    parser.add_argument('--mass', type=float, default=80.0, help='person mass (kg)')
    parser.add_argument('--noise', type=float, default=0.015,
                        help='tracker noise per joint and axis (m, default 0.015)')
    parser.add_argument('--control-rate', type=float, default=30.0,
                        help="the person's re-planning rate (Hz, default 30)")
    parser.add_argument('--storage', choices=('sqlite3', 'mcap'), default='sqlite3')
    parser.add_argument('--prefix', default='demo_reach', help='bag name prefix')
    parser.add_argument('--force', action='store_true', help='replace existing bags')
    parser.add_argument('--json', action='store_true', help='print a JSON summary')


def run(args):
    """Run ``ocr make-demo-bags``; returns the exit status."""
    import numpy as np

    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.recognition.primitives import load_library, PrimitiveLibraryError
    from ocr_nodes.core.sim.demo_data import (PersonConfig, sample_stream, simulate_person,
                                              write_stream_bag)
    from ocr_nodes.core.sim.tracker import TrackerConfig
    try:
        library = load_library(args.primitives)
    except PrimitiveLibraryError as exc:
        print('ocr make-demo-bags: %s' % exc, file=sys.stderr)
        return 2
    if library.arm != '3d':
        print('ocr make-demo-bags: only 3d-arm libraries are simulated', file=sys.stderr)
        return 2
    paths = [os.path.join(args.out, '%s_%dhz' % (args.prefix, round(rate)))
             for rate in args.rates]
    existing = [p for p in paths if os.path.exists(p)]
    if existing and not args.force:
        print('ocr make-demo-bags: %s exists (use --force to replace)' % ', '.join(existing),
              file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    person = PersonConfig(height_m=args.height, mass_kg=args.mass, duration_s=args.duration,
                          control_rate_hz=args.control_rate)
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, action=library.primitives[0].action, M=person.horizon_points)
    start = time.perf_counter()
    motion = simulate_person(library, person, rng, ocp=ocp)
    sim_s = time.perf_counter() - start
    summary = {'library': library.name, 'person': {'height_m': person.height_m,
                                                   'mass_kg': person.mass_kg},
               'duration_s': person.duration_s, 'seed': args.seed,
               'control_steps': int(motion.control_times.size),
               'failed_plans': int(np.count_nonzero(~motion.success)),
               'simulation_s': round(sim_s, 2), 'bags': []}
    os.makedirs(args.out, exist_ok=True)
    for rate, path in zip(args.rates, paths):
        tracker = TrackerConfig(rate_hz=float(rate), noise_std_m=float(args.noise))
        stream = sample_stream(motion, ocp, arm, tracker, rng)
        if os.path.exists(path):
            shutil.rmtree(path)
        write_stream_bag(path, stream, storage=args.storage)
        size = sum(os.path.getsize(os.path.join(d, f)) for d, _, files in os.walk(path)
                   for f in files)
        switches = int(np.count_nonzero(np.array(stream.labels[1:])
                                        != np.array(stream.labels[:-1])))
        summary['bags'].append({'path': path, 'rate_hz': float(rate),
                                'frames': int(stream.times.size), 'switches': switches,
                                'dropped_hand_frames': int(stream.dropped.sum()),
                                'outlier_frames': int(stream.outlier.sum()),
                                'bytes': int(size)})
    if args.json:
        json.dump(summary, sys.stdout)
        sys.stdout.write('\n')
    else:
        print('simulated %.0f s (%d plans, %d failed) in %.1f s'
              % (person.duration_s, summary['control_steps'], summary['failed_plans'], sim_s))
        for bag in summary['bags']:
            print('%s: %d frames at %g Hz, %d switches, %d lost hands, %d outliers, %.0f kB'
                  % (bag['path'], bag['frames'], bag['rate_hz'], bag['switches'],
                     bag['dropped_hand_frames'], bag['outlier_frames'], bag['bytes'] / 1e3))
    return 0
