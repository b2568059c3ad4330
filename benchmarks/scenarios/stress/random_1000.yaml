# Stress family: 1000 random landmarks. Uniform at 1 per 40 m^2 over a 200 x 200 m region (one
# draw per seed; no pairing should be ambiguous at this density), covered by a lawnmower of
# legs 20 m apart at 2 m/s. Range-bearing 15 m, 180 deg, 2 Hz, 5 cm / 1 deg; odometry
# 0.05 m/s and 2 deg/s per 0.25 s step. JCBB at 0.999.
name: random_1000
seed: 210
world:
  landmarks: {random: {density: 0.025, region: [0.0, 0.0, 200.0, 200.0]}}
trajectory: {lawnmower: {region: [10.0, 10.0, 190.0, 190.0], spacing: 20.0}, speed: 2.0,
             loops: 1, dt: 0.25, switch_distance: 1.5}
robot: {sigma_v: 0.05, sigma_omega_deg: 2.0}
sensors:
  - {type: range_bearing, max_range: 15.0, fov_deg: 180, rate_hz: 2.0, sigma_range: 0.05,
     sigma_bearing_deg: 1.0, clutter: 0}
filter: {linearization: standard, association: jcbb,
         association_options: {gate_probability: 0.999}}
