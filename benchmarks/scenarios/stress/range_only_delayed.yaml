# Stress family: range-only delayed mapping with long straight legs. 25 landmarks around a
# 30 x 20 m rectangle (spread evenly along it, alternately inside and outside, 1-4 m off the
# path; one layout per seed), driven twice at 1 m/s, the robot starting a third of the way
# along a 30 m side. Range-only sensor at 2 Hz, 10 m, 360 deg; known association; delayed
# initialization from buffered returns at several trajectory states.
name: range_only_delayed
seed: 301
world:
  landmarks: {clusters: {count: 25, size: [1, 1], offset: [1.0, 4.0], separation: 2.0}}
trajectory: {rectangle: {size: [30.0, 20.0], start: 0.33}, speed: 1.0, loops: 2, dt: 0.1}
robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
sensors:
  - {type: range_only, max_range: 10.0, fov_deg: 360, rate_hz: 2.0, sigma_range: 0.05,
     clutter: 0}
filter:
  linearization: standard
  association: known
  initialization: delayed
  delayed: {window: 40, max_condition: 6.0, min_baseline: 0.5, min_spacing: 0.25}
