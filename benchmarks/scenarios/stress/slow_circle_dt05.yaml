# Stress family: slow circle at a long step. 4 loops of a circle of radius 8 m at 0.3 m/s
# with dt = 0.5 s, 16 point landmarks spread along the circle alternately inside
# and outside it, 1.5-4 m off the path (one drawn per seed); range-bearing at 1 Hz, 6 m,
# 360 deg, 5 cm / 2 deg. Odometry noise 0.01 m/s and 1 deg/s per step.
name: slow_circle_dt05
seed: 105
world:
  landmarks: {clusters: {count: 16, size: [1, 1], offset: [1.5, 4.0], separation: 2.0}}
trajectory: {circle: {radius: 8.0}, speed: 0.3, loops: 4, dt: 0.5}
robot: {sigma_v: 0.01, sigma_omega_deg: 1.0}
sensors:
  - {type: range_bearing, max_range: 6.0, fov_deg: 360, rate_hz: 1.0, sigma_range: 0.05,
     sigma_bearing_deg: 2.0, clutter: 0}
filter: {linearization: standard, association: known}
