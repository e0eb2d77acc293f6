"""The robot: one MJCF file loaded by MuJoCo (plant) and Pinocchio (planner)."""
from pathlib import Path

MODEL_PATH = Path(__file__).with_name("humanoid.xml")
