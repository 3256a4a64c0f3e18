"""The applications: what a person runs over the library, each behind one ``mfrpinp`` command.

- :mod:`~mfrpinp.apps.launcher` and :mod:`~mfrpinp.apps.dashboard`: ``mfrpinp up``, the whole
  system on this machine with a live dashboard;
- :mod:`~mfrpinp.apps.monitor`: ``mfrpinp topics`` (and the dashboard's bus view);
- :mod:`~mfrpinp.apps.liveview`: ``mfrpinp foxglove``, the live view in Foxglove;
- :mod:`~mfrpinp.apps.training_run`: ``mfrpinp train``, offline training over logs;
- :mod:`~mfrpinp.apps.plot`: ``mfrpinp plot``;
- :mod:`~mfrpinp.apps.evaluation`: ``mfrpinp eval``, the comparators on a scenario;
- :mod:`~mfrpinp.apps.benchmark`: ``mfrpinp bench``.

The library (``mfrpinp.core``, ``bus``, ``io``, ``ros``, ``config``) and the services never
import from here; :mod:`mfrpinp.cli` is the front end that calls these.
"""
