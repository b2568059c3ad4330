# Stress family: clutter of 5 per scan. The close-pairs world (square 40 m loop, two laps,
# clusters of 2-3 landmarks 0.5-0.8 m apart) with a Poisson number of spurious returns
# (mean 5 per scan) uniform over the field of view, unlabelled. Delayed initialization, so
# clutter is buffered and must be confirmed before it becomes a feature; a feature
# predicted in view and not paired at 8 scans in a row is deleted (paper 001 keeps
# only confirmed features: one born from clutter is not seen again; without deletion
# 2-9 such features stayed per run at 5 per scan). JCBB at 0.999.
name: clutter_5
seed: 106
world:
  landmarks: {clusters: {count: 24, size: [2, 3], spacing: [0.5, 0.8], offset: [3.0, 5.0],
                         separation: 2.0}}
trajectory: {rectangle: {size: [40.0, 40.0]}, speed: 2.0, loops: 2, dt: 0.2,
             switch_distance: 1.5}
robot: {sigma_v: 0.05, sigma_omega_deg: 3.0}
sensors:
  - {type: range_bearing, max_range: 12.0, fov_deg: 180, rate_hz: 2.5, sigma_range: 0.08,
     sigma_bearing_deg: 1.0, clutter: 5}
filter: {linearization: standard, association: jcbb, initialization: delayed,
         deletion: {misses: 8},
         association_options: {gate_probability: 0.999}}
