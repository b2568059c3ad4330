# Bailey, Nieto, Guivant, Stevens & Nebot (2006), "Consistency of the EKF-SLAM algorithm":
# their simulator parameters on a two-loop route. The route (a 545 m loop driven twice)
# and the 40 landmarks placed 4-25 m from it are ours, in the style of their example map.
#   speed 3 m/s; controls at 40 Hz (dt = 0.025 s) with sigma_v = 0.3 m/s;
#   observations at 5 Hz, 360 deg, range 30 m, sigma_r = 0.1 m, sigma_b = 1 deg;
#   gates: d^2 = 4 to associate, 25 to create a feature (for the nn/jcbb variants:
#   P(chi2_2 <= 4) = 0.8647, P(chi2_2 <= 25) = 0.9999963); known association by default,
#   as in their consistency experiments.
# Their vehicle is a bicycle with wheelbase B = 4 m steered with sigma_steer = 3 deg; the
# kernel's motion model is a unicycle (v, omega), so the steering noise becomes turn-rate
# noise through omega = v tan(G) / B: sigma_omega = (v / B) sigma_steer at G ~ 0,
# = 3 / 4 * 3 deg = 2.25 deg/s per control step. Their 30 deg steering limit becomes
# max omega = v tan(30 deg) / B = 24.8 deg/s; waypoints count as reached within 1 m.
name: bailey_two_loops
seed: 2006
world:
  landmarks: [[7.2, 19.5], [5.3, 127.8], [-50.8, 28.7], [50.7, -35.1], [160.1, 64.7],
              [35.8, -18.7], [174.3, 19.1], [98.0, 72.6], [95.1, 5.4], [150.0, -10.2],
              [134.9, 20.7], [-6.5, 118.4], [-23.4, 54.3], [-27.9, -13.2], [-7.5, 87.3],
              [-4.4, 108.1], [67.9, -35.6], [20.2, -25.3], [-69.5, 65.1], [131.4, 97.3],
              [89.1, 80.7], [42.5, 70.0], [158.1, 14.7], [106.9, -23.6], [94.6, -32.6],
              [71.7, 89.0], [172.8, 52.5], [122.7, 68.6], [-18.8, 16.8], [72.1, 67.4],
              [90.7, -23.8], [127.7, -30.2], [-64.1, 84.1], [-9.2, 29.2], [112.7, 100.5],
              [109.8, -31.3], [58.7, 106.3], [64.4, 60.9], [135.8, 58.2], [16.7, 130.0]]
trajectory:
  waypoints: [[0.0, 0.0], [60.0, -20.0], [130.0, -10.0], [160.0, 40.0], [120.0, 90.0],
              [50.0, 80.0], [10.0, 110.0], [-50.0, 70.0], [-40.0, 20.0]]
  speed: 3.0
  loops: 2
  dt: 0.025
  turn_gain: 2.0
  max_turn_deg: 24.8
  switch_distance: 1.0
robot: {sigma_v: 0.3, sigma_omega_deg: 2.25}
sensors:
  - {type: range_bearing, max_range: 30.0, fov_deg: 360, rate_hz: 5.0,
     sigma_range: 0.1, sigma_bearing_deg: 1.0, clutter: 0.0}
filter:
  linearization: standard
  association: known
  association_options: {gate_probability: 0.8647, new_feature_probability: 0.9999963}
