"""Online recognition (thesis ch. 4): primitives, the particle filter, the transition."""
