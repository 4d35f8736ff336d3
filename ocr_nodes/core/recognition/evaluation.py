"""
Evaluation of the recognizer on streams its own model did not make (issue #15).

Two sources of labelled streams, both as :class:`~ocr_nodes.core.files.bags.SkeletonTrack`
so that the recognizer sees exactly what ``ocr recognize`` sees
(:func:`~ocr_nodes.core.recognition.offline.recognize_track`):

* :func:`generator_streams`: minimum-jerk reaches (:mod:`ocr_nodes.core.sim.minjerk`) to the
  library's targets, subjects of several sizes, noisy trackers with dropouts, any rate;
* :func:`real_streams`: the real reaches of a motion-capture folder (``segments.json``,
  :mod:`ocr_nodes.core.files.mocap`) concatenated in groups of clips with distinct targets,
  each group with its own library: one reach primitive per clip, its target the clip's
  annotated hand endpoint, the weights and switching model of the default library; 30 Hz
  and every n-th frame. Labels: the clip's mode from ``outward_start_frame`` up to
  ``hold_end_frame``, rest elsewhere (thesis sec. 3.3.2 data).

:func:`evaluate_stream` runs the recognizer over a stream for several seeds, and the
model-free baseline (:mod:`ocr_nodes.core.recognition.baseline`) once, optionally the
state-known recognizer (:mod:`ocr_nodes.core.recognition.oracle`: the model's one-step
predictions from the tracked arm state, no filter) and the minimum-jerk path reference
(:mod:`ocr_nodes.core.recognition.references`) once, and scores each with
:func:`ocr_nodes.core.recognition.metrics.evaluation_scores`. When the recognizer's mode
list has one more mode than the library, named ``REST_MODE``, rest and return frames count
as right when the MAP is that mode, and the baseline answers rest by its rest rule.
"""
from dataclasses import dataclass, replace
import pathlib

import numpy as np
from ocr_nodes.core.files.bags import SkeletonTrack
from ocr_nodes.core.files.mocap import read_mocap_csv, read_segments
from ocr_nodes.core.recognition.baseline import nearest_target_map
from ocr_nodes.core.recognition.metrics import evaluation_scores, spread
from ocr_nodes.core.recognition.offline import recognize_track, track_observations
from ocr_nodes.core.recognition.primitives import library_from_dict, library_to_dict
from ocr_nodes.core.recognition.recognizer import RecognizerConfig
from ocr_nodes.core.sim.minjerk import (draw_scenario, PHASE_HOLD, PHASE_OUTWARD, PHASE_REST,
                                        PHASE_RETURN, REST_LABEL, scenario_track, shortened)

#: name of a recognizer's rest mode (after the library's modes)
REST_MODE = 'rest'
#: rate of the real clips and the clips of one real stream
REAL_RATE_HZ = 30.0
REAL_GROUP_SIZE = 4
#: who is scored, in report order: the recognizer, the model-free baseline and (optional) the
#: state-known recognizer and the minimum-jerk path reference (:mod:`.references`)
WHO = ('recognizer', 'baseline', 'state_known', 'minjerk_path')
#: scores averaged over seeds and streams in the summaries
SCORE_KEYS = ('accuracy', 'movement_accuracy', 'settled_accuracy', 'rest_accuracy',
              'all_accuracy', 'mean_log_p_true')


@dataclass(frozen=True)
class EvaluationStream:
    """
    A labelled stream and the library it is scored against.

    Attributes
    ----------
    name : str
        Stream name.
    track : SkeletonTrack
        The skeleton stream.
    truth : numpy.ndarray of int, shape (T,)
        Library mode per frame, ``REST_LABEL`` on rest and return frames.
    phase : numpy.ndarray of int, shape (T,)
        ``PHASE_*`` of :mod:`ocr_nodes.core.sim.minjerk` per frame.
    library : PrimitiveLibrary
        The modes.
    rate_hz : float
        Nominal frame rate.

    """

    name: str
    track: SkeletonTrack
    truth: np.ndarray
    phase: np.ndarray
    library: object
    rate_hz: float


def generator_streams(library, rates, n_streams, seed, config=None, reaches=None):
    """
    Minimum-jerk streams to the library's targets, each sampled at every rate.

    Parameters
    ----------
    library : PrimitiveLibrary
        The modes (their targets are the reach targets).
    rates : sequence of float
        Frame rates (Hz).
    n_streams : int
        Number of scenarios (subjects).
    seed : int
        Scenario i is drawn from ``default_rng([seed, i])``.
    config : MinJerkConfig, optional
        Ranges of the generator.
    reaches : int, optional
        Keep only the first reaches of each scenario (quick runs).

    Returns
    -------
    list of EvaluationStream

    """
    out = []
    for i in range(int(n_streams)):
        scenario = draw_scenario(library.targets, np.random.default_rng([int(seed), i]),
                                 config)
        if reaches is not None:
            scenario = shortened(scenario, reaches)
        for rate in rates:
            stream = scenario_track(scenario, rate)
            out.append(EvaluationStream(
                name='minjerk%d (H %.2f m, noise %.1f cm)' % (
                    i, scenario.height_m, 100 * scenario.noise_std_m),
                track=stream.track, truth=stream.truth, phase=stream.phase, library=library,
                rate_hz=float(rate)))
    return out


def clip_labels(n_frames, segment):
    """
    Truth and phase of one annotated reach clip.

    Parameters
    ----------
    n_frames : int
        Frames of the clip.
    segment : dict
        Its entry of ``segments.json``.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        ``0`` from ``outward_start_frame`` up to ``hold_end_frame`` (exclusive), else
        ``REST_LABEL``; phases outward / hold / return (up to ``return_end_frame``,
        inclusive) / rest.

    """
    start, end = int(segment['outward_start_frame']), int(segment['outward_end_frame'])
    hold_end = int(segment['hold_end_frame'])
    back = int(segment.get('return_end_frame', n_frames - 1))
    k = np.arange(n_frames)
    truth = np.where((k >= start) & (k < hold_end), 0, REST_LABEL)
    phase = np.full(n_frames, PHASE_REST)
    phase[(k >= start) & (k < end)] = PHASE_OUTWARD
    phase[(k >= end) & (k < hold_end)] = PHASE_HOLD
    phase[(k >= hold_end) & (k <= back)] = PHASE_RETURN
    return truth, phase


def real_groups(names, group_size=REAL_GROUP_SIZE):
    """
    Split clips into groups of distinct clips: group g takes clips g, g + G, g + 2G, ... (mod N).

    Parameters
    ----------
    names : sequence of str
        The clips, sorted (so that neighbours share a direction and a group mixes them).
    group_size : int
        Clips per group.

    Returns
    -------
    list of list of str
        ``G = ceil(N / group_size)`` groups; every clip is in one at least.

    """
    n = len(names)
    groups = -(-n // int(group_size))
    return [[names[(g + groups * j) % n] for j in range(int(group_size))]
            for g in range(groups)]


def held_hand(hand, segment, start=0):
    """
    Where the hand holds in a clip, in the body frame the recognizer sees.

    The median over the hold (``outward_end_frame`` to ``hold_end_frame``) of the
    shoulder-relative hand of :func:`~ocr_nodes.core.recognition.offline.track_observations`
    of the stream, whose body frame turns with the shoulder line. ``segments.json``'s
    ``hand_endpoint_body_m`` is in the frame of the rest pose; the shoulder line of these
    clips turns by up to 124 degrees, and the two differ by 2-22 cm at the hold, which a
    recognizer whose modes plan to their targets cannot absorb and a nearest-target rule can.

    Parameters
    ----------
    hand : numpy.ndarray, shape (T, 3)
        Observed hand of the stream (``TrackObservations.hand``).
    segment : dict
        The clip's ``segments.json`` entry.
    start : int
        Frame of the stream where the clip starts.

    Returns
    -------
    numpy.ndarray, shape (3,)

    """
    frames = slice(start + int(segment['outward_end_frame']),
                   start + int(segment['hold_end_frame']) + 1)
    return np.nanmedian(hand[frames], axis=0)


def clip_library(names, targets, template):
    """
    Library of one reach per clip, with the clips' targets.

    Parameters
    ----------
    names : sequence of str
        Clips, in mode order.
    targets : sequence of array_like
        The target of each clip (:func:`held_hand`), body frame (m).
    template : PrimitiveLibrary
        Library whose subject, switching model and first mode's weights are used.

    Returns
    -------
    PrimitiveLibrary

    """
    data = library_to_dict(template)
    first = data['library']['modes'][0]
    modes = []
    for name, target in zip(names, targets):
        mode = {key: value for key, value in first.items() if key not in ('name', 'target_m')}
        mode['name'] = pathlib.Path(name).stem
        mode['target_m'] = [float(v) for v in target]
        modes.append(mode)
    data['library']['modes'] = modes
    data['library']['name'] = 'clips'
    return library_from_dict(data, source='clip library')


def real_streams(folder, template, rates=(REAL_RATE_HZ,), group_size=REAL_GROUP_SIZE,
                 groups=None):
    """
    Streams of concatenated real reach clips.

    Each clip after the first is translated so that its first shoulder position is that of
    the group's first clip (the clips share the actor but not the floor position).

    Parameters
    ----------
    folder : str or pathlib.Path
        Clips with ``segments.json``.
    template : PrimitiveLibrary
        Weights, subject and switching of the clip libraries (:func:`clip_library`).
    rates : sequence of float
        Rates; each is rounded to ``REAL_RATE_HZ`` over a whole number n, every n-th frame
        (7 and 7.5 Hz: every 4th frame, 7.5 Hz).
    group_size : int
        Clips per stream.
    groups : int, optional
        Only the first groups (quick runs).

    Returns
    -------
    list of EvaluationStream

    Raises
    ------
    ValueError
        No annotations.

    """
    folder = pathlib.Path(folder)
    entries = read_segments(folder)
    if not entries:
        raise ValueError('%s: no segments.json with clips' % folder)
    segments = {e['clip']: e for e in entries if (folder / e['clip']).is_file()}
    steps = [max(1, int(round(REAL_RATE_HZ / float(rate)))) for rate in rates]
    out = []
    chosen = real_groups(sorted(segments), group_size)
    for g, names in enumerate(chosen[:groups] if groups is not None else chosen):
        positions, truth, phase, joint_names, origin = [], [], [], None, None
        for mode, name in enumerate(names):
            track = read_mocap_csv(folder / name)
            if joint_names is None:
                joint_names = track.joint_names
                origin = track.joint('r_shoulder')[0]
            shift = origin - track.joint('r_shoulder')[0]
            positions.append(track.positions[:, [track.joint_names.index(j)
                                                 for j in joint_names]] + shift)
            t, p = clip_labels(len(track), segments[name])
            truth.append(np.where(t >= 0, mode, REST_LABEL))
            phase.append(p)
        positions, truth, phase = (np.concatenate(a) for a in (positions, truth, phase))
        tracks = {}
        for step in sorted(set(steps) | {1}):
            pos = positions[::step]
            times = np.arange(pos.shape[0]) * step / REAL_RATE_HZ
            tracks[step] = SkeletonTrack(
                times=times, stamps=times, joint_names=joint_names, positions=pos,
                confidences=np.full(pos.shape[:2], np.nan), body_id='0', frame_id='mocap',
                topic=str(folder))
        hand = track_observations(tracks[1]).hand
        starts = np.cumsum([0] + [int(segments[name]['frames']) for name in names])
        library = clip_library(names, [held_hand(hand, segments[name], start)
                                       for name, start in zip(names, starts)], template)
        for step in steps:
            track = tracks[step]
            out.append(EvaluationStream(
                name='real%d (%s)' % (g, ', '.join(library.mode_names)), track=track,
                truth=truth[::step], phase=phase[::step], library=library,
                rate_hz=REAL_RATE_HZ / step))
    return out


def rest_index_of(mode_names, library):
    """
    Index of the recognizer's rest mode, or None when it has none.

    Parameters
    ----------
    mode_names : sequence of str
        The recognizer's modes.
    library : PrimitiveLibrary
        The library it was built from.

    Returns
    -------
    int or None
        ``K`` when the modes are the library's K modes followed by ``REST_MODE``.

    """
    k = library.n_modes
    names = tuple(mode_names)
    if len(names) == k + 1 and names[k] == REST_MODE and REST_MODE not in library.mode_names:
        return k
    return None


def _summary(per_seed):
    out = {}
    for key in SCORE_KEYS + ('latency_s_median', 'latency_s_p90', 'rest_rejected',
                             'rest_reinitialised', 'undetected_onsets'):
        values = [r[key] for r in per_seed if r[key] is not None]
        out[key] = float(np.mean(values)) if values else None
    out['accuracy_spread'] = spread([r['accuracy'] if r['accuracy'] is not None else np.nan
                                     for r in per_seed])
    out['onsets'] = per_seed[0]['onsets']
    out['latency_s'] = [v for r in per_seed for v in r['latency_s']]
    out.update(_position_counts(per_seed))
    return out


def _position_counts(scores):
    """Outward frames right and scored by position, summed over runs (or {})."""
    counted = [s for s in scores if s.get('outward_frames') is not None]
    if not counted:
        return {}
    return {key: np.sum([s[key] for s in counted], axis=0).astype(int).tolist()
            for key in ('outward_right', 'outward_frames')}


def evaluate_stream(stream, particles, seeds, baseline_config=None, progress=None,
                    config=None, state_known=False, references=False):
    """
    Recognizer (one run per seed) and baseline on one stream, scored.

    Parameters
    ----------
    stream : EvaluationStream
        The stream.
    particles : int
        Particles of the recognizer.
    seeds : sequence of int
        Filter seeds.
    baseline_config : BaselineConfig, optional
        Settings of the baseline.
    progress : callable, optional
        ``progress(message)`` after each run.
    config : RecognizerConfig, optional
        The recognizer's settings (default: the defaults); ``particles`` replaces its
        ``n_particles``.
    state_known : bool
        Also run the state-known recognizer
        (:func:`~ocr_nodes.core.recognition.oracle.state_known_run`, same settings).
    references : bool
        Also score the minimum-jerk path reference
        (:func:`~ocr_nodes.core.recognition.references.minjerk_path`, the baseline's answer
        off outward frames) and the onset ceiling
        (:func:`~ocr_nodes.core.recognition.references.onset_ceiling`).

    Returns
    -------
    dict
        ``name``, ``rate_hz``, ``frames``, ``modes`` (the recognizer's), ``rest_mode``
        (bool), ``recognizer`` (means over seeds, ``accuracy_spread`` = max - min,
        ``per_seed``), ``baseline`` (its scores), ``step_ms_median``; with
        ``state_known`` also ``state_known`` (its scores; ``one_step_accuracy``: the
        share of scored outward frames whose best one-frame prediction is the true mode's;
        ``turning``: :func:`~ocr_nodes.core.recognition.oracle.turning_samples`); with
        ``references`` also ``minjerk_path`` (its scores) and ``onset_ceiling``.

    """
    movement = stream.phase == PHASE_OUTWARD
    settled = stream.phase == PHASE_HOLD
    config = replace(RecognizerConfig() if config is None else config,
                     n_particles=int(particles))
    per_seed, steps, names = [], [], None
    for seed in seeds:
        run = recognize_track(stream.track, stream.library, config, seed=int(seed))
        names = run.mode_names
        rest = rest_index_of(names, stream.library)
        per_seed.append(evaluation_scores(
            run.map_index, stream.truth, run.times, movement=movement, settled=settled,
            probabilities=run.probabilities, rest_index=rest, rejected=run.rejected,
            reinitialised=run.reinitialised))
        steps.append(float(np.median(run.step_time_ms)))
        if progress is not None:
            progress('%s %g Hz seed %d: accuracy %s'
                     % (stream.name, stream.rate_hz, seed, per_seed[-1]['accuracy']))
    rest = rest_index_of(names, stream.library)
    obs = track_observations(stream.track)
    base_map = nearest_target_map(obs.times, obs.hand, stream.library.targets,
                                  baseline_config, with_rest=rest is not None)
    baseline = evaluation_scores(base_map, stream.truth, obs.times, movement=movement,
                                 settled=settled, rest_index=rest)
    recognizer = _summary(per_seed)
    recognizer['per_seed'] = per_seed
    recognizer['seeds'] = [int(s) for s in seeds]
    row = {'name': stream.name, 'rate_hz': stream.rate_hz, 'frames': int(stream.truth.size),
           'modes': list(names), 'rest_mode': rest is not None, 'particles': int(particles),
           'recognizer': recognizer, 'baseline': baseline,
           'step_ms_median': float(np.median(steps))}
    if references:
        from ocr_nodes.core.recognition.references import minjerk_path, onset_ceiling
        hand = np.asarray(obs.hand, dtype=float)
        path_map = minjerk_path(obs.times, hand, stream.library.targets, stream.phase,
                                base_map)
        row['minjerk_path'] = evaluation_scores(path_map, stream.truth, obs.times,
                                                movement=movement, settled=settled,
                                                rest_index=rest)
        row['onset_ceiling'] = onset_ceiling(obs.times, stream.truth, stream.phase, hand)
    if state_known:
        from ocr_nodes.core.recognition.oracle import (state_known_recognizer,
                                                       state_known_run, turning_samples)
        known = state_known_recognizer(stream.track, stream.library, config)
        run = state_known_run(stream.track, stream.library, recognizer=known)
        row['state_known'] = evaluation_scores(
            run.map_index, stream.truth, run.times, movement=movement, settled=settled,
            probabilities=run.probabilities, rest_index=rest)
        scored = movement & run.scored
        row['state_known']['one_step_accuracy'] = (
            float(np.mean(run.one_step_index[scored] == stream.truth[scored]))
            if np.any(scored) else None)
        row['state_known']['turning'] = turning_samples(stream.track, stream.library,
                                                        stream.truth, movement,
                                                        recognizer=known)
        if progress is not None:
            progress('%s %g Hz state-known: accuracy %s'
                     % (stream.name, stream.rate_hz, row['state_known']['accuracy']))
    return row


def _mean(values):
    values = [v for v in values if v is not None]
    return float(np.mean(values)) if values else None


def pooled(rows):
    """
    Per rate: scores averaged over streams, latencies pooled.

    Parameters
    ----------
    rows : list of dict
        Results of :func:`evaluate_stream`.

    Returns
    -------
    dict
        Rate (str) -> ``{'streams', 'recognizer': {...}, 'baseline': {...}}`` (and
        ``'state_known'`` where every row has it) with the means of ``SCORE_KEYS`` (and
        the recognizer's mean ``accuracy_spread``, the state-known one's
        ``one_step_accuracy`` and ``turning``, :func:`oracle.turning_summary` of the
        streams' frames together), the median and p90 of all detected onset latencies, onsets
        and undetected onsets; ``onset_ceiling`` (means over streams) where every row has it.

    """
    out = {}
    for rate in sorted({r['rate_hz'] for r in rows}):
        block = [r for r in rows if r['rate_hz'] == rate]
        entry = {'streams': len(block)}
        for who in [w for w in WHO if all(w in r for r in block)]:
            scores = [r[who] for r in block]
            summary = {}
            keys = SCORE_KEYS + (('accuracy_spread', 'rest_rejected', 'rest_reinitialised')
                                 if who == 'recognizer' else ('one_step_accuracy',)
                                 if who == 'state_known' else ())
            for key in keys:
                values = [s[key] for s in scores if s.get(key) is not None]
                summary[key] = float(np.mean(values)) if values else None
            lat = np.array([v for s in scores for v in s['latency_s'] if v is not None])
            summary['onsets'] = int(sum(s['onsets'] for s in scores))
            summary['undetected_onsets'] = float(sum(s['undetected_onsets'] for s in scores))
            summary['latency_s_median'] = float(np.median(lat)) if lat.size else None
            summary['latency_s_p90'] = float(np.percentile(lat, 90)) if lat.size else None
            summary.update(_position_counts(scores))
            if who == 'state_known':
                from ocr_nodes.core.recognition.oracle import TURNING_KEYS, turning_summary
                summary['turning'] = turning_summary(
                    {key: [v for s in scores for v in s['turning'][key]]
                     for key in TURNING_KEYS})
            entry[who] = summary
        ceilings = [r['onset_ceiling'] for r in block if 'onset_ceiling' in r]
        if len(ceilings) == len(block):
            entry['onset_ceiling'] = {
                w: {key: _mean([c[w][key] for c in ceilings])
                    for key in ('share', 'ceiling', 'travel_m_median')}
                for w in ceilings[0]}
        out['%g' % rate] = entry
    return out
