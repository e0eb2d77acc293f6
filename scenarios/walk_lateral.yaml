# Walk sideways (+y, to the left) at 0.3 m/s for 6 s (NMPC mode).
name: walk_lateral
description: "Walk laterally at vy = 0.3 m/s for 6 s."
duration_s: 6.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.3, wz: 0.0}
