# A minute of walking with speed changes, turns and stops (the real-time check of the stack).
name: walk_mixed
description: "60 s: forward 0.5 m/s, lateral 0.3 m/s, a 1 rad/s turn, walk and turn, stops between."
duration_s: 60.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 2.0
    velocity: {vx: 0.5, vy: 0.0, wz: 0.0}
  - at: 12.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 16.0
    velocity: {vx: 0.0, vy: 0.3, wz: 0.0}
  - at: 24.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 28.0
    velocity: {vx: 0.0, vy: 0.0, wz: 1.0}
  - at: 36.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 40.0
    velocity: {vx: 0.5, vy: 0.0, wz: 1.0}
  - at: 50.0
    velocity: {vx: 0.3, vy: 0.0, wz: 0.0}
  - at: 56.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
