"""Experiment campaigns (paper section III): many closed-loop runs over a grid of factors, on Ray.

- ``spec.py``: the campaign file (YAML, strict), its factors and their grid, expanded into runs;
- ``run.py``: one run, a pure function of (spec, seed): in-process lockstep harness, constant
  random velocity command, inertia error of the plant, fall and self-collision (simple model);
- ``worker.py``: a worker that keeps the loaded NMPC across runs (a Ray actor);
- ``store.py``: the append-only store of finished runs in the campaign folder, and the table;
- ``engine.py``: runs the campaign on a local Ray instance or an existing cluster, with progress;
- ``report.py``: the paper's plots (PNG) and a Markdown summary;
- ``cli.py``: ``wbmpc campaign run | status | report``.
"""
