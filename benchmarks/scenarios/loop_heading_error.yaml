# Data-association scenario (c): the loop of scenario (a) driven with a noisier turn rate,
# so the loop closes with a large accumulated heading error: over seeds 1-10 it peaks at
# 4.3-8.0 deg (filter sigma 2.4-2.8 deg) in the 8 s before the first landmarks are seen
# again, against 2.5-5.3 deg in scenario (a). The predicted returns of the first landmarks
# are rotated about the robot by that error, which shifts far returns onto their mates.
# JCBB must pair none wrongly.
# Landmarks: 24 clusters, one every 5 m of path along a 40 m x 20 m rectangular loop,
# alternately left and right of it (3-5 m off), in the cycle pair, pair, triple (56
# landmarks); cluster mates are 0.45 m apart (pairs at random orientations, triples
# equilateral). Generated once (numpy default_rng(2024)) and written out below.
# Sensing: range-bearing, 10 m, 180 deg, 2.5 Hz, sigma 0.03 m / 0.3 deg. Odometry: sigma_v
# 0.1 m/s, turn-rate noise 10 deg/s, so each scan interval (0.4 s) adds about 2.8 deg of
# heading uncertainty: every return of a scan is shifted the same way.
# The spacing is about 2.5 sigma of the predicted measurement: the major semi-axis of a
# return's predicted position uncertainty (robot after the scan interval, map, sensor) has
# a median of 0.18 m (quartiles 0.14-0.24 m), so a return is often individually compatible
# with a mate's feature; gates at probability 0.999 (individual and joint).
name: loop_heading_error
seed: 1
world:
  landmarks: [[3.17, 4.56], [2.81, 4.83],
              [7.33, -4.85], [7.71, -4.61],
              [12.63, 4.15], [12.56, 3.71], [12.98, 3.87],
              [17.92, -3.42], [17.97, -2.97],
              [22.25, 4.37], [22.49, 4.76],
              [26.82, -3.47], [27.09, -3.83], [27.26, -3.41],
              [32.40, 3.06], [32.70, 3.39],
              [37.47, -3.83], [37.78, -3.50],
              [35.36, 2.83], [35.12, 2.45], [35.57, 2.43],
              [44.08, 7.32], [44.51, 7.43],
              [36.42, 12.16], [36.34, 12.61],
              [43.79, 17.37], [43.81, 16.92], [44.19, 17.16],
              [37.36, 16.01], [37.58, 16.40],
              [32.47, 23.47], [32.37, 23.91],
              [27.71, 16.33], [27.49, 15.94], [27.94, 15.95],
              [22.66, 23.95], [22.21, 24.03],
              [17.37, 16.55], [17.23, 16.98],
              [13.03, 23.22], [12.63, 23.43], [12.64, 22.98],
              [7.14, 16.94], [7.59, 16.96],
              [2.50, 24.65], [2.90, 24.85],
              [4.53, 17.68], [4.39, 17.25], [4.83, 17.34],
              [-3.32, 12.36], [-3.58, 12.72],
              [2.85, 7.68], [3.26, 7.86],
              [-4.15, 2.71], [-4.57, 2.55], [-4.23, 2.26]]
trajectory:
  waypoints: [[0.0, 0.0], [40.0, 0.0], [40.0, 20.0], [0.0, 20.0]]
  speed: 2.0
  loops: 1.25
  dt: 0.2
  switch_distance: 1.5
robot: {sigma_v: 0.1, sigma_omega_deg: 10}
sensors:
  - {type: range_bearing, max_range: 10.0, fov_deg: 180, rate_hz: 2.5,
     sigma_range: 0.03, sigma_bearing_deg: 0.3, clutter: 0}
filter: {linearization: standard, association: jcbb,
         association_options: {gate_probability: 0.999}}
