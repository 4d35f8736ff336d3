"""
Figures written to image files: matplotlib's pyplot on the headless Agg backend.

Every plot of the package (cluster maps, recognition runs, the IoC report, the demo's
PNGs) is drawn off-screen and saved to a file, so no display is needed (CI, ssh, a
robot's computer). matplotlib is imported on the first call only: importing the core
does not load it.
"""


def pyplot():
    """
    Return ``matplotlib.pyplot`` with the non-interactive Agg backend selected.

    Returns
    -------
    module
        ``matplotlib.pyplot``; figures are drawn off-screen, for ``fig.savefig``.

    """
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt
