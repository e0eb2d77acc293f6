# Walk with a push: stand 0.5 s, walk at 0.4 m/s, a 30 N lateral (+y, world) push on the base at 2 s,
# walk and turn (0.3 m/s, 0.3 rad/s) from 2.5 s, stop at 4.5 s; 6 s in all.
name: walk_push
description: "Stand, walk 0.4 m/s, 30 N lateral push at 2 s, turn from 2.5 s, stop at 4.5 s; 6 s."
duration_s: 6.0
events:
  - at: 0.0
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
  - at: 0.5
    velocity: {vx: 0.4, vy: 0.0, wz: 0.0}
  - at: 2.0
    push: {body: base, force: [0.0, 30.0, 0.0], duration: 0.1}
  - at: 2.5
    velocity: {vx: 0.3, vy: 0.0, wz: 0.3}
  - at: 4.5
    velocity: {vx: 0.0, vy: 0.0, wz: 0.0}
