"""
Real-time budget of one body's filter: folded steps first, fewer particles second.

The recognizer keeps every frame. When frames arrive while a step runs, the next step
folds the frames that waited (up to ``max_fold_frames``) into one filter step
(:meth:`~ocr_nodes.core.recognition.recognizer.Recognizer.step_frames`, every observation
in the likelihood of eqs. (4.15), (4.16)): the step rate falls, no evidence is lost. A step
may then take up to ``budget_s`` = the time ``max_fold_frames`` frames span. When even that
does not keep up (the backlog exceeds ``max_fold_frames`` and does not fall), the
:class:`ParticleGovernor` reduces the particles N_s by a factor (the filter resamples its
posterior, :meth:`IMMAuxiliaryParticleFilter.resize`), down to ``min_particles`` (where
the recognizer node folds every frame that waits into a step, whatever ``max_fold``); it gives
them back, one factor at a time, after ``calm_steps`` steps in a row that left at most one
frame waiting and whose cost at the larger N_s (step time scaled by N_s) would have stayed
under ``headroom`` x budget. The
gap between the two thresholds (a backlog that grows vs. half the budget) is the
hysteresis: the count does not flap between two values.
"""
from dataclasses import dataclass


@dataclass
class ParticleGovernor:
    """
    Particle count of one body under load (see the module docstring).

    Attributes
    ----------
    full : int
        Configured particles N_s (the count without load).
    minimum : int
        Fewest particles it reduces to.
    max_fold : int
        Most frames folded into one step.
    factor : float
        Each reduction multiplies N_s by this (each restoration divides by it).
    headroom : float
        A restoration needs the larger N_s to cost at most this share of the budget.
    calm_steps : int
        Steps in a row with that headroom before one restoration.
    particles : int
        Current N_s (``full`` at the start).
    reductions, restorations : int
        Counts of the changes so far.

    """

    full: int
    minimum: int
    max_fold: int
    factor: float = 0.7
    headroom: float = 0.5
    calm_steps: int = 30
    particles: int = None
    reductions: int = 0
    restorations: int = 0

    def __post_init__(self):
        """Start at the full count; validate."""
        self.full, self.max_fold = int(self.full), int(self.max_fold)
        self.minimum = min(int(self.minimum), self.full)
        if self.minimum < 1 or self.max_fold < 1 or not 0.0 < self.factor < 1.0:
            raise ValueError('need minimum >= 1, max_fold >= 1 and 0 < factor < 1')
        self.particles = self.full if self.particles is None else int(self.particles)
        self._calm = 0
        self._backlog = 0

    @property
    def degraded(self):
        """Tell whether the particles are below the configured count."""
        return self.particles < self.full

    def budget_s(self, frame_interval_s):
        """Return the longest a step may take: the span of ``max_fold`` frames (s)."""
        return self.max_fold * float(frame_interval_s)

    def update(self, backlog, step_s, frame_interval_s):
        """
        Account for one step and return the particle count for the next.

        Parameters
        ----------
        backlog : int
            Frames of the body still waiting after this step took its own.
        step_s : float
            Wall-clock time of the step (with several bodies in one process: of the round
            of steps of all bodies, the time its frames waited).
        frame_interval_s : float
            Interval between the body's frames (s; from their time stamps).

        Returns
        -------
        int
            N_s for the next step.

        """
        growing = backlog > self.max_fold and backlog >= self._backlog
        self._backlog = int(backlog)
        if growing:
            self._calm = 0
            smaller = max(self.minimum, int(round(self.particles * self.factor)))
            if smaller < self.particles:
                self.particles = smaller
                self.reductions += 1
            return self.particles
        if not self.degraded or not frame_interval_s > 0.0:
            self._calm = 0
            return self.particles
        larger = min(self.full, max(self.particles + 1, int(round(self.particles / self.factor))))
        cost = float(step_s) * larger / self.particles
        if backlog <= 1 and cost <= self.headroom * self.budget_s(frame_interval_s):
            self._calm += 1
        else:
            self._calm = 0
        if self._calm >= self.calm_steps:
            self._calm = 0
            self.particles = larger
            self.restorations += 1
        return self.particles
