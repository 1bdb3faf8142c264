"""Depth-failure-aware routing (:mod:`geomprompt.routing`) fitted and measured on a dataset: the
commands ``geomprompt fit-router`` and ``geomprompt stream-eval``.

* :mod:`~.config`: their configs (flags, YAML keys, the ``config.yaml`` beside their outputs);
* :mod:`~.commands`: the two commands;
* :mod:`~.routes`: every route on every frame of a mixed-failure stream (what both run);
* :mod:`~.fit`: ``fit-router``; :mod:`~.stream_eval`: ``stream-eval``;
* :mod:`~.latency`: the health check's cost next to GeomPrompt's (``stream-eval``, ``bench``).

The routing itself (:mod:`geomprompt.routing`) imports nothing of the evaluation; the
evaluation's ``--depth-source auto`` (:mod:`geomprompt.evaluation.auto_source`) and these
commands import the routing.
"""
