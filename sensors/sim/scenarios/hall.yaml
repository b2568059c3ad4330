# Explore and return in a hall like the one of paper 001, section 2: a 20 m x 15 m hall
# with a partition wall, a recess and eight wood-clad pillars, eight people walking
# through it, a SICK LMS-like scanner (180 deg at 0.5 deg, 1 cm noise, 5 Hz) and wheel
# odometry on a floor of tiles and carpet mats (low and high slip). The teleoperated
# exploration is about 110 m long; the filter starts with 0.35 m of position uncertainty.
# Run with: cml explore sensors/sim/scenarios/hall.yaml
name: hall
seed: 1
world:
  walls:
    - [[0.0, 0.0], [20.0, 0.0]]
    - [[20.0, 0.0], [20.0, 15.0]]
    - [[20.0, 15.0], [9.0, 15.0]]
    - [[9.0, 15.0], [9.0, 15.8]]
    - [[9.0, 15.8], [6.0, 15.8]]
    - [[6.0, 15.8], [6.0, 15.0]]
    - [[6.0, 15.0], [0.0, 15.0]]
    - [[0.0, 15.0], [0.0, 0.0]]
    - [[10.0, 0.0], [10.0, 0.8]]
  pillars:
    - [4.0, 5.0, 0.35]
    - [8.0, 5.0, 0.35]
    - [12.0, 5.0, 0.35]
    - [16.0, 5.0, 0.35]
    - [4.0, 10.0, 0.35]
    - [8.0, 10.0, 0.35]
    - [12.0, 10.0, 0.35]
    - [16.0, 10.0, 0.35]
  people: {count: 8, speed: [0.5, 1.5], radius: [0.2, 0.3], seed: 7}
trajectory:
  waypoints: [[2.0, 2.0], [18.0, 2.0], [18.0, 7.5], [2.0, 7.5], [2.0, 13.0], [18.0, 13.0],
              [14.0, 13.0], [14.0, 2.5], [6.0, 2.5], [6.0, 12.5], [10.0, 12.5], [10.0, 7.5],
              [2.5, 7.5], [2.5, 11.0]]
  loops: 0.92
  speed: 0.5
  dt: 0.1
  turn_gain: 2.0
  max_turn_deg: 45.0
  switch_distance: 0.4
robot: {sigma_v: 0.01, sigma_omega_deg: 0.5}
sensors:
  - {type: laser, model: sick_lms, resolution_deg: 0.5, range_mode: 80m, sigma_range: 0.01,
     rate_hz: 5, trees: true}
filter:
  association: jcbb
  linearization: fej
  initial_sigma_xy: 0.35
  transient: {confirm_views: 4, confirm_time_s: 1.0}
explore:
  markers: {spacing: 1.5}
  homing: {speed: 0.4, switch_distance: 0.5, park_tolerance: 0.005}
  floor: {cell: 1.0, mat_fraction: 0.5, tile_slip: 0.02, mat_slip: 0.06, seed: 3}
