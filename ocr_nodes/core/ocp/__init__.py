"""Forward optimal control (thesis ch. 2): costs, the cubic problem, its solvers, sweeps."""

#: grid points M of the thesis's transcription of eq. (2.3) (sec. 2.1): the default of every
#: problem that integrates the energy on a uniform grid, and of reported trajectories
THESIS_GRID_POINTS = 101
