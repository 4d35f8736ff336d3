"""
Fit the cost weights (w_p, w_v) of one recorded action in a bag (inverse optimal control).

Reads a Skeleton3D stream (ocr_nodes.core.files.bags), takes the segment [--start, --end] (seconds
from the bag start; both 0 = the whole bag), computes the body frame at the shoulder, the
joint angles (3D arm of appendix A for reach, planar arm of appendix B for punch),
smooths them, computes torques by inverse dynamics and estimates the weights of eq. (3.11)
(reach) or eq. (3.12) (punch), thesis ch. 3. The target is given in the body frame (x
forward, y left, z up, metres from the shoulder; for punch x z or x y z).

Methods: ml (default; the forward-optimal trajectory that best fits the tracked arm),
cubic (linear stationarity conditions of the forward solver's cubic family; exact on its
data, fastest), kkt (the thesis's discrete KKT least squares, eqs. (3.4)-(3.10)).

With --json one JSON object is printed (log10_wp, log10_wv, residuals, cluster, fit_ms,
success, identifiability, ...; --arrays adds the processed grid arrays t, q, qd, qdd, u).
The exit status is 1 with the message on stderr when the input cannot be fitted.

Example: ocr fit bags/demo_reach_7hz --action reach --target 0.40 -0.20 0.20 --end 3.29 --json
"""
import json
import sys

from ocr_nodes.core.ioc.defaults import DEFAULT_HEIGHT_M, DEFAULT_MASS_KG, DEFAULT_METHOD, METHODS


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
                        help=f'body height in m (default {DEFAULT_HEIGHT_M:g})')
    parser.add_argument('--mass', type=float, default=None,
                        help=f'body mass in kg (default {DEFAULT_MASS_KG:g})')
    parser.add_argument('--start', type=float, default=0.0,
                        help='segment start, s from the bag start (default 0)')
    parser.add_argument('--end', type=float, default=0.0,
                        help='segment end, s from the bag start (default 0 = end of bag)')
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


def run(args):
    """Run ``ocr fit``; return the exit status."""
    from ocr_nodes.core.files.bags import BagError, read_skeleton_bag
    from ocr_nodes.core.ioc.fit import fit_track, FitError
    try:
        target = _target(args.target, args.action)
        track = read_skeleton_bag(args.bag, topic=args.topic or None,
                                  body_id=args.body or None)
        result = fit_track(track, args.action, target, height=args.height, mass=args.mass,
                           start=args.start, end=args.end, method=args.method,
                           side=args.side)
    except (BagError, FitError, ValueError) as exc:
        print(f'ocr fit: {exc}', file=sys.stderr)
        return 1
    if args.json:
        out = result.to_dict(arrays=args.arrays)
        out['bag'] = args.bag
        out['target'] = target
        print(json.dumps(out, indent=2))
    else:
        r = result.residuals
        cl = 'none' if result.cluster is None else result.cluster
        print(f'{args.action} [{args.method}] {result.frames} frames, tf = {result.tf:.3f} s')
        print(f'  log10 w_p = {result.log10_wp:.3f}   log10 w_v = {result.log10_wv:.3f}   '
              f'cluster {cl}')
        print(f'  identifiable: w_p {result.wp_identifiable}, w_v {result.wv_identifiable}; '
              f'condition number {result.condition_number:.3g}')
        print(f'  residuals: state {r["state"]:.3g}  costate {r["costate"]:.3g}  '
              f'control {r["control"]:.3g}  terminal {r["terminal"]:.3g}')
        print(f'  {result.message}; {result.fit_ms:.1f} ms')
    if not result.success:
        print(f'ocr fit: {result.message}', file=sys.stderr)
        return 1
    return 0
