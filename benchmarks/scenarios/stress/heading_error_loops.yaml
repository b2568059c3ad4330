# Stress family: heading-error loops. The close-pairs world (square 40 m loop, two laps,
# clusters of 2-3 landmarks 0.5-0.8 m apart) driven with a turn-rate noise of 10 deg/s per
# 0.2 s step, so the loop closes with a heading error of several degrees: predicted far
# returns are rotated onto their mates. Range-bearing 12 m, 180 deg, 2.5 Hz, 8 cm / 1 deg.
name: heading_error_loops
seed: 102
world:
  landmarks: {clusters: {count: 24, size: [2, 3], spacing: [0.5, 0.8], offset: [3.0, 5.0],
                         separation: 2.0}}
trajectory: {rectangle: {size: [40.0, 40.0]}, speed: 2.0, loops: 2, dt: 0.2,
             switch_distance: 1.5}
robot: {sigma_v: 0.05, sigma_omega_deg: 10.0}
sensors:
  - {type: range_bearing, max_range: 12.0, fov_deg: 180, rate_hz: 2.5, sigma_range: 0.08,
     sigma_bearing_deg: 1.0, clutter: 0}
filter: {linearization: standard, association: jcbb,
         association_options: {gate_probability: 0.999}}
