# The paper's Fig. 7 experiment: walk at 0.2 m/s from the standing start; at 1.83 s, with the left
# foot in stance and the right one swinging (the default gait), a 100 N leftward (+y, world) push
# on the base for 0.1 s; walk on until 3.5 s. `wbmpc bench push-collision` runs it three ways.
name: push_lateral
description: "Walk 0.2 m/s; 100 N leftward push on the base for 0.1 s at 1.83 s (left stance, right swing); 3.5 s."
duration_s: 3.5
events:
  - at: 0.0
    velocity: {vx: 0.2, vy: 0.0, wz: 0.0}
  - at: 1.83
    push: {body: base, force: [0.0, 100.0, 0.0], duration: 0.1}
