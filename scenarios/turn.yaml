# Turn in place (counter-clockwise) at 1.0 rad/s for 6 s (NMPC mode).
name: turn
description: "Turn in place at wz = 1.0 rad/s for 6 s."
duration_s: 6.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 1.0}
