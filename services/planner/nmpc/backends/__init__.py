"""QP backends of the NMPC: each solves QP (13) of one SQP iteration, one file per backend.

``backend.py``: what every backend returns (``QpResult``) and the observer hook (``QpData``);
``osqp.py``: OSQP on the paper's form; ``riccati.py``: the stagewise form (``nmpc.stagewise_map``)
by Riccati-ADMM (``planner.qp.admm_riccati``). ``solver.Nmpc`` picks one by
``planner.nmpc.qp_backend``.
"""
