"""Drive the robot from Python: ramp up to 0.3 m/s, hold, turn a bit, stop.

Start the stack first (planner, interpolator, motor_sim), then run:
    python examples/velocity_script.py
"""
from services.commander import Commander

# Waypoints (t [s], vx [m/s], vy [m/s], wz [rad/s]); the commander interpolates linearly
# between them and publishes every 50 ms. Out-of-range values raise CommandError.
PROFILE = [
    (0.0, 0.0, 0.0, 0.0),   # start standing
    (2.0, 0.3, 0.0, 0.0),   # ramp up to 0.3 m/s over 2 s
    (5.0, 0.3, 0.0, 0.0),   # hold
    (6.0, 0.3, 0.0, 0.3),   # start turning left at 0.3 rad/s
    (8.0, 0.3, 0.0, 0.3),   # keep turning
    (9.0, 0.0, 0.0, 0.0),   # slow down to a stop
]

# Connect to the running stack (deploy/config/stack.yaml); waits up to 5 s for the planner.
with Commander(connect_timeout=5.0) as cmd:
    sent = cmd.profile(PROFILE, period=0.05)
    cmd.velocity(0.0)       # make sure the last command is a stop
    print(f"sent {len(sent) + 1} velocity commands")
