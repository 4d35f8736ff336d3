"""
Score the recogniser on labelled bags: accuracy, confusion, switch-detection latency.

For every BAG (default: the shipped bags/demo_reach_30hz and bags/demo_reach_7hz) runs
``ocr recognize`` (or reads its --json output with --from-json) and reports frame-level
accuracy of the MAP mode against the ground-truth ModeLabel topic (the thesis reports 86 %
on its data, sec. 4.3), how many errors lie within --window frames of a true switch, the
confusion matrix, the switch-detection latency and the step time; writes the posterior plots
(Figs. 4.3-4.4 style), a Markdown report and a JSON file into --out.

With ``--generator`` and/or ``--real DIR`` it scores instead on streams the recognizer's own
model did not make (:mod:`ocr_nodes.core.recognition.evaluation`): minimum-jerk reaches of
subjects of several sizes through a noisy tracker, and real reaches concatenated four at a
time, each at several rates, the recognizer over ``--seeds`` seeds beside the model-free
nearest-target baseline (:mod:`ocr_nodes.core.recognition.baseline`).
"""
import json
import os
import sys

import numpy as np

DEFAULT_BAGS = ('bags/demo_reach_30hz', 'bags/demo_reach_7hz')
#: rates of the oracle (--switch-information), the generator and the real streams
SWITCH_RATES = (30.0, 7.0)
GENERATOR_RATES = (7.0, 30.0, 120.0)
REAL_RATES = (7.5, 30.0)
#: held-out evaluation: minimum-jerk scenarios, filter seeds, seed of the scenarios
EVAL_STREAMS = 4
EVAL_SEEDS = 5
GENERATOR_SEED = 15
#: --quick: scenarios, their reaches, seeds, particles, real groups
QUICK_STREAMS = 1
QUICK_REACHES = 2
QUICK_SEEDS = 2
QUICK_PARTICLES = 30
QUICK_GROUPS = 1


def add_arguments(parser):
    """Declare the command line of ``ocr report-recognition``."""
    from ocr_nodes.commands.recognize import add_filter_arguments
    from ocr_nodes.core.recognition.recognizer import RecognizerConfig
    parser.add_argument('bags', nargs='*', help='labelled bags (default: %s)'
                        % ' '.join(DEFAULT_BAGS))
    parser.add_argument('--from-json', nargs='+', default=None, metavar='FILE',
                        help='score saved `ocr recognize --json/--output` results instead')
    parser.add_argument('--primitives', default=None, help='primitive library YAML')
    parser.add_argument('--particles', type=int, default=RecognizerConfig.n_particles,
                        help='particles (default %(default)s)')
    add_filter_arguments(parser)
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--window', type=int, default=2,
                        help='frames around a switch counted as boundary (default 2)')
    parser.add_argument('--out', default='out/recognition', help='report directory')
    parser.add_argument('--json', action='store_true', help='print the report as JSON')
    oracle = parser.add_argument_group(
        'switch information', 'instead of scoring bags: how soon an oracle that knows the '
        "arm state, the switch instant and every mode's model could tell each switch of the "
        'demo person (ocr_nodes.core.sim.switch_oracle), at each rate')
    oracle.add_argument('--switch-information', action='store_true',
                        help='run the oracle on the demo person instead of scoring bags')
    oracle.add_argument('--rates', type=float, nargs='+', default=None,
                        help='frame rates (default %s; with --generator %s, with --real %s)'
                        % tuple(' '.join('%g' % r for r in rates)
                                for rates in (SWITCH_RATES, GENERATOR_RATES, REAL_RATES)))
    oracle.add_argument('--demo-seed', type=int, default=7,
                        help='seed of the simulated person (default 7, as make-demo-bags)')
    oracle.add_argument('--noise', type=float, default=0.015,
                        help='tracker noise per joint and axis, m (default 0.015)')
    oracle.add_argument('--draws', type=int, default=4000,
                        help='Monte Carlo draws of the noise per switch (default 4000)')
    held = parser.add_argument_group(
        'held-out streams', 'instead of scoring bags: streams the model did not make, the '
        'recognizer beside the model-free nearest-target baseline (rates: --rates)')
    held.add_argument('--generator', action='store_true',
                      help='minimum-jerk reaches to the library targets (sim.minjerk)')
    held.add_argument('--real', default=None, metavar='DIR',
                      help='real reach clips with segments.json, concatenated 4 at a time')
    held.add_argument('--streams', type=int, default=EVAL_STREAMS,
                      help='minimum-jerk scenarios (default %(default)s)')
    held.add_argument('--seeds', type=int, default=EVAL_SEEDS,
                      help='recognizer seeds per stream, --seed onwards (default %(default)s)')
    held.add_argument('--state-known', action='store_true',
                      help='also score the state-known recognizer: the plan of every mode '
                           'from the tracked arm state (IK), the forward algorithm over the '
                           'modes, no filter (what the model alone can tell)')
    held.add_argument('--references', action='store_true',
                      help='also score the minimum-jerk path reference (on outward frames '
                           'the target whose minimum-jerk path from the labelled onset fits '
                           "the hand's path best: knowledge no recognizer has) and print the "
                           'onset ceiling')
    held.add_argument('--generator-seed', type=int, default=GENERATOR_SEED,
                      help='seed of the scenarios (default %(default)s)')
    held.add_argument('--quick', action='store_true',
                      help='%d scenario of %d reaches, %d real stream, %d seeds, at most %d '
                      'particles (tests)' % (QUICK_STREAMS, QUICK_REACHES, QUICK_GROUPS,
                                             QUICK_SEEDS, QUICK_PARTICLES))


def _score_result(result, window):
    from ocr_nodes.core.recognition.metrics import score
    frames = result['frames']
    if 'truth' not in frames:
        return None
    return score(frames['map'], frames['truth'], len(result['modes']), times=frames['t'],
                 window_frames=window)


def _recognize(bag, library, args):
    from ocr_nodes.core.files import bags
    from ocr_nodes.commands.recognize import filter_config
    from ocr_nodes.core.recognition.offline import plot_run, recognize_track
    track = bags.read_skeleton_bag(bag)
    labels = bags.read_labels(bag, body_id=track.body_id)
    run_ = recognize_track(track, library, filter_config(args),
                           labels=labels, seed=args.seed)
    name = os.path.basename(os.path.normpath(bag))
    plot = os.path.join(args.out, name + '_posterior.png')
    plot_run(run_, plot, title=name)
    result = {'bag': str(bag), 'plot': plot}
    result.update(run_.to_dict())
    return result


def _markdown(rows, modes):
    lines = ['# Recognition report', '',
             '| bag | frames | particles | accuracy | errors near switch | errors at start '
             '| errors elsewhere | switches | latency median / max (frames) '
             '| step ms median / p99 |',
             '|---|---|---|---|---|---|---|---|---|---|']
    for r in rows:
        sc, st = r['scores'], r['step_time_ms']
        lines.append('| %s | %d | %d | %.1f %% | %d | %d | %d | %d | %s / %s | %s / %s |'
                     % (r['bag'], sc['frames'], r['particles'], 100 * sc['accuracy'],
                        sc['errors_near_switch'], sc['errors_at_start'],
                        sc['errors_elsewhere'], sc['switches'],
                        sc['latency_frames_median'], sc['latency_frames_max'],
                        _fmt(st.get('median')), _fmt(st.get('p99'))))
    for r in rows:
        lines += ['', '## %s' % r['bag'], '', 'Confusion (rows: truth, columns: MAP):', '',
                  '| truth \\ MAP | ' + ' | '.join(modes) + ' |',
                  '|---|' + '---|' * len(modes)]
        for name, row in zip(modes, r['scores']['confusion']):
            lines.append('| %s | %s |' % (name, ' | '.join(str(v) for v in row)))
        if r.get('plot'):
            lines += ['', '![posterior](%s)' % os.path.basename(r['plot'])]
    return '\n'.join(lines) + '\n'


def _fmt(value):
    return '-' if value is None else '%.1f' % value


def switch_information_report(library, args):
    """
    Oracle error probabilities after each switch of the demo person, per frame rate.

    Parameters
    ----------
    library : PrimitiveLibrary
        The primitives (3D arm).
    args : argparse.Namespace
        ``rates``, ``demo_seed``, ``noise``, ``draws``, ``window``.

    Returns
    -------
    dict
        ``rates``: per rate the switches (:func:`switch_oracle.switch_information`) and
        ``expected_late_switches``, the expected number of switches (the start included)
        whose MAP the oracle still gets wrong ``window`` + 1 frames after, and
        ``p_all_within_window``, the probability that it gets none wrong there.

    """
    from ocr_nodes.core.model.anthropometrics import arm_params
    from ocr_nodes.core.model.arm3d import Arm3D
    from ocr_nodes.core.ocp.cubic import CubicOCP
    from ocr_nodes.core.sim.demo_data import PersonConfig, simulate_person
    from ocr_nodes.core.sim.switch_oracle import switch_information
    person = PersonConfig()
    arm = Arm3D(arm_params(person.height_m, person.mass_kg))
    ocp = CubicOCP(arm, action=library.primitives[0].action, M=person.horizon_points)
    motion = simulate_person(library, person, np.random.default_rng(args.demo_seed), ocp=ocp)
    late = int(args.window) + 1
    out = {'seed': int(args.demo_seed), 'noise_std_m': float(args.noise),
           'window_frames': int(args.window), 'rates': {}}
    for rate in args.rates:
        rows = switch_information(library, motion, ocp, arm, float(rate), float(args.noise),
                                  frames=late + 3, draws=int(args.draws),
                                  rng=np.random.default_rng(args.demo_seed))
        p_late = [r['error'][late] if len(r['error']) > late else 0.0 for r in rows]
        out['rates'][str(float(rate))] = {
            'switches': rows, 'expected_late_switches': float(np.sum(p_late)),
            'p_all_within_window': float(np.prod(1.0 - np.asarray(p_late)))}
    return out


def _print_switch_information(report, modes):
    late = report['window_frames'] + 1
    print('oracle: knows the arm state, the switch instant and the model of every mode; '
          'tracker noise %.3f m per joint (demo person, seed %d)'
          % (report['noise_std_m'], report['seed']))
    for rate, block in report['rates'].items():
        print('\n%g Hz: P(oracle MAP wrong) k frames after the switch (frame 0 = the switch)'
              % float(rate))
        print('%6s %-38s %-18s %s' % ('frame', 'switch', 'closest other', 'k = 0 1 2 3 ...'))
        for r in block['switches']:
            old = modes[r['old']] if r['old'] >= 0 else '(start)'
            print('%6d %-38s %-18s %s' % (r['frame'], '%s -> %s' % (old, modes[r['new']]),
                                          modes[r['closest']],
                                          ' '.join('%.3f' % e for e in r['error'])))
        print('expected switches still wrong %d frames after: %.2f; P(all errors within %d '
              'frames) = %.2f' % (late, block['expected_late_switches'], late - 1,
                                  block['p_all_within_window']))


def run(args):
    """Run ``ocr report-recognition``; returns the exit status."""
    from ocr_nodes.core.files import bags
    from ocr_nodes.core.recognition.primitives import load_library, PrimitiveLibraryError
    os.makedirs(args.out, exist_ok=True)
    if getattr(args, 'generator', False) or getattr(args, 'real', None):
        return held_out_report(args)
    for flag in ('state_known', 'references'):
        if getattr(args, flag, False):
            print('ocr report-recognition: --%s scores the held-out streams: give '
                  '--generator and/or --real DIR' % flag.replace('_', '-'), file=sys.stderr)
            return 2
    if args.rates is None:
        args.rates = list(SWITCH_RATES)
    if getattr(args, 'switch_information', False):
        try:
            library = load_library(args.primitives)
        except PrimitiveLibraryError as exc:
            print('ocr report-recognition: %s' % exc, file=sys.stderr)
            return 2
        if library.arm != '3d' or args.noise < 0.0 or args.draws < 1 or not all(
                r > 0.0 for r in args.rates):
            print('ocr report-recognition: --switch-information needs a 3d-arm library, '
                  '--noise >= 0, --draws >= 1 and positive --rates', file=sys.stderr)
            return 2
        report = switch_information_report(library, args)
        with open(os.path.join(args.out, 'switch_information.json'), 'w',
                  encoding='utf-8') as stream:
            json.dump(report, stream, indent=1)
        if args.json:
            json.dump(report, sys.stdout)
            sys.stdout.write('\n')
        else:
            _print_switch_information(report, library.mode_names)
        return 0
    results = []
    if args.from_json:
        for path in args.from_json:
            with open(path, 'r', encoding='utf-8') as stream:
                results.append(json.load(stream))
    else:
        try:
            library = load_library(args.primitives)
        except PrimitiveLibraryError as exc:
            print('ocr report-recognition: %s' % exc, file=sys.stderr)
            return 2
        for bag in args.bags or DEFAULT_BAGS:
            try:
                results.append(_recognize(bag, library, args))
            except bags.BagError as exc:
                print('ocr report-recognition: %s' % exc, file=sys.stderr)
                return 2
    rows = []
    for result in results:
        sc = _score_result(result, args.window)
        if sc is None:
            print('ocr report-recognition: %s has no ground truth; skipped'
                  % result.get('bag', '?'), file=sys.stderr)
            continue
        rows.append({'bag': result.get('bag', '?'), 'particles': result['particles'],
                     'seed': result.get('seed'), 'scores': sc,
                     'step_time_ms': result['step_time_ms'], 'plot': result.get('plot'),
                     'subject': result.get('subject')})
    if not rows:
        print('ocr report-recognition: nothing to score', file=sys.stderr)
        return 1
    modes = results[0]['modes']
    report = {'modes': modes, 'window_frames': args.window, 'bags': rows}
    with open(os.path.join(args.out, 'recognition_report.json'), 'w', encoding='utf-8') as s:
        json.dump(report, s, indent=1)
    with open(os.path.join(args.out, 'recognition_report.md'), 'w', encoding='utf-8') as s:
        s.write(_markdown(rows, modes))
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write('\n')
        return 0
    header = '%-20s %7s %9s %9s %9s %9s %9s %15s %15s' % (
        'bag', 'frames', 'accuracy', 'err<=%dfr' % args.window, 'at start', 'elsewhere',
        'switches', 'latency med/max', 'step ms med/p99')
    print(header)
    for r in rows:
        sc, st = r['scores'], r['step_time_ms']
        print('%-20s %7d %8.1f%% %9d %9d %9d %9d %15s %15s' % (
            os.path.basename(os.path.normpath(r['bag'])), sc['frames'], 100 * sc['accuracy'],
            sc['errors_near_switch'], sc['errors_at_start'], sc['errors_elsewhere'],
            sc['switches'],
            '%s/%s' % (sc['latency_frames_median'], sc['latency_frames_max']),
            '%s/%s' % (_fmt(st.get('median')), _fmt(st.get('p99')))))
    for r in rows:
        print('\nconfusion %s (rows truth, columns MAP):' % os.path.basename(
            os.path.normpath(r['bag'])))
        conf = np.array(r['scores']['confusion'])
        width = max(len(m) for m in modes)
        for name, row in zip(modes, conf):
            print('  %-*s %s' % (width, name, ' '.join('%5d' % v for v in row)))
    print('\nreport: %s' % os.path.join(args.out, 'recognition_report.md'))
    return 0


def _held_out_streams(args, library):
    from ocr_nodes.core.recognition.evaluation import generator_streams, real_streams
    streams = []
    if args.generator:
        rates = args.rates or GENERATOR_RATES
        streams += [('generator', s) for s in generator_streams(
            library, rates, QUICK_STREAMS if args.quick else args.streams,
            args.generator_seed, reaches=QUICK_REACHES if args.quick else None)]
    if args.real:
        rates = args.rates or REAL_RATES
        streams += [('real', s) for s in real_streams(
            args.real, library, rates=rates, groups=QUICK_GROUPS if args.quick else None)]
    return streams


def held_out_report(args):
    """
    Score the recognizer and the baseline on minimum-jerk and/or real streams.

    Parameters
    ----------
    args : argparse.Namespace
        ``generator``, ``real``, ``rates``, ``streams``, ``seeds``, ``seed``,
        ``generator_seed``, ``particles``, ``quick``, ``primitives``, ``out``, ``json``.

    Returns
    -------
    int
        Exit status.

    """
    from ocr_nodes.commands.recognize import filter_config
    from ocr_nodes.core.recognition.evaluation import evaluate_stream, pooled
    from ocr_nodes.core.recognition.primitives import load_library, PrimitiveLibraryError
    try:
        library = load_library(args.primitives)
    except PrimitiveLibraryError as exc:
        print('ocr report-recognition: %s' % exc, file=sys.stderr)
        return 2
    seeds = QUICK_SEEDS if args.quick else args.seeds
    particles = min(args.particles, QUICK_PARTICLES) if args.quick else args.particles
    if (library.arm != '3d' or seeds < 1 or particles < 1 or args.streams < 1
            or not all(r > 0.0 for r in (args.rates or ()))):
        print('ocr report-recognition: --generator / --real need a 3d-arm library, '
              '--seeds, --particles and --streams >= 1 and positive --rates', file=sys.stderr)
        return 2
    if args.real and not os.path.isdir(args.real):
        print('ocr report-recognition: --real %s is not a folder' % args.real, file=sys.stderr)
        return 2
    try:
        streams = _held_out_streams(args, library)
    except (ValueError, OSError) as exc:
        print('ocr report-recognition: %s' % exc, file=sys.stderr)
        return 2

    def progress(message):
        if not args.json:
            print('  ' + message, file=sys.stderr, flush=True)

    rows = []
    for source, stream in streams:
        row = evaluate_stream(stream, particles, range(args.seed, args.seed + seeds),
                              progress=progress, config=filter_config(args),
                              state_known=bool(getattr(args, 'state_known', False)),
                              references=bool(getattr(args, 'references', False)))
        row['source'] = source
        rows.append(row)
    report = {'particles': int(particles), 'seeds': list(range(args.seed, args.seed + seeds)),
              'rest_mode': bool(args.rest_mode), 'plan_path': args.plan_path,
              'likelihood': args.likelihood, 'mode_proposal': args.mode_proposal,
              'velocity_window_s': float(args.velocity_window),
              'generator_seed': int(args.generator_seed),
              'state_known': bool(getattr(args, 'state_known', False)),
              'references': bool(getattr(args, 'references', False)),
              'streams': rows,
              'summary': {src: pooled([r for r in rows if r['source'] == src])
                          for src in sorted({r['source'] for r in rows})}}
    with open(os.path.join(args.out, 'held_out_report.json'), 'w', encoding='utf-8') as s:
        json.dump(report, s, indent=1)
    text = held_out_markdown(report)
    with open(os.path.join(args.out, 'held_out_report.md'), 'w', encoding='utf-8') as s:
        s.write(text)
    if args.json:
        json.dump(report, sys.stdout)
        sys.stdout.write('\n')
    else:
        sys.stdout.write(text)
        print('\nreport: %s' % os.path.join(args.out, 'held_out_report.md'))
    return 0


def _pct(value):
    return '-' if value is None else '%.1f' % (100.0 * value)


def _num(value, fmt='%.2f'):
    return '-' if value is None else fmt % value


_HEADER = ('| %s | Hz | who | acc %% | move %% | hold %% | rest %% | all %% | onset s med / p90 '
           '| undetected / onsets | mean log P(true) | spread %% | rest rej / reinit |')


def _whos(entry):
    """Return the scored (key, label) pairs present in a row or summary entry, in report order."""
    from ocr_nodes.core.recognition.evaluation import WHO
    return [(w, w.replace('_', '-')) for w in WHO if w in entry]


def _score_row(first, rate, who, sc):
    return '| %s | %g | %s | %s | %s | %s | %s | %s | %s / %s | %s / %d | %s | %s | %s |' % (
        first, rate, who, _pct(sc['accuracy']), _pct(sc['movement_accuracy']),
        _pct(sc['settled_accuracy']), _pct(sc['rest_accuracy']), _pct(sc['all_accuracy']),
        _num(sc['latency_s_median']), _num(sc['latency_s_p90']),
        _num(sc['undetected_onsets'], '%.1f'), sc['onsets'], _num(sc['mean_log_p_true']),
        _pct(sc.get('accuracy_spread')),
        '%s / %s' % (_num(sc.get('rest_rejected'), '%.1f'),
                     _num(sc.get('rest_reinitialised'), '%.1f')))


def _position_table(summary):
    """Lines of the outward frames' accuracy by position after the onset (pooled)."""
    rows = [(source, rate, entry) for source, by_rate in summary.items()
            for rate, entry in by_rate.items()
            if entry['recognizer'].get('outward_frames') is not None]
    if not rows:
        return []
    n = len(rows[0][2]['recognizer']['outward_frames'])
    lines = ['', '## Outward frames by position', '',
             'k-th frame after the labelled outward onset (k / rate s); %% right, '
             '%s, frames pooled over streams and seeds.'
             % ' / '.join(label for _, label in _whos(rows[0][2])), '',
             '| source | Hz | ' + ' | '.join('k = %d' % k for k in range(n)) + ' |',
             '|---|---|' + '---|' * n]
    for source, rate, entry in rows:
        cells = []
        for k in range(n):
            pair = []
            for who, _ in _whos(entry):
                right, total = entry[who]['outward_right'][k], entry[who]['outward_frames'][k]
                pair.append('%.0f' % (100.0 * right / total) if total else '-')
            cells.append(' / '.join(pair))
        lines.append('| %s | %s | %s |' % (source, rate, ' | '.join(cells)))
    return lines


def _ceiling_table(summary):
    """Lines of the onset ceiling: library-mode frames within w s of a labelled onset."""
    rows = [(source, rate, entry['onset_ceiling']) for source, by_rate in summary.items()
            for rate, entry in by_rate.items() if 'onset_ceiling' in entry]
    if not rows:
        return []
    windows = list(rows[0][2])
    columns = ' | '.join('w = %s s: share / travel cm / ceiling %%' % w for w in windows)
    lines = ['', '## Onset ceiling', '',
             'Share of the library-mode frames within w s of a labelled outward onset, the '
             "hand's median travel from its onset position there (on a noisy track the "
             "tracker's noise is in it), and the accuracy of a recognizer wrong on just "
             'those frames (means over streams).', '',
             '| source | Hz | %s |' % columns,
             '|---|---|' + '---|' * len(windows)]
    for source, rate, ceil in rows:
        cells = []
        for w in windows:
            travel = ceil[w]['travel_m_median']
            cells.append('%s / %s / %s' % (
                _pct(ceil[w]['share']), _num(None if travel is None else 100.0 * travel, '%.1f'),
                _pct(ceil[w]['ceiling'])))
        lines.append('| %s | %s | %s |' % (source, rate, ' | '.join(cells)))
    return lines


def _turning_table(summary):
    """Lines of the state-known turning table (planned against observed accelerations)."""
    rows = [(source, rate, part) for source, by_rate in summary.items()
            for rate, entry in by_rate.items() if 'state_known' in entry
            for part in entry['state_known'].get('turning', ())]
    if not rows:
        return []
    lines = ['', '## Turning: the plan of the true mode against the track (outward frames)',
             '', 'Hand acceleration at the start of the plan of the true mode from the tracked '
             'state, and that of the track, along the observed velocity and across it (m/s^2, '
             'medians); the duration of the plan, the time left to the end of the movement, '
             'and the angle of the heading to the target. The figures of the track need a '
             'low-noise track (motion capture): with tracker noise sigma its second '
             'difference over +-2 frames at 30 Hz has noise of sigma sqrt(6) / (1/15 s)^2, '
             '8.8 m/s^2 for 1.6 cm.', '',
             '| source | Hz | part of the movement | frames | along: plan / track | across: '
             'plan / track | plan tf / time left s | heading off target deg |',
             '|---|---|---|---|---|---|---|---|']
    for source, rate, p in rows:
        lines.append('| %s | %s | %.0f-%.0f %% | %d | %s / %s | %s / %s | %s / %s | %s |' % (
            source, rate, 100 * p['from'], 100 * p['to'], p['frames'],
            _num(p['along_plan']), _num(p['along_observed']), _num(p['across_plan']),
            _num(p['across_observed']), _num(p['plan_tf_s']), _num(p['remaining_s']),
            _num(p['heading_deg'], '%.0f')))
    return lines


def held_out_markdown(report):
    """
    Markdown of a held-out report: pooled per source and rate, then per stream.

    Parameters
    ----------
    report : dict
        As written by :func:`held_out_report`.

    Returns
    -------
    str

    """
    lines = ['# Recognition on held-out streams', '',
             '%d particles, seeds %s; recognizer = mean over seeds (spread = max - min frame '
             'accuracy), baseline = nearest target of the hand extrapolated 0-0.4 s.'
             % (report['particles'], ' '.join(str(s) for s in report['seeds'])),
             'acc = frames labelled with a library mode; move = outward reach, hold = '
             'settled; rest / all only when the recognizer has a rest mode; onset = '
             'labelled onset to the first 3-frame run of the right MAP.', '',
             '## Summary (means over streams)', '', _HEADER % 'source',
             '|---' * 13 + '|']
    if report.get('references'):
        lines[3:3] = ['minjerk-path = the baseline, except on outward frames: there the mode '
                      'whose minimum-jerk path from the hand at the labelled onset (any '
                      "duration) fits the hand's path since the onset best (knowledge of the "
                      'onset no recognizer has).']
    if report.get('state_known'):
        lines[3:3] = ['state-known = the receding-horizon plan of every mode from the tracked '
                      'arm state (IK, centred velocities), the forward algorithm over the modes, '
                      'no filter; one-step = its outward frames whose best one-frame prediction '
                      'is the true mode.']
    for source, by_rate in report['summary'].items():
        for rate, entry in by_rate.items():
            for who, label in _whos(entry):
                lines.append(_score_row('%s (%d)' % (source, entry['streams']), float(rate),
                                        label, entry[who]))
    one_step = ['| %s | %s | %s |'
                % (source, rate, _pct(entry['state_known']['one_step_accuracy']))
                for source, by_rate in report['summary'].items()
                for rate, entry in by_rate.items() if 'state_known' in entry]
    if one_step:
        lines += ['', '## State-known one-step predictions (outward frames)', '',
                  '| source | Hz | one-step % |', '|---|---|---|'] + one_step
    lines += _ceiling_table(report['summary'])
    lines += _turning_table(report['summary'])
    lines += _position_table(report['summary'])
    lines += ['', '## Per stream', '', _HEADER % 'stream', '|---' * 13 + '|']
    for r in report['streams']:
        for who, label in _whos(r):
            lines.append(_score_row(r['name'], r['rate_hz'], label, r[who]))
    return '\n'.join(lines) + '\n'
