"""Reproductions of the thesis' experiments and figures.

Each experiment lives in its own module and writes its records, a summary, the
figures and a markdown report into an output folder:

- :mod:`echoguide.experiments.tank`: the chapter 3 water-tank study (Figs. 3.6-3.8),
  :func:`~echoguide.experiments.tank.run_tank_experiment`.

Modules are imported on demand (``from echoguide.experiments.tank import
run_tank_experiment``); importing this package loads nothing heavy.
"""
