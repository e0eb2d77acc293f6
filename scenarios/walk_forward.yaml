# Walk forward at 0.5 m/s for 6 s (NMPC mode).
name: walk_forward
description: "Walk forward at vx = 0.5 m/s for 6 s."
duration_s: 6.0
events:
  - at: 0.0
    velocity: {vx: 0.5, vy: 0.0, wz: 0.0}
