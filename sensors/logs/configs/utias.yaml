# cml run --dataset utias --robot N: default configuration.
# reader: UtiasConfig (odometry and camera noise); filter: FilterConfig; run: RunOptions.
reader:
  noise:
    v_floor: 0.02
    v_fraction: 0.1
    omega_floor: 0.05
    omega_fraction: 0.1
    omega_per_v: 0.2
  # measurement noise measured against Vicon (robot 2, 3): range std about 0.07 m at
  # 1-2 m growing to 0.25 m at 4-7 m, bearing std about 0.5 deg
  sigma_range: 0.05         # m at zero range
  range_fraction: 0.05      # m per m of range
  sigma_bearing: 0.015      # rad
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
