"""Whole-body NMPC of the planner: CasADi robot model (``model``), later the transcription and solver."""
