"""
Defaults of the inverse fit (thesis ch. 3), written once.

The fit (:mod:`ocr_nodes.core.ioc.fit`), the estimators, the estimator node, ``ocr fit`` and
``config/estimator.yaml`` take them from here (a test checks the YAML). The default subject
is the one of the arm model (:mod:`ocr_nodes.core.model.anthropometrics`). This module
imports nothing heavy, so the node can read it at start-up.
"""
from ocr_nodes.core.model.anthropometrics import DEFAULT_HEIGHT_M, DEFAULT_MASS_KG
from ocr_nodes.core.ocp import THESIS_GRID_POINTS

#: estimators (:mod:`ocr_nodes.core.ioc`): maximum likelihood, cubic stationarity, KKT
METHODS = ('ml', 'cubic', 'kkt')
DEFAULT_METHOD = 'ml'
#: grid size M of eq. (3.1) on which torques, the energy of eq. (2.3) and the KKT
#: conditions (3.8)-(3.10) are evaluated (101 in the thesis)
N_POINTS = THESIS_GRID_POINTS
#: the energy quadrature of the cubic plans that 'cubic' and 'ml' fit (their forward solver,
#: :func:`ocr_nodes.core.ocp.costs.energy_quadrature`), and its number of nodes
CUBIC_QUADRATURE = 'gauss'
CUBIC_POINTS = 10
#: subject height of a track's fit when none is given: 0 = the height whose arm is as long
#: as the tracked one (the recognizer's rule, :mod:`ocr_nodes.core.tracking.subject`)
FIT_HEIGHT_M = 0.0

__all__ = ['CUBIC_POINTS', 'CUBIC_QUADRATURE', 'DEFAULT_HEIGHT_M', 'DEFAULT_MASS_KG',
           'DEFAULT_METHOD', 'FIT_HEIGHT_M', 'METHODS', 'N_POINTS']
