"""Tools built on the library and the study: the benchmark and the sweeps.

- ``python -m ptsf_drake.tools.bench``: the filter tick and the closed loop,
  timed (:mod:`ptsf_drake.tools.bench`).
- ``python -m ptsf_drake.tools.sweep``: many runs of the study on any
  ``concurrent.futures.Executor``, Dask included (:mod:`ptsf_drake.tools.sweep`).
"""
