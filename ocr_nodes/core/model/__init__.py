"""The arm models of appendices A and B: anthropometrics, dynamics, a pinocchio reference."""
