"""
The solver tiers of the receding-horizon transition (eq. (4.4)), one module each.

``base`` holds their interface (:class:`~.base.SolverTier`, the per-action batch
:class:`~.base.ActionBatch`); ``chord`` (chord-Newton steps from inherited Hessians, with
``chord_driver``, its iteration in generated C), ``newton`` (a few batched Newton
iterations) and ``exact`` (the forward solver to full tolerance) are the tiers.
"""
