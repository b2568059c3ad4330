# Delayed mapping with a bearing-only sensor (paper 001, section 4): a circular loop of
# radius 10 m among 30 point landmarks, every one within the sensor's reach of part of the
# loop. One bearing fixes only a ray, so every landmark is initialized from buffered
# returns taken at several trajectory states (two rays, then batch-updated with the other
# bearings).
name: bearing_only_loop
seed: 3
world:
  landmarks: {random: {count: 30, region: [-15.0, -15.0, 15.0, 15.0]}}
trajectory: {circle: {radius: 10.0}, speed: 1.5, loops: 1.1, dt: 0.1}
robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
sensors:
  - {type: bearing_only, max_range: 12.0, fov_deg: 360, rate_hz: 5, sigma_bearing_deg: 1.0,
     clutter: 0.0}
filter:
  linearization: standard
  association: known
  initialization: delayed
  delayed: {window: 40, max_condition: 6.0, min_baseline: 0.5, min_spacing: 0.25}
