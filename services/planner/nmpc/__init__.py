"""Whole-body NMPC of the planner, by its pipeline: ``model`` (CasADi RNEA) and ``gait`` ->
``formulation`` (the NLP, QP (13)) -> ``stagewise_map`` (QP (13) as a stagewise QP) -> ``backends``
(one QP solver per file) -> ``solver`` (the SQP tick and the plan). Generic QP code is in
``services.planner.qp`` and imports nothing of this package."""
