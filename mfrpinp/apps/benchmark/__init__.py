"""``mfrpinp bench --out FILE.json``: the benchmark figures as one JSON document (not tests).

Sections (``--only`` picks some), by module:

* :mod:`~mfrpinp.apps.benchmark.compute`: ``inference`` (per-step compute on one thread),
  ``max_rate`` (the highest wheel rate the estimator sustains) and ``train`` (training
  iterations/s);
* :mod:`~mfrpinp.apps.benchmark.system`: ``system`` (the five services over Zenoh while the
  trainer trains: latency, resident memory, a fresh inference process's start);
* :mod:`~mfrpinp.apps.benchmark.report`: :func:`~mfrpinp.apps.benchmark.report.run_bench`
  runs them and writes the JSON; ``goals`` compares the figures with issue 14's goals.
"""
