"""
Fit the cost weights (w_p, w_v) of the movements recorded in a bag (inverse optimal control).

Reads a Skeleton3D stream (ocr_nodes.core.files.bags), takes the window [--start, --end]
(seconds from the bag start; both 0 = the whole bag), puts the arm into the body frame at
the shoulder, finds the movements on the hand speed (thesis sec. 3.3.2, Fig. 3.5) and fits
the outward movement that ends nearest the target (--movement picks another, --movement
window the whole window, --all-movements every one): joint angles (3D arm of appendix A for
reach; for punch the planar arm of appendix B in the vertical plane of the punch), smoothing,
torques by inverse dynamics, the weights of eq. (3.11) (reach) or eq. (3.12) (punch),
thesis ch. 3. The target is given in the body frame (x forward, y left, z up, metres from
the shoulder; for punch x z or x y z). Without --height the subject's height is the one
whose arm is as long as the tracked one.

Methods: ml (default; the forward-optimal trajectory that best fits the tracked arm),
cubic (linear stationarity conditions of the forward solver's cubic family; exact on its
data, fastest), kkt (the thesis's discrete KKT least squares, eqs. (3.4)-(3.10)).

With --json one JSON object is printed (log10_wp, log10_wv, success, message, segment,
movements, subject, warnings, residuals, cluster, identifiability, ml convergence, fit_ms;
--arrays adds the processed grid arrays t, q, qd, qdd, u); with --all-movements a JSON
list. The exit status is 1, with the reasons on stderr, when the input cannot be fitted
or a fit fails (a weight at a bound, no convergence, a large residual).

Example: ocr fit bags/demo_reach_7hz --action reach --target 0.40 -0.20 0.20 --end 3.29 --json
"""
import json
import sys

from ocr_nodes.core.ioc.defaults import DEFAULT_MASS_KG, DEFAULT_METHOD, METHODS


def _movement(text):
    from ocr_nodes.core.ioc.track import parse_movement
    return parse_movement(text)


def add_arguments(parser):
    """Declare the options of ``ocr fit``."""
    parser.add_argument('bag', help='rosbag2 directory (sqlite3 or mcap)')
    parser.add_argument('--action', choices=('reach', 'punch'), required=True,
                        help='reach: eq. (3.11), 3D arm; punch: eq. (3.12), planar arm')
    parser.add_argument('--target', nargs='+', type=float, required=True,
                        help='target in the body frame, m: x y z (punch: x z or x y z)')
    parser.add_argument('--topic', default=None, help='Skeleton3D topic (default: the only)')
    parser.add_argument('--body', default=None, help='body id (default: the first)')
    parser.add_argument('--height', type=float, default=None,
                        help='body height in m (default: the height whose arm is as long '
                             'as the tracked one)')
    parser.add_argument('--mass', type=float, default=None,
                        help=f'body mass in kg (default {DEFAULT_MASS_KG:g})')
    parser.add_argument('--start', type=float, default=0.0,
                        help='window start, s from the bag start (default 0)')
    parser.add_argument('--end', type=float, default=0.0,
                        help='window end, s from the bag start (default 0 = end of bag)')
    parser.add_argument('--movement', type=_movement, default='auto',
                        help='movement of the window to fit: auto (the outward one ending '
                             'nearest the target, default), an index (0 = the first '
                             'found) or window (the whole window as one movement)')
    parser.add_argument('--all-movements', action='store_true',
                        help='fit every movement found in the window')
    parser.add_argument('--build-map', action='store_true',
                        help='when no cluster map applies to the fit (subject, start, '
                             'target), build one: a coarse weight sweep, cached (seconds)')
    parser.add_argument('--method', choices=METHODS, default=DEFAULT_METHOD,
                        help=f'estimator (default {DEFAULT_METHOD})')
    parser.add_argument('--side', choices=('r', 'l'), default='r', help='arm (default r)')
    parser.add_argument('--json', action='store_true', help='print one JSON object')
    parser.add_argument('--arrays', action='store_true',
                        help='with --json: include the processed grid arrays')


def _target(values, action):
    if action == 'reach' and len(values) != 3:
        raise ValueError('--target needs x y z for reach')
    if action == 'punch' and len(values) not in (2, 3):
        raise ValueError('--target needs x z (or x y z) for punch')
    from ocr_nodes.core.model.arm2d import lift_to_3d
    return lift_to_3d(values).tolist()


def _print(result, action, method):
    """Print the human-readable lines of one fit."""
    seg = result.segment
    if seg:
        print(f"{action} [{method}] {seg.get('kind', '')} movement {seg['start_s']:.3f}-"
              f"{seg['end_s']:.3f} s, tf = {result.tf:.3f} s, {result.frames} frames")
    r = result.residuals
    cl = 'none' if result.cluster is None else result.cluster
    print(f'  log10 w_p = {result.log10_wp:.3f}   log10 w_v = {result.log10_wv:.3f}   '
          f'cluster {cl}   {"ok" if result.success else "FAILED"}')
    if 'cluster_map' in result.extra:
        print(f"  {result.extra['cluster_map']}")
    if result.subject:
        s = result.subject
        print(f"  subject: H = {s['height_m']:.2f} m ({s['source']}), m = {s['mass_kg']:g} kg")
    if r:
        print(f'  identifiable: w_p {result.wp_identifiable}, w_v {result.wv_identifiable}; '
              f'condition number {result.condition_number:.3g}')
        print(f'  residuals: state {r["state"]:.3g}  costate {r["costate"]:.3g}  '
              f'control {r["control"]:.3g}  terminal {r["terminal"]:.3g}')
    print(f'  {result.message}; {result.fit_ms:.1f} ms')


def run(args):
    """Run ``ocr fit``; return the exit status."""
    from ocr_nodes.core.files.bags import BagError, read_skeleton_bag
    from ocr_nodes.core.ioc.fit import FitError
    from ocr_nodes.core.ioc.track import fit_all_movements, fit_track
    try:
        target = _target(args.target, args.action)
        track = read_skeleton_bag(args.bag, topic=args.topic or None,
                                  body_id=args.body or None)
        common = {'height': args.height, 'mass': args.mass, 'start': args.start,
                  'end': args.end, 'method': args.method, 'side': args.side,
                  'build_map': args.build_map}
        if args.all_movements:
            results = fit_all_movements(track, args.action, target, **common)
        else:
            results = [fit_track(track, args.action, target, movement=args.movement,
                                 **common)]
    except (BagError, FitError, ValueError) as exc:
        print(f'ocr fit: {exc}', file=sys.stderr)
        return 1
    if not results:
        print('ocr fit: no movement found in the window', file=sys.stderr)
        return 1
    if args.json:
        out = []
        for result in results:
            entry = result.to_dict(arrays=args.arrays)
            entry.update({'bag': args.bag, 'target': target})
            out.append(entry)
        print(json.dumps(out if args.all_movements else out[0], indent=2))
    else:
        for result in results:
            _print(result, args.action, args.method)
    failed = [r for r in results if not r.success]
    for result in failed:
        print(f'ocr fit: {result.message}', file=sys.stderr)
    return 1 if failed else 0
