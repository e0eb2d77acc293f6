# Stand still: zero velocity at the default torso height for 10 s.
name: stand
description: "Stand still with zero velocity command for 10 s."
duration_s: 10.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
