"""Inverse optimal control (thesis ch. 3): cost weights from an observed motion."""
