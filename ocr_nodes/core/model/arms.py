"""
The arm of each action and subject.

Reaching is modelled on the 3D arm of appendix A (sec. 2.2), punching on the planar arm
of appendix B (sec. 2.3); either is built from the subject's body height and mass by
Winter's anthropometrics (:func:`~ocr_nodes.core.model.anthropometrics.arm_params`).
"""
from ocr_nodes.core.model.anthropometrics import arm_params
from ocr_nodes.core.model.arm2d import Arm2D
from ocr_nodes.core.model.arm3d import Arm3D

#: the actions of the thesis, eqs. (2.7) and (2.8)
ACTIONS = ('reach', 'punch')
#: the arm model of each action
ARM_OF_ACTION = {'reach': '3d', 'punch': '2d'}
#: arm model classes by name
ARM_MODELS = {'3d': Arm3D, '2d': Arm2D}


def arm_model(kind, height_m, mass_kg):
    """
    Build an arm model for a subject.

    Parameters
    ----------
    kind : {'3d', '2d'}
        The 3D arm (appendix A) or the planar arm (appendix B).
    height_m, mass_kg : float
        Body height (m) and mass (kg).

    Returns
    -------
    Arm3D or Arm2D

    """
    try:
        cls = ARM_MODELS[kind]
    except KeyError:
        raise ValueError(f'unknown arm {kind!r}; expected one of {sorted(ARM_MODELS)}') from None
    return cls(arm_params(height_m, mass_kg))


def arm_for(action, height_m, mass_kg):
    """
    Build the arm model of an action for a subject (3D arm for reach, planar for punch).

    Parameters
    ----------
    action : {'reach', 'punch'}
        The action.
    height_m, mass_kg : float
        Body height (m) and mass (kg).

    Returns
    -------
    Arm3D or Arm2D

    """
    try:
        kind = ARM_OF_ACTION[action]
    except KeyError:
        raise ValueError(f'unknown action {action!r}; expected one of {list(ACTIONS)}') from None
    return arm_model(kind, height_m, mass_kg)
