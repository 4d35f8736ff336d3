"""
A batch of fits, engine apart: the manifest, the results table with resuming, the summary.

Nothing here knows the fit's internals (:mod:`ocr_nodes.core.ioc.batch` turns one manifest
row into result rows) or the engine that runs the rows (:mod:`ocr_nodes.engine`, Dask).
"""
