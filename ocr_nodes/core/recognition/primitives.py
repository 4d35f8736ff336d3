"""
Library of cost-function primitives (modes) for recognition, thesis ch. 4.

A primitive is one cost-function structure with fixed parameters: the reaching cost of
eq. (2.7) (or the punching cost of eq. (2.8)) with its target ``c`` and weights
``w_p`` (terminal position error) and ``w_v`` (terminal velocity), ``R = I``.  The
library also fixes the subject model used by the recognizer (height ``H``; the thesis holds
the body mass at 70 kg, sec. 4.3) and the mode-switching Markov chain of eq. (4.2):

    P(m_k = i | m_k-1 = i) = S_ii = 1 - 1/tau,
    P(m_k = i | m_k-1 = j) = (1 - S_jj) / (N - 1),   j != i,

with ``tau`` the mean time spent in a mode, in sampling steps (10 in sec. 4.3). A library may
say which rate those steps are counted at (``step_rate_hz``; the shipped library: the
thesis's 7 fps): the chain is then the same mean dwell in seconds at any frame rate and for
any (also irregular) interval dt between frames: the transition matrix over dt is the
matrix power S^(dt * step_rate_hz) of eq. (4.2)'s, so that intervals compose
(Chapman-Kolmogorov) and dt = 1 / step_rate_hz gives eq. (4.2) exactly. Without it tau counts
the frames of the incoming stream, whatever their rate.

Libraries are YAML files (see ``config/primitives.yaml``); :func:`load_library` validates
them and raises :class:`PrimitiveLibraryError` naming the file and the offending key.
"""
from dataclasses import dataclass, replace
import math
import os

import numpy as np
from ocr_nodes.core.files.resources import shipped_file
import yaml

ACTIONS = ('reach', 'punch')
ARMS = {'3d': 3, '2d': 2}
#: name of the rest mode that :func:`with_rest_mode` appends to a library
REST_MODE = 'rest'


class PrimitiveLibraryError(ValueError):
    """A primitive library file or dictionary is missing, malformed or inconsistent."""


@dataclass(frozen=True)
class Primitive:
    """
    One cost-function primitive (mode).

    Attributes
    ----------
    name : str
        Mode name (unique in the library).
    action : str
        Cost structure: ``'reach'`` (eq. (2.7)) or ``'punch'`` (eq. (2.8)).
    target : tuple of float
        Target ``c`` of the hand relative to the shoulder in the body frame, metres
        (3 values for the 3D arm, 2 = (x, z) for the planar arm).
    w_p : float
        Weight on the terminal hand position error, eq. (2.7).
    w_v : float
        Weight on the terminal joint velocity (reach) or hand x-velocity (punch).

    """

    name: str
    action: str
    target: tuple
    w_p: float
    w_v: float

    @property
    def target_array(self):
        """Target as a float array."""
        return np.asarray(self.target, dtype=float)


@dataclass(frozen=True)
class SubjectDefaults:
    """
    Subject model of the recognizer when the data does not give one (sec. 4.3).

    Attributes
    ----------
    height_m : float
        Body height H in metres (segment lengths follow from Winter's tables, sec. 2.2.1).
    mass_kg : float
        Body mass in kg; the thesis fixes 70 kg for recognition.

    """

    height_m: float = 1.75
    mass_kg: float = 70.0


@dataclass(frozen=True)
class PrimitiveLibrary:
    """
    A validated library of primitives plus the switching model of eq. (4.2).

    Attributes
    ----------
    name : str
        Library name.
    arm : str
        ``'3d'`` (appendix A) or ``'2d'`` (appendix B).
    primitives : tuple of Primitive
        The modes, in mode-index order (index 0 is the thesis's mode 1).
    subject : SubjectDefaults
        Default subject model.
    mean_dwell_steps : float
        tau of eq. (4.2): mean number of sampling steps spent in a mode (> 1).
    step_rate_hz : float
        Rate at which tau's steps are counted (0 = the frames of the incoming stream).
    source : str
        File the library was read from ('' when built from a dict).

    """

    name: str
    arm: str
    primitives: tuple
    subject: SubjectDefaults = SubjectDefaults()
    mean_dwell_steps: float = 10.0
    step_rate_hz: float = 0.0
    source: str = ''

    @property
    def n_modes(self):
        """Return the number of modes N."""
        return len(self.primitives)

    @property
    def mode_names(self):
        """Mode names in index order."""
        return tuple(p.name for p in self.primitives)

    @property
    def targets(self):
        """Targets stacked, shape (N, 3) or (N, 2)."""
        return np.array([p.target for p in self.primitives], dtype=float)

    @property
    def position_weights(self):
        """Weights w_p of the terminal position error (eq. (2.7)) per mode, shape (N,)."""
        return np.array([p.w_p for p in self.primitives], dtype=float)

    @property
    def velocity_weights(self):
        """Weights w_v of the terminal velocity (eqs. (2.7), (2.8)) per mode, shape (N,)."""
        return np.array([p.w_v for p in self.primitives], dtype=float)

    def index(self, name):
        """
        Return the index of the mode called ``name``.

        Raises
        ------
        KeyError
            If no mode has that name.

        """
        try:
            return self.mode_names.index(name)
        except ValueError:
            raise KeyError('unknown mode %r (library has %s)'
                           % (name, ', '.join(self.mode_names))) from None

    def switching_matrix(self, mean_dwell_steps=None, dt=None):
        """
        Row-stochastic mode transition matrix of eq. (4.2).

        Parameters
        ----------
        mean_dwell_steps : float, optional
            tau; defaults to the library's value.
        dt : float, optional
            Interval since the previous frame, s: with the library's ``step_rate_hz`` the
            matrix is eq. (4.2)'s to the power dt * step_rate_hz; ignored without it.

        Returns
        -------
        numpy.ndarray
            ``P`` of shape (N, N) with ``P[j, i] = P(m_k = i | m_k-1 = j)``, i.e. the
            thesis's ``S_ij`` of sec. 4.2 transposed; ``P[i, i] = 1 - 1/tau`` and the rest
            of each row shared equally among the other N - 1 modes.

        """
        tau = self.mean_dwell_steps if mean_dwell_steps is None else float(mean_dwell_steps)
        steps = 1.0
        if self.step_rate_hz > 0.0 and dt is not None:
            steps = float(dt) * self.step_rate_hz
        return switching_matrix(self.n_modes, tau, steps)


def with_rest_mode(library, target):
    """
    Append a rest mode to a library: a reach back to the arm's rest posture.

    Real streams hold the arm at rest between reaches and bring it back there after each
    hold; a library of the reaches a user cares about does not model those frames, and a
    filter whose every mode plans a reach to a target away from the body sees a still hand
    as an outlier. The rest mode is one more primitive of the same cost structure, the
    reaching cost of eq. (2.7) with the rest hand position as its target ``c``: at rest
    its plan keeps the arm still, and a return to rest is a reach to it. Its weights are
    the medians of the library's reaches (log10), so that it moves like them. A library
    that already has a mode named ``REST_MODE`` is returned unchanged.

    Parameters
    ----------
    library : PrimitiveLibrary
        The user's modes (their names and indices stay as they are).
    target : array_like, shape (3,) or (2,)
        Rest hand position relative to the shoulder, body frame (m).

    Returns
    -------
    PrimitiveLibrary
        ``library`` with the mode ``REST_MODE`` last.

    Raises
    ------
    PrimitiveLibraryError
        When the library has no reach to take the weights from.

    """
    if REST_MODE in library.mode_names:
        return library
    reaches = [p for p in library.primitives if p.action == 'reach']
    if not reaches:
        raise PrimitiveLibraryError('primitive library %s has no reach to take the rest '
                                    "mode's weights from; add a mode named %r or turn the "
                                    'rest mode off' % (library.source or library.name,
                                                       REST_MODE))
    w_p = 10.0 ** float(np.median([math.log10(p.w_p) for p in reaches]))
    w_v = 10.0 ** float(np.median([math.log10(p.w_v) for p in reaches]))
    rest = Primitive(name=REST_MODE, action='reach',
                     target=tuple(float(v) for v in np.asarray(target, dtype=float)),
                     w_p=w_p, w_v=w_v)
    return replace(library, primitives=tuple(library.primitives) + (rest,))


def switching_matrix(n_modes, mean_dwell_steps, steps=1.0):
    """
    Mode transition matrix of eq. (4.2) with S_ii = 1 - 1/tau, over ``steps`` steps.

    Parameters
    ----------
    n_modes : int
        Number of modes N >= 1.
    mean_dwell_steps : float
        tau > 1 (steps). With one mode the matrix is [[1]].
    steps : float
        Length of the interval in steps (> 0, need not be whole): the matrix power P^steps
        of the one-step matrix P = a I + b (J - I), a = 1 - 1/tau, b = (1 - a) / (N - 1).
        Its eigenvalues are 1 (the uniform vector) and r = a - b, so in closed form
        P^s = J / N + r^s (I - J / N); a fractional power needs r > 0, i.e.
        tau > N / (N - 1).

    Returns
    -------
    numpy.ndarray
        (N, N) row-stochastic matrix, ``P[j, i] = P(m_k = i | m_k-1 = j)``.

    Raises
    ------
    ValueError
        For N < 1, tau <= 1, a non-positive interval, or a fractional interval with
        tau <= N / (N - 1).

    """
    n_modes = int(n_modes)
    if n_modes < 1:
        raise ValueError('need at least one mode')
    tau = float(mean_dwell_steps)
    if not tau > 1.0 or not math.isfinite(tau):
        raise ValueError('mean_dwell_steps (tau) must be a finite number > 1, got %r' % tau)
    steps = float(steps)
    if not steps > 0.0 or not math.isfinite(steps):
        raise ValueError('the interval must be a positive number of steps, got %r' % steps)
    if n_modes == 1:
        return np.ones((1, 1))
    stay = 1.0 - 1.0 / tau
    if steps != 1.0:
        rate = stay - (1.0 - stay) / (n_modes - 1)      # the non-unit eigenvalue r
        if not rate > 0.0:
            raise ValueError('tau = %g is too short for a fractional interval with %d modes '
                             '(need tau > %g)' % (tau, n_modes, n_modes / (n_modes - 1.0)))
        stay = 1.0 / n_modes + (1.0 - 1.0 / n_modes) * rate ** steps
    matrix = np.full((n_modes, n_modes), (1.0 - stay) / (n_modes - 1))
    np.fill_diagonal(matrix, stay)
    return matrix


def default_library_path():
    """
    Path of the shipped default library ``config/primitives.yaml``.

    Looks next to the source tree first, then in the installed share directory.
    """
    return shipped_file('config', 'primitives.yaml')


def load_library(path=None):
    """
    Read and validate a primitive library YAML file.

    Parameters
    ----------
    path : str, optional
        YAML file; the shipped default library when omitted.

    Returns
    -------
    PrimitiveLibrary

    Raises
    ------
    PrimitiveLibraryError
        If the file is missing, is not valid YAML, or fails validation; the message names
        the file and the key.

    """
    path = default_library_path() if path is None else str(path)
    if not os.path.isfile(path):
        raise PrimitiveLibraryError('primitive library %s: no such file' % path)
    try:
        with open(path, 'r', encoding='utf-8') as stream:
            data = yaml.safe_load(stream)
    except yaml.YAMLError as exc:
        raise PrimitiveLibraryError('primitive library %s: not valid YAML: %s'
                                    % (path, exc)) from None
    return library_from_dict(data, source=path)


def _number(value, where, positive=False):
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise PrimitiveLibraryError('%s: expected a number, got %r' % (where, value))
    value = float(value)
    if not math.isfinite(value):
        raise PrimitiveLibraryError('%s: must be finite, got %r' % (where, value))
    if positive and value <= 0.0:
        raise PrimitiveLibraryError('%s: must be > 0, got %r' % (where, value))
    return value


def _weight(entry, key, where):
    plain, logged = key, 'log10_' + key
    if (plain in entry) == (logged in entry):
        raise PrimitiveLibraryError('%s: give exactly one of %s or %s' % (where, plain, logged))
    if plain in entry:
        return _number(entry[plain], '%s.%s' % (where, plain), positive=True)
    return 10.0 ** _number(entry[logged], '%s.%s' % (where, logged))


def _check_keys(entry, allowed, where):
    unknown = sorted(set(entry) - set(allowed))
    if unknown:
        raise PrimitiveLibraryError('%s: unknown key(s) %s (allowed: %s)'
                                    % (where, ', '.join(map(str, unknown)),
                                       ', '.join(sorted(allowed))))


def library_from_dict(data, source=''):
    """
    Validate a library given as a dictionary (the parsed YAML).

    Parameters
    ----------
    data : dict
        ``{'library': {'name', 'arm', 'subject': {'height_m', 'mass_kg'},
        'switching': {'mean_dwell_steps', 'step_rate_hz'}, 'modes': [{'name', 'action',
        'target_m', 'w_p' | 'log10_w_p', 'w_v' | 'log10_w_v'}, ...]}}``.
    source : str
        Where the data came from, used in error messages.

    Returns
    -------
    PrimitiveLibrary

    """
    prefix = ('primitive library %s' % source) if source else 'primitive library'
    if not isinstance(data, dict) or 'library' not in data:
        raise PrimitiveLibraryError('%s: top-level key "library" missing' % prefix)
    lib = data['library']
    if not isinstance(lib, dict):
        raise PrimitiveLibraryError('%s: "library" must be a mapping' % prefix)
    _check_keys(lib, ('name', 'arm', 'subject', 'switching', 'modes'), prefix + ': library')
    name = str(lib.get('name', 'primitives'))
    arm = str(lib.get('arm', '3d'))
    if arm not in ARMS:
        raise PrimitiveLibraryError('%s: library.arm must be one of %s, got %r'
                                    % (prefix, ', '.join(ARMS), arm))
    subject_entry = lib.get('subject', {}) or {}
    if not isinstance(subject_entry, dict):
        raise PrimitiveLibraryError('%s: library.subject must be a mapping' % prefix)
    _check_keys(subject_entry, ('height_m', 'mass_kg'), prefix + ': library.subject')
    defaults = SubjectDefaults()
    height = _number(subject_entry.get('height_m', defaults.height_m),
                     prefix + ': library.subject.height_m', positive=True)
    mass = _number(subject_entry.get('mass_kg', defaults.mass_kg),
                   prefix + ': library.subject.mass_kg', positive=True)
    if not 0.5 <= height <= 2.5:
        raise PrimitiveLibraryError('%s: library.subject.height_m = %g m is not a human height'
                                    % (prefix, height))
    switching = lib.get('switching', {}) or {}
    if not isinstance(switching, dict):
        raise PrimitiveLibraryError('%s: library.switching must be a mapping' % prefix)
    _check_keys(switching, ('mean_dwell_steps', 'step_rate_hz'),
                prefix + ': library.switching')
    tau = _number(switching.get('mean_dwell_steps', 10.0),
                  prefix + ': library.switching.mean_dwell_steps')
    if tau <= 1.0:
        raise PrimitiveLibraryError('%s: library.switching.mean_dwell_steps must be > 1 '
                                    '(S_ii = 1 - 1/tau, eq. (4.2)), got %g' % (prefix, tau))
    step_rate = _number(switching.get('step_rate_hz', 0.0),
                        prefix + ': library.switching.step_rate_hz')
    if step_rate < 0.0:
        raise PrimitiveLibraryError('%s: library.switching.step_rate_hz must be >= 0 (0 = '
                                    'the frames of the stream), got %g' % (prefix, step_rate))
    modes = lib.get('modes')
    if not isinstance(modes, list) or not modes:
        raise PrimitiveLibraryError('%s: library.modes must be a non-empty list' % prefix)
    dim = ARMS[arm]
    primitives = []
    for k, entry in enumerate(modes):
        where = '%s: library.modes[%d]' % (prefix, k)
        if not isinstance(entry, dict):
            raise PrimitiveLibraryError('%s: must be a mapping' % where)
        _check_keys(entry, ('name', 'action', 'target_m', 'w_p', 'log10_w_p', 'w_v',
                            'log10_w_v'), where)
        if 'name' not in entry or not str(entry['name']).strip():
            raise PrimitiveLibraryError('%s: "name" missing' % where)
        mode_name = str(entry['name']).strip()
        action = str(entry.get('action', 'reach'))
        if action not in ACTIONS:
            raise PrimitiveLibraryError('%s (%s): action must be one of %s, got %r'
                                        % (where, mode_name, ', '.join(ACTIONS), action))
        if action == 'punch' and arm != '2d':
            raise PrimitiveLibraryError('%s (%s): the punching cost (2.8) is planar; '
                                        'use arm: 2d' % (where, mode_name))
        target = entry.get('target_m')
        if not isinstance(target, (list, tuple)) or len(target) != dim:
            raise PrimitiveLibraryError('%s (%s): target_m must be a list of %d numbers '
                                        '(arm %s), got %r' % (where, mode_name, dim, arm,
                                                              target))
        target = tuple(_number(v, '%s.target_m[%d]' % (where, i)) for i, v in enumerate(target))
        if math.sqrt(sum(v * v for v in target)) > 0.5 * height:
            raise PrimitiveLibraryError('%s (%s): target_m %r is beyond any arm reach for '
                                        'H = %g m' % (where, mode_name, target, height))
        primitives.append(Primitive(name=mode_name, action=action, target=target,
                                    w_p=_weight(entry, 'w_p', where),
                                    w_v=_weight(entry, 'w_v', where)))
    names = [p.name for p in primitives]
    duplicates = sorted({n for n in names if names.count(n) > 1})
    if duplicates:
        raise PrimitiveLibraryError('%s: duplicate mode name(s) %s'
                                    % (prefix, ', '.join(duplicates)))
    return PrimitiveLibrary(name=name, arm=arm, primitives=tuple(primitives),
                            subject=SubjectDefaults(height_m=height, mass_kg=mass),
                            mean_dwell_steps=tau, step_rate_hz=step_rate,
                            source=str(source))


def library_to_dict(library):
    """
    Inverse of :func:`library_from_dict` (weights written as log10 values).

    Parameters
    ----------
    library : PrimitiveLibrary
        The library to serialise.

    Returns
    -------
    dict

    """
    return {'library': {
        'name': library.name,
        'arm': library.arm,
        'subject': {'height_m': library.subject.height_m, 'mass_kg': library.subject.mass_kg},
        'switching': {'mean_dwell_steps': library.mean_dwell_steps,
                      'step_rate_hz': library.step_rate_hz},
        'modes': [{'name': p.name, 'action': p.action, 'target_m': list(p.target),
                   'log10_w_p': math.log10(p.w_p), 'log10_w_v': math.log10(p.w_v)}
                  for p in library.primitives],
    }}
