# Stress family: close pairs and triples. A square 40 m loop driven twice at 2 m/s among 24
# clusters of 2-3 landmarks (mates 0.5-0.8 m apart, a pair at a random orientation, a
# triple equilateral), spread evenly along the first lap alternately left and right of it,
# 3-5 m off the path (one layout per seed). Range-bearing 12 m, 180 deg, 2.5 Hz, 8 cm /
# 1 deg; odometry 0.05 m/s and 3 deg/s per 0.2 s step; no clutter. JCBB at 0.999.
name: close_pairs
seed: 101
world:
  landmarks: {clusters: {count: 24, size: [2, 3], spacing: [0.5, 0.8], offset: [3.0, 5.0],
                         separation: 2.0}}
trajectory: {rectangle: {size: [40.0, 40.0]}, speed: 2.0, loops: 2, dt: 0.2,
             switch_distance: 1.5}
robot: {sigma_v: 0.05, sigma_omega_deg: 3.0}
sensors:
  - {type: range_bearing, max_range: 12.0, fov_deg: 180, rate_hz: 2.5, sigma_range: 0.08,
     sigma_bearing_deg: 1.0, clutter: 0}
filter: {linearization: standard, association: jcbb,
         association_options: {gate_probability: 0.999}}
