"""The solver tiers of the receding-horizon transition (eq. (4.4)): chord, Newton, exact."""
