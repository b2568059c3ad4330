# A rectangular corridor loop, 40 m x 15 m along its centre line and 3 m wide (8 walls),
# mapped with line features from a simulated IBEO LADAR (271 beams, paper-000 numbering,
# 0.2 m behind the robot centre) and JCBB.
name: corridor_ladar
seed: 3
world:
  walls:
    - [[-1.5, -1.5], [41.5, -1.5]]
    - [[41.5, -1.5], [41.5, 16.5]]
    - [[41.5, 16.5], [-1.5, 16.5]]
    - [[-1.5, 16.5], [-1.5, -1.5]]
    - [[1.5, 1.5], [38.5, 1.5]]
    - [[38.5, 1.5], [38.5, 13.5]]
    - [[38.5, 13.5], [1.5, 13.5]]
    - [[1.5, 13.5], [1.5, 1.5]]
trajectory:
  waypoints: [[0.0, 0.0], [40.0, 0.0], [40.0, 15.0], [0.0, 15.0]]
  speed: 1.0
  loops: 1
  dt: 0.1
  switch_distance: 0.8
robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
sensors:
  - {type: laser, model: ladar, l_d: 0.2, rate_hz: 5}
filter: {linearization: standard, association: jcbb}
