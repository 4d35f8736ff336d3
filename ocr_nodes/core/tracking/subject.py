"""
The subject model from the tracked limbs (thesis sec. 4.3).

The thesis builds the observation function g from the tracker's limb lengths.
The arm models take their segment lengths from the body height through Winter's fractions
(:mod:`~ocr_nodes.core.model.anthropometrics`: L1 = 0.186 H, L2 = 0.254 H, so the arm
from shoulder to hand is 0.44 H). When the user gives no height, it is the one whose arm
is as long as the tracked one, L1 + L2 = |shoulder - elbow| + |elbow - hand| (medians over
the frames): the same rule for recognition and for inverse optimal control. The model's
split of that length between upper and lower arm need not be the tracker's (a tracker's
"hand" joint may be the knuckles or the palm); :attr:`TrackedSubject.mismatch` says by
how much each segment differs.
"""
from dataclasses import dataclass
import math

import numpy as np
from ocr_nodes.core.model.anthropometrics import (DEFAULT_MASS_KG, FOREARM_LENGTH_FRACTION,
                                                  HAND_LENGTH_FRACTION, UPPER_ARM_LENGTH_FRACTION)

#: shoulder-to-hand length of the arm models as a fraction of the body height
ARM_LENGTH_FRACTION = UPPER_ARM_LENGTH_FRACTION + FOREARM_LENGTH_FRACTION + HAND_LENGTH_FRACTION
#: relative difference of a segment's length between model and track above which the
#: subject is flagged
MISMATCH_WARNING = 0.05


@dataclass(frozen=True)
class TrackedSubject:
    """
    The subject of a track: measured limb lengths and the model built for them.

    Attributes
    ----------
    height_m, mass_kg : float
        Body height and mass of the arm model (given, or the height from the arm length).
    source : str
        'given' (height from the user) or 'track' (from the tracked arm length).
    upper_arm_m, lower_arm_m : float
        Median tracked shoulder-elbow and elbow-hand distances (NaN if never seen).

    """

    height_m: float
    mass_kg: float
    source: str
    upper_arm_m: float
    lower_arm_m: float

    @property
    def model_upper_arm_m(self):
        """Return the model's upper-arm length L1, m."""
        return UPPER_ARM_LENGTH_FRACTION * self.height_m

    @property
    def model_lower_arm_m(self):
        """Return the model's lower-arm length L2 (elbow to hand), m."""
        return (FOREARM_LENGTH_FRACTION + HAND_LENGTH_FRACTION) * self.height_m

    @property
    def mismatch(self):
        """Return the relative differences (model - track) / track of upper and lower arm."""
        return ((self.model_upper_arm_m - self.upper_arm_m) / self.upper_arm_m,
                (self.model_lower_arm_m - self.lower_arm_m) / self.lower_arm_m)

    def warnings(self):
        """Return a warning per segment whose model and tracked lengths differ > 5 %."""
        out = []
        for name, model, tracked, rel in (
                ('upper arm', self.model_upper_arm_m, self.upper_arm_m, self.mismatch[0]),
                ('lower arm', self.model_lower_arm_m, self.lower_arm_m, self.mismatch[1])):
            if math.isfinite(rel) and abs(rel) > MISMATCH_WARNING:
                out.append(f'model {name} {model:.3f} m vs tracked {tracked:.3f} m '
                           f'({100 * rel:+.0f} %)')
        return out

    def to_dict(self):
        """Return the subject as a dict of plain numbers and strings."""
        def num(v):
            return float(v) if math.isfinite(v) else None
        return {'height_m': num(self.height_m), 'mass_kg': num(self.mass_kg),
                'source': self.source, 'tracked_upper_arm_m': num(self.upper_arm_m),
                'tracked_lower_arm_m': num(self.lower_arm_m),
                'model_upper_arm_m': num(self.model_upper_arm_m),
                'model_lower_arm_m': num(self.model_lower_arm_m)}


def limb_lengths(points):
    """
    Median tracked upper-arm and lower-arm lengths.

    Parameters
    ----------
    points : dict
        'shoulder', 'elbow', 'hand' (T, 3) positions (NaN where missing), m.

    Returns
    -------
    tuple of float
        |shoulder - elbow| and |elbow - hand| medians over the frames (NaN if never seen).

    """
    out = []
    for a, b in (('shoulder', 'elbow'), ('elbow', 'hand')):
        d = np.linalg.norm(np.asarray(points[b], dtype=float)
                           - np.asarray(points[a], dtype=float), axis=1)
        out.append(float(np.nanmedian(d)) if np.any(np.isfinite(d)) else math.nan)
    return tuple(out)


def subject_from_points(points, height_m=None, mass_kg=None):
    """
    Return the subject model of a track: the given height, or that of the tracked arm.

    Parameters
    ----------
    points : dict
        'shoulder', 'elbow', 'hand' (T, 3) positions of the tracked arm, m.
    height_m, mass_kg : float, optional
        Given body height (m) and mass (kg); None or 0 = from the track / the default mass.

    Returns
    -------
    TrackedSubject

    Raises
    ------
    ValueError
        No height given and the arm was never tracked, or a given value is not positive.

    """
    upper, lower = limb_lengths(points)
    mass = float(mass_kg) if mass_kg else DEFAULT_MASS_KG
    if height_m:
        height, source = float(height_m), 'given'
    else:
        height, source = (upper + lower) / ARM_LENGTH_FRACTION, 'track'
        if not math.isfinite(height):
            raise ValueError('no height given and the arm (shoulder, elbow, hand) is never '
                             'tracked in the segment')
    if not (height > 0.0 and mass > 0.0 and math.isfinite(height) and math.isfinite(mass)):
        raise ValueError(f'height and mass must be positive, got {height}, {mass}')
    return TrackedSubject(height_m=height, mass_kg=mass, source=source, upper_arm_m=upper,
                          lower_arm_m=lower)
