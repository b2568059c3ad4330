# Huang, Mourikis & Roumeliotis (FEJ-EKF 2008, IJRR 2010) consistency setup: 10 loops of a
# circle of radius 10 m at 0.25 m/s with dt = 1 s (2500 steps), 20 point landmarks within
# 0.5-5 m of the path, range-bearing sensor of 5 m range observing at every step.
# The landmark layout is ours (20 angles 18 deg apart with jitter, alternately inside and
# outside the circle, distances to the path uniform in 0.5-5 m, generator seed 2008); the
# noise levels are ours too: odometry speed std 2 % of v, turn-rate std 1 deg/s per 1 s
# step; range std 0.1 m, bearing std 3 deg. They keep the errors inside the region where
# the EKF's linearization holds, so the ideal EKF (Jacobians at the truth) is consistent and
# validates the harness: with a turn-rate std of 2 deg/s, 10-20 s of dead reckoning between
# landmark fixes already bend the position error out of Gaussian (ANEES 4-5 without
# landmarks after 20 steps) and even the ideal EKF ends optimistic (benchmarks/README.md).
name: huang_circle
seed: 2008
world:
  landmarks: [[6.39, 0.51], [9.80, 3.95], [5.05, 3.30], [8.37, 12.11], [2.68, 6.30],
              [-0.82, 10.66], [-1.52, 5.37], [-9.21, 11.39], [-6.23, 4.45], [-13.08, 5.59],
              [-9.28, 0.09], [-13.36, -4.13], [-4.69, -3.40], [-6.95, -9.86], [-2.80, -6.38],
              [1.24, -12.62], [1.43, -6.03], [5.91, -9.19], [4.78, -3.66], [13.37, -4.32]]
trajectory:
  circle: {radius: 10.0, center: [0.0, 0.0]}
  speed: 0.25
  loops: 10
  dt: 1.0
  max_steps: 2500
robot: {sigma_v: 0.005, sigma_omega_deg: 1.0}
sensors:
  - {type: range_bearing, max_range: 5.0, fov_deg: 360, rate_hz: 1.0,
     sigma_range: 0.1, sigma_bearing_deg: 3.0, clutter: 0.0}
filter: {linearization: standard, association: known}
