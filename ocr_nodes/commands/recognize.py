"""
Recognise reaching primitives in a skeleton bag offline (particle filter of thesis ch. 4).

Reads the Skeleton3D stream of BAG, expresses the hand relative to the shoulder in the body
frame, takes the subject height from the tracked arm length (mass fixed, sec. 4.3) and runs
the same IMM auxiliary particle filter as the recognizer node, frame by frame. Prints a
summary (or --json: modes, per-frame t, probabilities and MAP mode, step-time statistics,
and, when the bag has a ground-truth ModeLabel topic, per-frame truth and the accuracy);
--plot draws the posterior per mode over time like Figs. 4.3-4.4. On a terminal (and not
with --json) a progress line on stderr tells how far it got; a bag whose labels name no
mode of the library gets no accuracy (rather than "nan %").
"""
import argparse
from dataclasses import replace
import json
import math
import sys
import time

import numpy as np


def _number(kind, above=None, at_least=None):
    """Argparse type: a number of ``kind`` above (or at least) a bound, else a clear error."""
    def convert(text):
        value = kind(text)
        low = above is not None and not value > above
        if low or (at_least is not None and not value >= at_least):
            raise argparse.ArgumentTypeError(
                'must be %s %g, got %s' % ('>' if above is not None else '>=',
                                           above if above is not None else at_least, text))
        return value
    return convert


class _TierNames(argparse.Action):
    """Argparse action: solver-tier names in order, checked as ``RecognizerConfig`` does."""

    def __call__(self, parser, namespace, values, option_string=None):
        """Store the names as a tuple, or exit with the checker's message."""
        from ocr_nodes.core.recognition.transition import check_tier_names
        try:
            check_tier_names(values)
        except ValueError as exc:
            parser.error('argument %s: %s' % (option_string, exc))
        setattr(namespace, self.dest, tuple(values))


def add_arguments(parser):
    """Declare the command line of ``ocr recognize`` (defaults: ``RecognizerConfig``'s)."""
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    from ocr_nodes.core.recognition.transition import TIER_NAMES
    defaults = RecognizerConfig()
    parser.add_argument('bag', help='bag directory (sqlite3 or mcap)')
    parser.add_argument('--primitives', default=None,
                        help='primitive library YAML (default: config/primitives.yaml)')
    parser.add_argument('--particles', type=_number(int, at_least=1),
                        default=defaults.n_particles, help='particles (default %(default)s)')
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--json', action='store_true', help='print the result as JSON')
    parser.add_argument('--output', default=None, help='also write the JSON to this file')
    parser.add_argument('--plot', default=None, metavar='P',
                        help='write the posterior plot (Figs. 4.3-4.4 style) to this image')
    parser.add_argument('--topic', default=None, help='Skeleton3D topic (default: the only one)')
    parser.add_argument('--body-id', default=None, help='body to follow (default: the first)')
    parser.add_argument('--start', type=float, default=0.0,
                        help='segment start (s from bag start)')
    parser.add_argument('--end', type=float, default=0.0, help='segment end (0 = to the end)')
    parser.add_argument('--height', type=float, default=None,
                        help='subject height (m); default: from the tracked arm length')
    parser.add_argument('--mass', type=float, default=None,
                        help='subject mass (kg); default: the library value (70 kg)')
    parser.add_argument('--obs-std', type=_number(float, above=0.0),
                        default=defaults.obs_std_m,
                        help='hand observation noise per axis (m; default %(default)s)')
    parser.add_argument('--tau', type=_number(float, above=1.0), default=None,
                        help='mean dwell time tau of eq. (4.2), in steps of the library step '
                        'rate step_rate_hz (default: the library value, 10 steps at 7 Hz)')
    parser.add_argument('--solver-tiers', nargs='+', choices=TIER_NAMES, action=_TierNames,
                        default=defaults.solver_tiers, metavar='TIER',
                        help='solver tiers of the transition in the order they run, exact last '
                             '(%s; default: %s)' % (', '.join(TIER_NAMES),
                                                    ' '.join(defaults.solver_tiers)))
    parser.add_argument('--chord-steps', type=_number(int, at_least=2),
                        default=defaults.chord_steps,
                        help='gradient evaluations per solve of the chord tier '
                             '(default %(default)s)')
    add_filter_arguments(parser)


def add_filter_arguments(parser):
    """Declare --no-rest-mode, --plan-path, --likelihood, --mode-proposal, --velocity-window."""
    from ocr_nodes.core.recognition.filter import LIKELIHOODS, MODE_PROPOSALS
    from ocr_nodes.core.recognition.recognizer import PLAN_PATHS, RecognizerConfig
    parser.add_argument('--no-rest-mode', dest='rest_mode', action='store_false',
                        default=RecognizerConfig.rest_mode,
                        help="only the library's modes (default: a rest mode is appended)")
    parser.add_argument('--plan-path', choices=PLAN_PATHS, default=RecognizerConfig.plan_path,
                        help='family of the receding-horizon plans: joint (the cubics of '
                             'the joints), hand (of the hand and the elbow swivel: straight '
                             'hand paths from rest), auto (each mode the family of its '
                             'cheaper optimal plan from rest) or both (each mode on both '
                             'families where its hand plan from rest is an interior '
                             'optimum, summed in the posterior); default %(default)s')
    parser.add_argument('--likelihood', choices=LIKELIHOODS,
                        default=RecognizerConfig.likelihood,
                        help='p(y | x) of eq. (4.7): mixture (Gaussian + uniform outliers), '
                             'student_t (multivariate t) or gaussian; default %(default)s')
    parser.add_argument('--mode-proposal', choices=MODE_PROPOSALS,
                        default=RecognizerConfig.mode_proposal,
                        help="the filter's next modes: prior (drawn from the switching chain, "
                             'sec. 4.2) or all (every mode of every particle predicted, the '
                             'pairs resampled with the observation; K times the solves); '
                             'default %(default)s')
    parser.add_argument('--velocity-window', type=_number(float, at_least=0.0), metavar='S',
                        default=RecognizerConfig.velocity_window_s,
                        help="observe the hand's mean velocity over the last S seconds of "
                             'tracked frames beside its position (0 = the position only, '
                             'default %(default)s)')


def filter_config(args):
    """Return the RecognizerConfig of --particles and the add_filter_arguments options."""
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    return RecognizerConfig(n_particles=int(args.particles), rest_mode=bool(args.rest_mode),
                            plan_path=args.plan_path, likelihood=args.likelihood,
                            mode_proposal=args.mode_proposal,
                            velocity_window_s=float(args.velocity_window))


def _config(args):
    changes = {'obs_std_m': float(args.obs_std), 'solver_tiers': tuple(args.solver_tiers),
               'chord_steps': int(args.chord_steps)}
    if args.height:
        changes['height_m'] = float(args.height)
    if args.mass:
        changes['mass_kg'] = float(args.mass)
    if args.tau:
        changes['mean_dwell_steps'] = float(args.tau)
    return replace(filter_config(args), **changes)


def summary_lines(result):
    """
    Human-readable summary of a recognition result dictionary.

    Parameters
    ----------
    result : dict
        Output of :meth:`RecognitionRun.to_dict` (plus ``bag``).

    Returns
    -------
    list of str

    """
    lines = []
    sub = result['subject']
    lines.append('bag %s: %d frames, %d particles, seed %s'
                 % (result.get('bag', '?'), result['n_frames'], result['particles'],
                    result['seed']))
    lines.append('subject: H = %.3f m (tracked arm %.3f + %.3f m), m = %.1f kg, body frame '
                 'from %s' % (sub['height_m'], sub['tracked_upper_arm_m'],
                              sub['tracked_lower_arm_m'], sub['mass_kg'],
                              sub['body_frame_source']))
    st = result['step_time_ms']
    if st['median'] is not None:
        lines.append('step time: median %.1f ms, p90 %.1f ms, p99 %.1f ms, max %.1f ms'
                     % (st['median'], st['p90'], st['p99'], st['max']))
    lines.append('prediction-only frames %d, re-initialisations %d'
                 % (result['prediction_only_frames'], result['reinitialisations']))
    modes = result['modes']
    maps = result['frames']['map']
    counts = np.bincount(maps, minlength=len(modes))
    per_mode = ', '.join('%s %d' % (m, c) for m, c in zip(modes, counts))
    lines.append('MAP frames per mode: ' + per_mode)
    if 'accuracy' not in result and 'truth' in result['frames']:
        lines.append('ground truth: no frame is labelled with a mode of the library, '
                     'no accuracy')
    if 'accuracy' in result:
        sc = result['scores']
        lines.append('accuracy %.1f %% (%d / %d frames); errors within %d frames of a switch '
                     '%d, at the start %d, elsewhere %d'
                     % (100 * sc['accuracy'], sc['frames'] - sc['errors'], sc['frames'],
                        sc['window_frames'], sc['errors_near_switch'], sc['errors_at_start'],
                        sc['errors_elsewhere']))
        if sc['switches']:
            lines.append('switches %d, detection latency median %s frames, max %s, '
                         'undetected %d' % (sc['switches'], sc['latency_frames_median'],
                                            sc['latency_frames_max'],
                                            sc['undetected_switches']))
    return lines


class Progress:
    """
    A one-line progress report on a terminal, rewritten at most every ``interval_s``.

    Parameters
    ----------
    stream : file
        Where the line goes (``sys.stderr``, a terminal).
    interval_s : float
        Shortest time between two rewrites (s).

    """

    def __init__(self, stream, interval_s=0.2):
        self.stream = stream
        self.interval_s = interval_s
        self.start = time.monotonic()
        self.shown = -math.inf
        self.written = False

    def __call__(self, done, total):
        """Show ``done`` of ``total`` frames (the last frame always)."""
        now = time.monotonic()
        if now - self.shown < self.interval_s and done < total:
            return
        self.shown = now
        rate = done / max(now - self.start, 1e-9)
        left = (total - done) / rate if rate > 0 else 0.0
        self.stream.write('\rocr recognize: frame %d / %d (%3.0f %%), %.0f frames/s, %.0f s '
                          'left ' % (done, total, 100.0 * done / max(total, 1), rate, left))
        self.stream.flush()
        self.written = True

    def close(self):
        """End the line (nothing was written for an empty track)."""
        if self.written:
            self.stream.write('\n')
            self.stream.flush()


def run(args):
    """Run ``ocr recognize``; returns the exit status."""
    from ocr_nodes.core.blas import limit_process
    from ocr_nodes.core.files import bags
    from ocr_nodes.core.recognition.offline import plot_run, recognize_track
    from ocr_nodes.core.recognition.primitives import load_library, PrimitiveLibraryError
    limit_process()   # the filter is sized for one core, as the recognizer node
    try:
        library = load_library(args.primitives)
    except PrimitiveLibraryError as exc:
        print('ocr recognize: %s' % exc, file=sys.stderr)
        return 2
    try:
        track = bags.read_skeleton_bag(args.bag, topic=args.topic, body_id=args.body_id,
                                       start=args.start, end=args.end)
    except bags.BagError as exc:
        print('ocr recognize: %s' % exc, file=sys.stderr)
        return 2
    try:
        labels = bags.read_labels(args.bag, body_id=track.body_id)
    except bags.BagError:
        labels = None
    if labels is not None and len(labels[0]) == 0:
        labels = None
    show = Progress(sys.stderr) if not args.json and sys.stderr.isatty() else None
    run_ = recognize_track(track, library, _config(args), labels=labels, seed=args.seed,
                           progress=show)
    if show is not None:
        show.close()
    result = {'bag': str(args.bag)}
    result.update(run_.to_dict())
    if args.output:
        with open(args.output, 'w', encoding='utf-8') as stream:
            json.dump(result, stream)
    if args.plot:
        plot_run(run_, args.plot, title=str(args.bag))
    if args.json:
        json.dump(result, sys.stdout)
        sys.stdout.write('\n')
    else:
        print('\n'.join(summary_lines(result)))
    return 0
