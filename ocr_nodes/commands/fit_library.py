"""
Fit a primitive library's weights from labelled bags, then recognise with it (ch. 3 -> 4).

Each BAG needs a Skeleton3D stream and its ground-truth ModeLabel topic (as written by
``ocr make-demo-bags``, or by a labelling tool). Every run of labels of one library mode is
fitted by the estimator of ``ocr fit`` (the movement that ends nearest the mode's target,
with --pad seconds of track on both sides; the subject from the tracked arm unless --height
is given); a mode's weights become the medians of its successful fits' log10 w_p and
log10 w_v, and a mode without --min-fits successful fits keeps the library's weights (the
table says which). The library's names, targets and switching model are kept; the result is
written as a library YAML (-o) that ``ocr recognize --primitives`` and the recognizer node's
``primitives_file`` read.

Example: ocr fit-library bags/demo_reach_30hz -o out/primitives_fitted.yaml
"""
import json
import sys

from ocr_nodes.core.ioc.defaults import DEFAULT_METHOD, METHODS
from ocr_nodes.core.ioc.library import PAD_S


def add_arguments(parser):
    """Declare the options of ``ocr fit-library``."""
    parser.add_argument('bags', nargs='+', help='labelled bags (Skeleton3D + ModeLabel)')
    parser.add_argument('--primitives', default=None,
                        help='library whose modes are fitted (default: the shipped one)')
    parser.add_argument('-o', '--output', default=None,
                        help='write the fitted library here (YAML)')
    parser.add_argument('--method', choices=METHODS, default=DEFAULT_METHOD,
                        help='estimator (default %(default)s)')
    parser.add_argument('--pad', type=float, default=PAD_S,
                        help='track added on both sides of a labelled run, s '
                             '(default %(default)s)')
    parser.add_argument('--min-fits', type=int, default=1,
                        help='successful fits a mode needs to change its weights '
                             '(default %(default)s)')
    parser.add_argument('--height', type=float, default=None,
                        help='subject height, m (default: from the tracked arm)')
    parser.add_argument('--topic', default=None, help='Skeleton3D topic (default: the only)')
    parser.add_argument('--body', default=None, help='body id (default: the first)')
    parser.add_argument('--json', action='store_true',
                        help='print the runs and the per-mode summary as JSON')


def run(args):
    """Run ``ocr fit-library``; return the exit status."""
    import yaml
    from ocr_nodes.core.files.bags import BagError, read_labels, read_skeleton_bag
    from ocr_nodes.core.ioc.library import fit_library, LabelledTrack
    from ocr_nodes.core.recognition.primitives import (library_to_dict, load_library,
                                                       PrimitiveLibraryError)
    if args.min_fits < 1 or not args.pad >= 0.0:
        print('ocr fit-library: --min-fits must be >= 1 and --pad >= 0', file=sys.stderr)
        return 2
    try:
        library = load_library(args.primitives)
        recordings = []
        for bag in args.bags:
            track = read_skeleton_bag(bag, topic=args.topic or None, body_id=args.body or None)
            times, modes = read_labels(bag, body_id=track.body_id)
            recordings.append(LabelledTrack(name=str(bag), track=track, label_times=times,
                                            label_modes=tuple(modes)))
        fitted, rows, summary = fit_library(recordings, library, method=args.method,
                                            pad_s=args.pad, min_fits=args.min_fits,
                                            height=args.height)
    except (BagError, PrimitiveLibraryError, ValueError) as exc:
        print(f'ocr fit-library: {exc}', file=sys.stderr)
        return 1
    if not rows:
        print('ocr fit-library: no labelled run of a library mode in the bags (modes: %s)'
              % ', '.join(library.mode_names), file=sys.stderr)
        return 1
    if args.output:
        with open(args.output, 'w') as handle:
            handle.write('# fitted by ocr fit-library from %s\n' % ' '.join(args.bags))
            yaml.safe_dump(library_to_dict(fitted), handle, sort_keys=False)
    if args.json:
        print(json.dumps({'runs': rows, 'modes': summary, 'output': args.output}, indent=2))
    else:
        _print(rows, summary, args.output)
    return 0 if any(entry['changed'] for entry in summary) else 1


def _print(rows, summary, output):
    for r in rows:
        print('%-28s %-20s %6.2f-%6.2f s  %s  log10 w_p %6.2f  w_v %6.2f  %s' % (
            r['recording'][-28:], r['mode'], r['start_s'], r['end_s'],
            'ok  ' if r['success'] else 'FAIL', r['log10_wp'], r['log10_wv'], r['message']))
    print('%-20s %5s %5s %16s %16s %s' % ('mode', 'fits', 'ok', 'log10 w_p old>new',
                                          'log10 w_v old>new', ''))
    for s in summary:
        print('%-20s %5d %5d %7.2f > %6.2f %7.2f > %6.2f %s' % (
            s['mode'], s['fits'], s['successful'], s['old_log10_wp'], s['new_log10_wp'],
            s['old_log10_wv'], s['new_log10_wv'],
            '' if s['changed'] else '(kept: too few successful fits)'))
    if output:
        print('wrote %s' % output)
