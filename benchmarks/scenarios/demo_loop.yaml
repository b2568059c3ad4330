# Built-in demo: a 200 m rectangular loop (70 m x 30 m) among 100 point landmarks,
# range-bearing sensor, known association.
name: demo_loop
seed: 7
world:
  landmarks: {random: {count: 100, region: [-12.0, -12.0, 82.0, 42.0]}}
trajectory:
  waypoints: [[0.0, 0.0], [70.0, 0.0], [70.0, 30.0], [0.0, 30.0]]
  speed: 2.0
  loops: 1
  dt: 0.1
  switch_distance: 2.0
robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
sensors:
  - {type: range_bearing, max_range: 20.0, fov_deg: 180, rate_hz: 5,
     sigma_range: 0.1, sigma_bearing_deg: 1.0, clutter: 0.0}
filter: {linearization: standard, association: known}
