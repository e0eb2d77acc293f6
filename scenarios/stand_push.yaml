# Stand, then a 40 N lateral (+y, world) push on the base for 0.1 s at t = 1.0 s; 4 s in all.
name: stand_push
description: "Stand, 40 N lateral push on the base for 0.1 s at 1.0 s, stand until 4 s."
duration_s: 4.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 1.0
    push: {body: base, force: [0.0, 40.0, 0.0], duration: 0.1}
