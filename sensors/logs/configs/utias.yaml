# cml run --dataset utias --robot N: default configuration.
# reader: UtiasConfig (odometry and camera noise); filter: FilterConfig; run: RunOptions.
reader:
  noise:
    v_floor: 0.02
    v_fraction: 0.1
    omega_floor: 0.05
    omega_fraction: 0.1
    omega_per_v: 0.2
  sigma_range: 0.15
  sigma_bearing: 0.035
filter:
  association: jcbb
  association_options:
    gate_probability: 0.99
    new_feature_probability: 0.99999
  initialization: immediate
  initial_sigma_xy: 0.01
  initial_sigma_theta_deg: 1.0
run:
  provisional:
    min_observations: 2
    window: 5.0
