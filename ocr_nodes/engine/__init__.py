"""
Engines that run the rows of a batch fit: Dask distributed, or this process.

:mod:`ocr_nodes.engine.cluster` runs :func:`ocr_nodes.core.ioc.batch.fit_row` on a Dask
cluster (an embedded ``LocalCluster`` or the scheduler of an existing one), and
:class:`ocr_nodes.engine.cluster.SerialEngine` in this process; both yield each row's result
rows as they come. :mod:`ocr_nodes.engine.progress` is the live progress line. Dask is
imported only when a cluster is started, so ``ocr --help`` and the core do not load it.
"""
