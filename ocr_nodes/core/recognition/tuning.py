"""
Observation and process noise of the recognizer by maximum likelihood (thesis sec. 4.2).

The switching chain's mean dwell tau (eq. (4.2), ``mean_dwell_steps``) and the form of the
likelihood (``likelihood``: Gaussian + uniform outliers, Student t, Gaussian) can be chosen
the same way: all are densities of the same observations.

The particle filter estimates the marginal likelihood of the data as it goes:
log p(y_1:T) = sum_k log p(y_k | y_1:k-1), each term reported by
:meth:`~ocr_nodes.core.recognition.recognizer.Recognizer.step` (``log_likelihood``). For a
grid of settings of Sigma_n (``obs_std_m``) and Sigma_w (``process_std_q``,
``process_std_qd``) the filter is run over the same streams with the same seed (common
random numbers, so that the grid's differences are not seed noise) and the setting of the
largest total is taken. A frame the filter rejects (or re-initialises on) has no term of its
own; it is scored with the likelihood's outlier floor, log(outlier_prob / outlier_volume),
the density the mixture likelihood gives any point, so that a setting cannot gain by
rejecting the frames it explains badly. Missing frames score nothing under every setting.
"""
from dataclasses import replace
import itertools
import math

import numpy as np
from ocr_nodes.core.recognition.filter import LIKELIHOODS
from ocr_nodes.core.recognition.recognizer import Recognizer, RecognizerConfig

#: RecognizerConfig fields the grid may vary: Sigma_n, Sigma_w, tau of eq. (4.2), p(y | x)
NOISE_FIELDS = ('obs_std_m', 'process_std_q', 'process_std_qd', 'mean_dwell_steps',
                'likelihood')


def outlier_floor(config):
    """
    Log density of the likelihood's uniform outlier component, scored for rejected frames.

    Parameters
    ----------
    config : RecognizerConfig
        Its ``outlier_prob`` and ``outlier_volume_m3``.

    Returns
    -------
    float

    """
    return math.log(float(config.outlier_prob) / float(config.outlier_volume_m3))


def stream_log_likelihood(results, floor):
    """
    Total log p(y_1:T) of one run, rejected frames scored at ``floor``.

    Parameters
    ----------
    results : sequence of StepResult
        One run of the recognizer.
    floor : float
        Score of a rejected or re-initialised frame (:func:`outlier_floor`).

    Returns
    -------
    total : float
        Sum over the frames with an observation.
    scored : int
        Frames scored.
    rejected : int
        Frames scored at the floor.

    """
    total, scored, rejected = 0.0, 0, 0
    for r in results:
        if r.initialised:
            continue
        if r.rejected or r.reinitialised:
            total += floor
            scored += 1
            rejected += 1
        elif math.isfinite(r.log_likelihood):
            total += float(r.log_likelihood)
            scored += 1
    return total, scored, rejected


def noise_grid_search(streams, library, grid, config=None, seed=0):
    """
    Run the recognizer for every combination of the grid; rank by total log-likelihood.

    Parameters
    ----------
    streams : sequence of tuple
        (times (T,), hand (T, 3)) per stream: the recognizer's input.
    library : PrimitiveLibrary
        Modes.
    grid : dict
        Field of :data:`NOISE_FIELDS` -> candidate values; fields not given keep the
        config's value.
    config : RecognizerConfig, optional
        Everything else (particles, subject, ...).
    seed : int
        Seed of every run (the same for every setting).

    Returns
    -------
    list of dict
        One per setting, best first: the setting's fields, ``log_likelihood`` (total),
        ``per_frame`` (total / frames scored), ``frames``, ``rejected``.

    Raises
    ------
    ValueError
        For an unknown field, an empty or non-positive candidate list, or no streams.

    """
    config = RecognizerConfig() if config is None else config
    unknown = sorted(set(grid) - set(NOISE_FIELDS))
    if unknown:
        raise ValueError('unknown noise field(s) %s (known: %s)'
                         % (', '.join(unknown), ', '.join(NOISE_FIELDS)))
    for field, values in grid.items():
        if field == 'likelihood':
            if not len(values) or any(v not in LIKELIHOODS for v in values):
                raise ValueError('likelihood candidates must be among %s, got %r'
                                 % (', '.join(LIKELIHOODS), values))
            continue
        low = 1.0 if field == 'mean_dwell_steps' else 0.0
        if not len(values) or not all(float(v) > low for v in values):
            raise ValueError('%s needs candidate values > %g, got %r' % (field, low, values))
    if not streams:
        raise ValueError('no streams to score')
    fields = list(grid)
    floor = outlier_floor(config)
    rows, solvers = [], ()
    for values in itertools.product(*(grid[f] for f in fields)):
        setting = {f: v if f == 'likelihood' else float(v) for f, v in zip(fields, values)}
        cfg = replace(config, **setting)
        total, frames, rejected = 0.0, 0, 0
        for times, hand in streams:
            # a fresh filter and generator per stream and setting, the solvers shared
            recognizer = Recognizer(library, cfg, np.random.default_rng(seed), *solvers)
            solvers = (recognizer.arm, recognizer.ocps)
            t, n, r = stream_log_likelihood(recognizer.run(times, hand), floor)
            total, frames, rejected = total + t, frames + n, rejected + r
        row = dict(setting, log_likelihood=total, frames=frames, rejected=rejected,
                   per_frame=total / frames if frames else -math.inf)
        rows.append(row)
    rows.sort(key=lambda row: -row['log_likelihood'])
    return rows
