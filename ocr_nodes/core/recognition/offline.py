"""
Offline recognition of a recorded skeleton track (thesis sec. 4.3 set-up).

From a :class:`~ocr_nodes.core.files.bags.SkeletonTrack`: the body frame and the shoulder-relative
hand (sec. 3.2, :mod:`ocr_nodes.core.tracking.bodyframe`), the limb lengths measured on the track
(the thesis builds the observation function g from the tracker's limb lengths), a subject
height from them through Winter's fractions (L1 + L2 = 0.44 H), then the same
:class:`~ocr_nodes.core.recognition.recognizer.Recognizer` as online, frame by frame. With a
ground-truth stream the per-frame truth and the scores of
:mod:`ocr_nodes.core.recognition.metrics`.
"""
from dataclasses import dataclass, replace

import numpy as np

from ocr_nodes.core.files.figures import pyplot
from ocr_nodes.core.recognition.metrics import score
from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig
from ocr_nodes.core.tracking.bodyframe import arm_points
from ocr_nodes.core.tracking.ingest import body_seed, track_observations as online_observations
from ocr_nodes.core.tracking.subject import ARM_LENGTH_FRACTION, limb_lengths


@dataclass(frozen=True)
class TrackObservations:
    """
    Recognizer input extracted from a track.

    Attributes
    ----------
    times : numpy.ndarray, shape (T,)
        Frame times from the first frame (s), from the header stamps.
    hand : numpy.ndarray, shape (T, 3)
        Hand relative to the shoulder in the body frame (NaN rows = missing).
    upper_arm_m, lower_arm_m : float
        Median shoulder-elbow and elbow-hand distances over the track (NaN if never seen).
    height_m : float
        Body height implied by the arm length (L1 + L2 = 0.44 H), NaN if unknown.
    frame_source : str
        Joints that fixed the body heading ('shoulders', 'neck', 'torso', 'tracker').

    """

    times: np.ndarray
    hand: np.ndarray
    upper_arm_m: float
    lower_arm_m: float
    height_m: float
    frame_source: str


def track_observations(track, side='r'):
    """
    Shoulder-relative hand positions in the body frame, and limb lengths, from a track.

    Parameters
    ----------
    track : SkeletonTrack
        Track read by :func:`ocr_nodes.core.files.bags.read_skeleton_bag`.
    side : {'r', 'l'}
        Arm to use.

    Returns
    -------
    TrackObservations

    """
    points, frame = arm_points(track, side=side)
    # the observations themselves come from the online path (frame gate, per-frame body
    # frame, IK), exactly what the recognizer node computes from the same messages
    stamps, hand = online_observations(track, side=side)
    times = stamps - stamps[0]
    # the limbs and the height by the rule of the estimator's subject (tracking.subject)
    upper_m, lower_m = limb_lengths(points)
    height = (upper_m + lower_m) / ARM_LENGTH_FRACTION
    return TrackObservations(times=times, hand=hand, upper_arm_m=upper_m,
                             lower_arm_m=lower_m, height_m=float(height),
                             frame_source=frame.source)


def align_labels(frame_times, label_times, label_modes, mode_names, tolerance_s=None):
    """
    Ground-truth mode index per frame: the label nearest in time.

    Parameters
    ----------
    frame_times : array_like, shape (T,)
        Bag times of the frames (s from bag start, ``SkeletonTrack.times``).
    label_times : array_like, shape (L,)
        Bag times of the labels (s from bag start).
    label_modes : sequence of str
        Label per time.
    mode_names : sequence of str
        The library's modes (index order).
    tolerance_s : float, optional
        Largest accepted time difference (default: half the median frame interval).

    Returns
    -------
    numpy.ndarray of int, shape (T,)
        Mode index, or -1 where no label is close enough or the name is not in the library.

    """
    frame_times = np.asarray(frame_times, dtype=float)
    label_times = np.asarray(label_times, dtype=float)
    truth = np.full(frame_times.size, -1, dtype=int)
    if label_times.size == 0 or frame_times.size == 0:
        return truth
    if tolerance_s is None:
        tolerance_s = (0.5 * float(np.median(np.diff(frame_times)))
                       if frame_times.size > 1 else 0.05)
    order = np.argsort(label_times)
    label_times = label_times[order]
    modes = [label_modes[i] for i in order]
    index = {name: k for k, name in enumerate(mode_names)}
    pos = np.clip(np.searchsorted(label_times, frame_times), 1, label_times.size - 1) \
        if label_times.size > 1 else np.zeros(frame_times.size, dtype=int)
    if label_times.size > 1:
        left = pos - 1
        nearer_left = (np.abs(frame_times - label_times[left])
                       <= np.abs(label_times[pos] - frame_times))
        pos = np.where(nearer_left, left, pos)
    close = np.abs(label_times[pos] - frame_times) <= tolerance_s + 1e-9
    for k in np.flatnonzero(close):
        truth[k] = index.get(modes[pos[k]], -1)
    return truth


@dataclass(frozen=True)
class RecognitionRun:
    """
    Result of :func:`recognize_track`.

    Attributes
    ----------
    mode_names : tuple of str
        Modes in index order.
    times : numpy.ndarray, shape (T,)
        Frame times (s).
    probabilities : numpy.ndarray, shape (T, K)
        Posterior per frame, eq. (4.11).
    map_index : numpy.ndarray of int, shape (T,)
        MAP mode per frame.
    ess, log_likelihood, step_time_ms : numpy.ndarray, shape (T,)
        Per-frame filter diagnostics.
    prediction_only, reinitialised : numpy.ndarray of bool, shape (T,)
        Per-frame flags.
    states : numpy.ndarray, shape (T, 2 nq)
        State estimates, eq. (4.10).
    truth : numpy.ndarray of int or None
        Ground-truth mode index per frame (-1 = unlabelled), when the bag has labels.
    subject : dict
        Height and mass used and the limb lengths measured.
    particles : int
        Number of particles.
    seed : int or None
        Seed of the filter's generator.
    rejected : numpy.ndarray of bool, shape (T,) or None
        Frames whose observation was present but gated out as an outlier.

    """

    mode_names: tuple
    times: np.ndarray
    probabilities: np.ndarray
    map_index: np.ndarray
    ess: np.ndarray
    log_likelihood: np.ndarray
    step_time_ms: np.ndarray
    prediction_only: np.ndarray
    reinitialised: np.ndarray
    states: np.ndarray
    truth: np.ndarray
    subject: dict
    particles: int
    seed: int = None
    rejected: np.ndarray = None

    def scores(self, window_frames=2):
        """
        Frame-level scores against the ground truth (None without labels).

        Parameters
        ----------
        window_frames : int
            Switch neighbourhood for boundary errors.

        Returns
        -------
        dict or None
            None without ground truth, or when no frame is labelled with a mode of the
            library (an accuracy over no frame is undefined).

        """
        if self.truth is None or not np.any(self.truth >= 0):
            return None
        return score(self.map_index, self.truth, len(self.mode_names), times=self.times,
                     window_frames=window_frames)

    def timing(self):
        """Return step-time statistics (ms) over the frames after the first."""
        return timing_stats(self.step_time_ms[1:] if self.step_time_ms.size > 1
                            else self.step_time_ms)

    def to_dict(self):
        """
        JSON-ready summary: modes, per-frame t / probabilities / map (and truth), timing.

        Returns
        -------
        dict

        """
        def _list(a, digits=None):
            a = np.asarray(a, dtype=float)
            if digits is not None:
                a = np.round(a, digits)
            return [None if not np.isfinite(v) else float(v) for v in a.ravel()] \
                if a.ndim == 1 else [[float(v) for v in row] for row in a]

        out = {
            'modes': list(self.mode_names),
            'particles': int(self.particles),
            'seed': self.seed,
            'subject': dict(self.subject),
            'n_frames': int(self.times.size),
            'frames': {
                't': _list(self.times, 6),
                'probabilities': _list(self.probabilities, 6),
                'map': [int(v) for v in self.map_index],
                'map_mode': [self.mode_names[int(v)] for v in self.map_index],
                'ess': _list(self.ess, 2),
                'log_likelihood': _list(self.log_likelihood, 4),
                'prediction_only': [bool(v) for v in self.prediction_only],
                'reinitialised': [bool(v) for v in self.reinitialised],
            },
            'step_time_ms': self.timing(),
            'prediction_only_frames': int(self.prediction_only.sum()),
            'reinitialisations': int(self.reinitialised.sum()),
        }
        if self.truth is not None:
            out['frames']['truth'] = [int(v) for v in self.truth]
            out['frames']['truth_mode'] = [self.mode_names[int(v)] if v >= 0 else None
                                           for v in self.truth]
            sc = self.scores()
            if sc is not None:
                out['accuracy'] = sc['accuracy']
                out['scores'] = sc
        return out


def timing_stats(step_time_ms):
    """
    Median, p90, p99, mean and max of step times.

    Parameters
    ----------
    step_time_ms : array_like
        Step times (ms).

    Returns
    -------
    dict

    """
    a = np.asarray(step_time_ms, dtype=float)
    a = a[np.isfinite(a)]
    if a.size == 0:
        return {'median': None, 'p90': None, 'p99': None, 'mean': None, 'max': None}
    return {'median': float(np.median(a)), 'p90': float(np.percentile(a, 90)),
            'p99': float(np.percentile(a, 99)), 'mean': float(np.mean(a)),
            'max': float(np.max(a)), 'n': int(a.size)}


def config_for_track(config, obs):
    """
    Return ``config`` with the subject height of the tracked limbs (sec. 4.3), unless it fixes one.

    Parameters
    ----------
    config : RecognizerConfig
        Settings; a set ``height_m`` is kept.
    obs : TrackObservations
        The track's limb lengths (:func:`track_observations`).

    Returns
    -------
    RecognizerConfig
        ``height_m`` = the track's, to a millimetre, when it is known and 1-2.5 m.

    """
    if (config.height_m is None and np.isfinite(obs.height_m)
            and 1.0 < obs.height_m < 2.5):
        return replace(config, height_m=round(float(obs.height_m), 3))
    return config


def recognize_track(track, library, config=None, rng=None, labels=None, seed=None,
                    use_track_lengths=True, recognizer=None, progress=None):
    """
    Run the recognizer over a whole track.

    Parameters
    ----------
    track : SkeletonTrack
        The skeleton stream.
    library : PrimitiveLibrary
        Modes.
    config : RecognizerConfig, optional
        Settings; its ``height_m`` (if set) overrides the track's limb lengths.
    rng : numpy.random.Generator, optional
        Filter randomness (default ``default_rng(body_seed(seed, track.body_id))``, as the
        recognizer node seeds the same body).
    labels : (times, modes), optional
        Ground truth from :func:`ocr_nodes.core.files.bags.read_labels`.
    seed : int, optional
        Recorded in the result (and used when ``rng`` is None).
    use_track_lengths : bool
        Derive the subject height from the tracked arm length (sec. 4.3) unless the config
        fixes it.
    recognizer : Recognizer, optional
        A prebuilt recognizer to reuse (its subject model is kept; it is reset first).
    progress : callable, optional
        ``progress(done, total)`` after each frame (e.g. a progress line on a terminal).

    Returns
    -------
    RecognitionRun

    """
    config = RecognizerConfig() if config is None else config
    obs = track_observations(track)
    if use_track_lengths:
        config = config_for_track(config, obs)
    if recognizer is None:
        rng = (np.random.default_rng(body_seed(seed or 0, track.body_id))
               if rng is None else rng)
        recognizer = Recognizer(library, config, rng)
    recognizer.reset()
    if progress is None:
        results = recognizer.run(obs.times, obs.hand)
    else:
        results = []
        hand = np.asarray(obs.hand, dtype=float)
        for k, (t, y) in enumerate(zip(obs.times, hand)):
            results.append(recognizer.step(t, y))
            progress(k + 1, len(hand))
    truth = None
    if labels is not None:
        truth = align_labels(track.times, labels[0], labels[1], recognizer.mode_names)
    subject = {'height_m': recognizer.height_m, 'mass_kg': recognizer.mass_kg,
               'tracked_upper_arm_m': obs.upper_arm_m, 'tracked_lower_arm_m': obs.lower_arm_m,
               'tracked_height_m': obs.height_m, 'body_frame_source': obs.frame_source}
    return RecognitionRun(
        mode_names=recognizer.mode_names, times=obs.times,
        probabilities=np.array([r.probabilities for r in results]),
        map_index=np.array([r.map_index for r in results], dtype=int),
        ess=np.array([r.ess for r in results]),
        log_likelihood=np.array([r.log_likelihood for r in results]),
        step_time_ms=np.array([r.step_time_ms for r in results]),
        prediction_only=np.array([r.prediction_only for r in results]),
        reinitialised=np.array([r.reinitialised for r in results]),
        states=np.array([r.state_estimate for r in results]),
        truth=truth, subject=subject, particles=recognizer.filter.n_particles, seed=seed,
        rejected=np.array([r.rejected for r in results], dtype=bool))


def plot_run(run, path, title=None):
    """
    Posterior mode probabilities over time with the ground truth (like Figs. 4.3-4.4).

    Parameters
    ----------
    run : RecognitionRun
        A recognition result.
    path : str
        Image file to write (format from the extension).
    title : str, optional
        Figure title.

    """
    plt = pyplot()
    k = len(run.mode_names)
    fig, axes = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True,
                             gridspec_kw={'height_ratios': [3, 1]})
    ax = axes[0]
    for i, name in enumerate(run.mode_names):
        ax.plot(run.times, run.probabilities[:, i], lw=1.4, label='P(m=%d) %s' % (i + 1, name))
    ax.set_ylabel('posterior probability (4.11)')
    ax.set_ylim(-0.03, 1.03)
    ax.legend(loc='upper right', fontsize=7, ncol=2)
    ax.grid(alpha=0.3)
    ax2 = axes[1]
    ax2.step(run.times, run.map_index + 1, where='post', color='tab:red', lw=1.2,
             label='MAP mode')
    sc = run.scores()
    if run.truth is not None:
        truth = np.where(run.truth >= 0, run.truth + 1, np.nan)
        ax2.step(run.times, truth, where='post', color='tab:blue', lw=2.2, alpha=0.6,
                 label='ground truth')
    if sc is not None:
        ax.set_title((title or '') + '  accuracy %.1f %%' % (100 * sc['accuracy']))
    elif title:
        ax.set_title(title)
    ax2.set_yticks(range(1, k + 1))
    ax2.set_ylabel('mode')
    ax2.set_xlabel('time (s)')
    ax2.legend(loc='upper right', fontsize=7)
    ax2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
