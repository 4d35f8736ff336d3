"""
The interface of a solver tier of the receding-horizon transition, eq. (4.4), and its batch.

A step of the transition solves, for every particle, the free-final-time problem of
eq. (4.3) from the particle's state for its next mode's cost. The particles of one action
(one :class:`~ocr_nodes.core.ocp.cubic.CubicOCP`) form an :class:`ActionBatch`; the tiers
then run on it in their configured order. Each tier solves the particles still open by its
own method and marks those it accepts; the last tier (the exact solver) solves every particle
left, so that each leaves the step with a plan.
"""
from abc import ABC, abstractmethod
from dataclasses import dataclass, field

import numpy as np

#: counters a tier adds to (particles, except ``gradients``: problem-wise gradient
#: evaluations); the transition reports them as shares of the solves in its ``info``
COUNTERS = ('chord', 'borrowed', 'rescued', 'newton', 'refreshed', 'gradients', 'fallbacks',
            'failures')


@dataclass(eq=False)
class ActionBatch:
    """
    The receding-horizon problems of one action's particles in one step, and their solutions.

    Attributes
    ----------
    action : str
        The action (``'reach'``, ``'punch'``) whose problem ``ocp`` is.
    ocp : CubicOCP
        The problem of eq. (4.3), decision vector z = (q_f, qd_f, log tf).
    x0 : numpy.ndarray, shape (n, 2 nq)
        Start state x_k of each particle.
    modes : numpy.ndarray of int, shape (n,)
        Next mode m_k+1 of each particle (selects the cost of eq. (2.7)).
    params : numpy.ndarray, shape (n, np)
        Parameter rows p = (x0, c, w_p, w_v) of the problems (``CubicOCP.layout``).
    warm : numpy.ndarray, shape (n, nz)
        Each particle's own warm start (its lineage's plan, shifted, or the mode's nominal).
    plan_mode : numpy.ndarray of int, shape (n,)
        Mode of the particle's latest plan (-1: none); the plan is the warm start when it
        equals ``modes``.
    hess : numpy.ndarray, shape (n, nz, nz)
        Newton matrix H~ of the particle's plan (NaN: none); updated by the tiers.
    dt : float
        Sampling interval (s): the transition applies the plan up to ``dt``.
    z : numpy.ndarray, shape (n, nz)
        Current solution of each problem (starts as ``warm``).
    accepted : numpy.ndarray of bool, shape (n,)
        The particle's plan is final: later tiers leave it alone.
    fresh : numpy.ndarray of bool, shape (n,)
        The plan needs a new H~ (an exact Hessian at ``z``) after the tiers.
    counts : dict
        The counters of :data:`COUNTERS`.

    """

    action: str
    ocp: object
    x0: np.ndarray
    modes: np.ndarray
    params: np.ndarray
    warm: np.ndarray
    plan_mode: np.ndarray
    hess: np.ndarray
    dt: float
    z: np.ndarray = field(init=False)
    accepted: np.ndarray = field(init=False)
    fresh: np.ndarray = field(init=False)
    counts: dict = field(init=False)

    def __post_init__(self):
        """Start every problem from its warm start, open, with no counts."""
        n = self.x0.shape[0]
        self.z = self.warm.copy()
        self.accepted = np.zeros(n, dtype=bool)
        self.fresh = np.ones(n, dtype=bool)
        self.counts = dict.fromkeys(COUNTERS, 0)

    @property
    def size(self):
        """Return the number of particles n."""
        return self.x0.shape[0]

    def open_rows(self):
        """Return the rows not accepted yet."""
        return np.flatnonzero(~self.accepted)

    def accept(self, rows, z, hess):
        """
        Take solutions with their Newton matrices as final.

        Parameters
        ----------
        rows : numpy.ndarray of int
            Rows of the batch (distinct).
        z : numpy.ndarray, shape (len(rows), nz)
            Their solutions.
        hess : numpy.ndarray, shape (len(rows), nz, nz)
            Positive definite Newton matrices at (or BFGS-updated towards) the solutions.

        """
        self.z[rows] = z
        self.hess[rows] = hess
        self.accepted[rows] = True
        self.fresh[rows] = False


class SolverTier(ABC):
    """
    One way of solving the open problems of an :class:`ActionBatch`.

    A tier is built once per recognizer (its compiled functions per action) and called for
    every batch of every step. ``name`` is the tier's name in
    ``RecognizerConfig.solver_tiers``.
    """

    name = None

    @abstractmethod
    def solve(self, batch):
        """
        Solve (some of) the batch's open problems; write ``z``, mark what is accepted.

        Parameters
        ----------
        batch : ActionBatch
            Updated in place, its ``counts`` included.

        """

    def finish(self, batch):
        """
        Run after every tier has solved the batch (default: nothing).

        Parameters
        ----------
        batch : ActionBatch
            The solved batch.

        """
