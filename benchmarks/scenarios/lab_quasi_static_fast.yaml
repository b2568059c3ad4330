# Quasi-static laboratory (paper 000, section 4): a 12 m x 8 m room with walls, a door in
# the top wall (and a corridor wall behind it), a power supply P, a robot controller R,
# chairs C1-C3 (seat outlines), small boxes and two tables of which the laser sees only
# the 5 cm legs. The robot drives the same loop twice at 0.6 m/s (692 steps, LADAR at
# 5 Hz); at step 349, when the first pass is complete, the world changes as in the
# paper's second test: chairs C5 (next to C1 and P) and C6 are added, the small box 5 is
# moved and the door is closed.
# Run: cml regions benchmarks/scenarios/lab_quasi_static_fast.yaml [--mode map|cml] (the region map;
# cml simulate maps the LADAR's line segments instead)
name: lab_quasi_static_fast
seed: 3
world:
  walls:
  - [[0, 0], [12, 0]]
  - [[12, 0], [12, 8]]
  - [[12, 8], [6, 8]]
  - [[5, 8], [0, 8]]
  - [[0, 8], [0, 0]]
  - [[3, 10], [8, 10]]
  polygons:
  - {id: P, points: [[0.3, 6.8], [0.9, 6.8], [0.9, 7.6], [0.3, 7.6]]}
  - {id: R, points: [[10.8, 0.3], [11.6, 0.3], [11.6, 0.9], [10.8, 0.9]]}
  - {id: C1, points: [[1.475, 5.975], [1.925, 5.975], [1.925, 6.425], [1.475, 6.425]]}
  - {id: C2, points: [[6.375, 6.575], [6.825, 6.575], [6.825, 7.025], [6.375, 7.025]]}
  - {id: C3, points: [[10.375, 1.675], [10.825, 1.675], [10.825, 2.125], [10.375, 2.125]]}
  - {id: box1, points: [[2.25, 0.95], [2.55, 0.95], [2.55, 1.25], [2.25, 1.25]]}
  - {id: box2, points: [[4.025, 6.725], [4.375, 6.725], [4.375, 7.075], [4.025, 7.075]]}
  - {id: box3, points: [[11.25, 4.0], [11.55, 4.0], [11.55, 4.4], [11.25, 4.4]]}
  - {id: box5, points: [[5.85, 1.15], [6.15, 1.15], [6.15, 1.45], [5.85, 1.45]]}
  - {id: T1_leg0, points: [[2.975, 0.475], [3.025, 0.475], [3.025, 0.525], [2.975, 0.525]]}
  - {id: T1_leg1, points: [[4.575, 0.475], [4.625, 0.475], [4.625, 0.525], [4.575, 0.525]]}
  - {id: T1_leg2, points: [[4.575, 1.175], [4.625, 1.175], [4.625, 1.225], [4.575, 1.225]]}
  - {id: T1_leg3, points: [[2.975, 1.175], [3.025, 1.175], [3.025, 1.225], [2.975, 1.225]]}
  - {id: T2_leg0, points: [[7.575, 6.575], [7.625, 6.575], [7.625, 6.625], [7.575, 6.625]]}
  - {id: T2_leg1, points: [[9.375, 6.575], [9.425, 6.575], [9.425, 6.625], [9.375, 6.625]]}
  - {id: T2_leg2, points: [[9.375, 7.475], [9.425, 7.475], [9.425, 7.525], [9.375, 7.525]]}
  - {id: T2_leg3, points: [[7.575, 7.475], [7.625, 7.475], [7.625, 7.525], [7.575, 7.525]]}
  changes:
  - {step: 349, action: add, polygon: {id: C5, points: [[1.125, 6.825], [1.575, 6.825], [1.575, 7.275], [1.125, 7.275]]}}
  - {step: 349, action: add, polygon: {id: C6, points: [[8.575, 1.675], [9.025, 1.675], [9.025, 2.125], [8.575, 2.125]]}}
  - {step: 349, action: move, id: box5, by: [1.2, 0.4]}
  - {step: 349, action: add, polygon: {id: door, points: [[5.0, 7.96], [6.0, 7.96], [6.0, 8.04], [5.0, 8.04]]}}
trajectory:
  waypoints: [[1.8, 3.0], [10.2, 3.0], [10.2, 5.0], [1.8, 5.0]]
  speed: 0.6
  loops: 2
  dt: 0.1
  switch_distance: 0.5
  turn_gain: 1.5
  max_turn_deg: 40.0
robot: {sigma_v: 0.02, sigma_omega_deg: 1.0}
sensors:
- {type: laser, model: ladar, rate_hz: 5, sigma_range: 0.02, max_range: 8.0}
filter: {association: nn}
regions:
  d_th: 0.2
  n_l: 5
  d_c: 6.0
  noise: {shape_fraction: 0.5}
  landmarks: {max_lambda1: 0.25, min_points: 5}
  draw: {circle_below: 0.2, length_scale: 1.0}
  mode: map
