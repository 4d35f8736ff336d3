"""Simulated people and trackers (demo bags, synthetic tracks) and the switch oracle."""
