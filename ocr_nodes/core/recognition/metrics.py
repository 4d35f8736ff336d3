"""
Frame-level scores of a mode recognizer against ground truth (thesis sec. 4.3).

The thesis scores the MAP mode of each frame (eq. (4.11)) against a manual segmentation:
"mode was correctly estimated 86 percent of the time", errors "almost entirely confined to
the segmentation boundaries". These functions compute that accuracy, the confusion matrix,
how many errors lie within a few frames of a true switch, and the switch-detection latency
(frames from a true switch until the MAP mode first equals the new mode).
"""
import numpy as np


def accuracy(predicted, truth):
    """
    Share of frames whose predicted mode equals the true one.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame; frames with ``truth < 0`` (unlabelled) are ignored.

    Returns
    -------
    float
        Accuracy in [0, 1] (NaN when no frame is labelled).

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    labelled = truth >= 0
    if not np.any(labelled):
        return float('nan')
    return float(np.mean(predicted[labelled] == truth[labelled]))


def confusion_matrix(predicted, truth, n_modes):
    """
    Confusion counts ``C[i, j]`` = frames of true mode i predicted as mode j.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame (``truth < 0`` ignored).
    n_modes : int
        Number of modes K.

    Returns
    -------
    numpy.ndarray of int, shape (K, K)

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    keep = (truth >= 0) & (predicted >= 0)
    counts = np.zeros((n_modes, n_modes), dtype=int)
    np.add.at(counts, (truth[keep], predicted[keep]), 1)
    return counts


def switch_frames(truth):
    """
    Frames at which the true mode changes (the first frame of each new segment).

    Parameters
    ----------
    truth : array_like of int, shape (T,)
        True mode per frame.

    Returns
    -------
    numpy.ndarray of int

    """
    truth = np.asarray(truth, dtype=int)
    return np.flatnonzero(truth[1:] != truth[:-1]) + 1


def frames_from_switch(truth):
    """
    Distance (in frames) of every frame from the nearest true switch.

    Parameters
    ----------
    truth : array_like of int, shape (T,)
        True mode per frame.

    Returns
    -------
    numpy.ndarray, shape (T,)
        ``min_s |k - s|`` over switch frames s (``inf`` when there is no switch). Frame s
        itself (the first frame of the new mode) has distance 0, the frame before it 1.

    """
    truth = np.asarray(truth, dtype=int)
    switches = switch_frames(truth)
    k = np.arange(truth.size)
    if switches.size == 0:
        return np.full(truth.size, np.inf)
    return np.min(np.abs(k[:, None] - switches[None, :]), axis=1).astype(float)


def switch_latencies(predicted, truth):
    """
    Count the frames from every true switch to its detection (the latency).

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        Mode indices per frame.

    Returns
    -------
    numpy.ndarray, shape (S,)
        For the switch at frame s into mode m: the smallest ``d >= 0`` with
        ``predicted[s + d] == m`` before the next switch; NaN if never detected. A switch
        anticipated by the recognizer has latency 0.

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    switches = switch_frames(truth)
    ends = np.r_[switches[1:], truth.size]
    out = np.full(switches.size, np.nan)
    for n, (s, end) in enumerate(zip(switches, ends)):
        hits = np.flatnonzero(predicted[s:end] == truth[s])
        if hits.size:
            out[n] = hits[0]
    return out


def score(predicted, truth, n_modes, times=None, window_frames=2):
    """
    All frame-level scores in one dictionary.

    Parameters
    ----------
    predicted, truth : array_like of int, shape (T,)
        MAP mode and true mode per frame (``truth < 0`` = unlabelled, ignored).
    n_modes : int
        Number of modes K.
    times : array_like, shape (T,), optional
        Frame times (s), to express latencies in seconds.
    window_frames : int
        Errors within this many frames of a true switch count as boundary errors.

    Returns
    -------
    dict
        ``accuracy``, ``frames``, ``errors``, ``errors_near_switch`` (within the window),
        ``errors_far_from_switch`` (the rest), of which ``errors_at_start`` lie within the
        window of the first frame (the filter starts without knowing the mode) and
        ``errors_elsewhere`` do not, ``accuracy_away_from_switches`` (frames farther than
        the window from a switch), ``confusion`` (K x K list), ``switches``,
        ``latency_frames`` (list, None = undetected), ``latency_frames_median``,
        ``latency_frames_max``, ``undetected_switches`` and, with ``times``,
        ``latency_s_median`` and ``latency_s_max``.

    """
    predicted = np.asarray(predicted, dtype=int)
    truth = np.asarray(truth, dtype=int)
    labelled = truth >= 0
    wrong = (predicted != truth) & labelled
    distance = frames_from_switch(np.where(labelled, truth, -1))
    near = distance <= window_frames
    start = np.arange(truth.size) <= window_frames
    lat = switch_latencies(predicted, truth)
    detected = lat[np.isfinite(lat)]
    out = {
        'accuracy': accuracy(predicted, truth),
        'frames': int(labelled.sum()),
        'errors': int(wrong.sum()),
        'errors_near_switch': int((wrong & near).sum()),
        'errors_far_from_switch': int((wrong & ~near).sum()),
        'errors_at_start': int((wrong & ~near & start).sum()),
        'errors_elsewhere': int((wrong & ~near & ~start).sum()),
        'accuracy_away_from_switches': accuracy(predicted[~near], truth[~near]),
        'window_frames': int(window_frames),
        'confusion': confusion_matrix(predicted, truth, n_modes).tolist(),
        'switches': int(lat.size),
        'latency_frames': [None if not np.isfinite(v) else int(v) for v in lat],
        'latency_frames_median': float(np.median(detected)) if detected.size else None,
        'latency_frames_max': float(np.max(detected)) if detected.size else None,
        'undetected_switches': int(np.count_nonzero(~np.isfinite(lat))),
    }
    if times is not None and detected.size:
        dt = float(np.median(np.diff(np.asarray(times, dtype=float))))
        out['latency_s_median'] = float(np.median(detected)) * dt
        out['latency_s_max'] = float(np.max(detected)) * dt
    return out
