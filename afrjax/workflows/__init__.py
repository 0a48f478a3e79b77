"""The application layer: flows that read the config and call the library.

Everything below this package takes typed settings and arrays; here the config is read
(``cfg.identify``, ``cfg.sensor``, ``cfg.engine``, ...) and turned into them. One module per
flow:

- :mod:`.identify` -- ``afrjax identify``: a log to PARAMS.json content
  (:func:`~afrjax.workflows.identify.identify_log`), and the ``*_from_config`` adapters of
  :mod:`afrjax.identify`;
- :mod:`.logs` -- a command's ``LOG`` argument read with the config's engine, sensor and
  channel map;
- :mod:`.scenarios` -- the paper's experiments as per-event inputs from the config, simulated on
  either plant (``afrjax simulate``);
- :mod:`.reproduce` -- ``afrjax demo``: the paper end to end on the reference engine;
- :mod:`.sweeps` -- the noise x time-constant sweep;
- :mod:`.airflow_bench` -- the simulated air-flow bench test (Figs. 3-4);
- :mod:`.models` -- the plant, observer and closed-loop settings (engine parameters, observer
  and diagnosis settings, the balancing problem).
"""
