# cml run --dataset utias --robot N: default configuration.
# reader: UtiasConfig (odometry and camera noise); filter: FilterConfig; run: RunOptions.
#
# Odometry calibration, fitted against Vicon on all five robots of dataset 6 (system
# identification; one set for every robot): the motion follows the commands by about
# 0.15 s; over 2 s windows the Vicon heading change is 0.91 x the commanded one minus
# 0.0023 rad/s (per robot: scale 0.90-0.93, bias -0.0012 to -0.0029 rad/s), the distance
# 0.93 x the commanded one (0.91-0.95). With these, dead reckoning's heading error over
# 50 s windows drops from 0.30 to 0.24 rad RMS (mean of the robots).
# Noise: over 2 s windows the heading error has standard deviation about 0.014 rad/s^0.5
# driving straight and grows with the turn rate (about 0.12-0.15 |omega|); the distance
# error is about 15 % of the distance. The floors below are larger than the fitted ones
# (0.03 instead of 0.014 rad/s): with the fitted floor the filter is overconfident after
# the 30-80 s stretches without landmarks and JCBB then mis-associates (benchmarks/README.md).
reader:
  odometry_lag: 0.15
  v_scale: 0.93
  omega_scale: 0.91
  omega_bias: -0.0023
  noise:
    v_floor: 0.01
    v_fraction: 0.15
    omega_floor: 0.03
    omega_fraction: 0.15
    omega_per_v: 0.0
  # measurement noise against Vicon (all robots): bearing MAD 0.005-0.01 rad, range MAD
  # 0.05-0.08 m at 1-2 m growing to 0.2-0.33 m at 4-8 m; the range errors of successive
  # readings of a landmark are strongly correlated (0.9), which the EKF's independent
  # noise does not model: the range standard deviation is taken on the large side.
  sigma_range: 0.05         # m at zero range
  range_fraction: 0.1       # m per m of range
  sigma_bearing: 0.01       # rad
filter:
  association: jcbb
  association_options:
    gate_probability: 0.99
    new_feature_probability: 0.9999999
    # a few measurements per frame: a generous CPU budget keeps JCBB exhaustive, so
    # that runs do not depend on the machine's load (the 0.04 s default was hit on a
    # loaded machine and changed the association, and with it the figures)
    time_budget: 1.0
    # with `association: known` (the barcodes): 13 readings of dataset 6 carry a barcode
    # read off another landmark (2.6-3 rad of bearing error); a pairing by barcode beyond
    # this chi-square gate is an outlier (counted in summary.json, `known_association`)
    known_gate_probability: 0.999
  initialization: immediate
  initial_sigma_xy: 0.01
  initial_sigma_theta_deg: 1.0
run:
  provisional:
    min_observations: 3
    window: 10.0
