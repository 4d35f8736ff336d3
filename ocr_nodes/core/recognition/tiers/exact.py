"""
The exact tier of the receding-horizon solves: every particle left, to full tolerance.

Each open particle's problem of eq. (4.3) is solved by the forward solver
(``CubicOCP.solve_batch``, the augmented-Lagrangian projected Newton method of
:class:`~ocr_nodes.core.ocp.newton.ExactSolver`, path bounds included; in C,
:class:`~ocr_nodes.core.ocp.exact_driver.ExactDriver`, ~0.26 ms a particle), one batch per mode,
from the particle's last iterate where it is finite, else its warm start. It is the last
tier: every particle leaves it with a plan. A failed solve keeps its last finite iterate,
otherwise the warm start. The particles it solves are counted as ``fallbacks`` (the
recognizer's ``exact_fallback_share``), the failed ones as ``failures``.
"""
import numpy as np
from ocr_nodes.core.recognition.tiers.base import SolverTier


class ExactTier(SolverTier):
    """
    The exact tier: ``CubicOCP.solve_batch`` per mode for every open particle.

    Parameters
    ----------
    library : PrimitiveLibrary
        The modes' costs (target c and weights w_p, w_v of eq. (2.7)).

    """

    name = 'exact'

    def __init__(self, library):
        self.targets = library.targets
        self.w_p = library.position_weights
        self.w_v = library.velocity_weights

    def solve(self, batch):
        """
        Solve every open particle; all are then final.

        Parameters
        ----------
        batch : ActionBatch
            Updated in place (``z``, ``accepted``, ``counts['fallbacks']`` and
            ``counts['failures']``).

        """
        rows = batch.open_rows()
        batch.counts['fallbacks'] += rows.size
        for mode in np.unique(batch.modes[rows]):
            sel = rows[batch.modes[rows] == mode]
            start = np.where(np.all(np.isfinite(batch.z[sel]), axis=1)[:, None], batch.z[sel],
                             batch.warm[sel])
            z, success = batch.ocp.solve_batch(batch.x0[sel], self.targets[mode],
                                               self.w_p[mode], self.w_v[mode], start)
            z = np.asarray(z, dtype=float)
            usable = success | np.all(np.isfinite(z), axis=1)
            z[~usable] = batch.warm[sel][~usable]
            batch.counts['failures'] += int(np.count_nonzero(~np.asarray(success, dtype=bool)))
            batch.z[sel] = z
        batch.accepted[rows] = True
