"""Forward optimal control (thesis ch. 2): costs, the cubic problem, its solvers, sweeps."""
