# Demo: stand 2 s, a 20 N lateral (+y, world) push on the base for 0.1 s, then stand; 5 s in all.
name: demo
description: "Stand 2 s, lateral push of 20 N on the base for 0.1 s, then stand until 5 s."
duration_s: 5.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 2.0
    push: {body: base, force: [0.0, 20.0, 0.0], duration: 0.1}
