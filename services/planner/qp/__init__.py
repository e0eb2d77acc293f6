"""Generic stagewise QP code (``stagewise``: the container; ``admm_riccati``: Riccati-ADMM, NumPy
reference and compiled wrapper); it knows nothing of the NMPC (``services.planner.nmpc``)."""
