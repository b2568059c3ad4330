# cml run --dataset carmen FILE: default configuration.
# reader: CarmenConfig; frontend: ScanFrontEndConfig; odometry: ScanOdometryConfig;
# filter: FilterConfig; run: RunOptions.
reader:
  noise:
    trans_per_m: 0.05
    rot_per_m: 0.02
    rot_per_rad: 0.05
frontend:
  kind: segments
  line_sigma_rho: 0.03      # m, wall roughness beyond the beams' noise
  line_sigma_theta: 0.035   # rad (2 deg); 1 deg left the Intel heading 20 deg off
odometry:
  # Motion input of the EKF: wheel (the log's ODOM) or icp (scan-to-scan point-to-line
  # ICP seeded by the wheels, falling back to them when a match is refused). On the
  # Intel log (scans ~3 s apart) the wheel increments err by 2.5-3.9 cm and 2.6 deg per
  # step and the line map falls apart (ATE 12 m); ICP increments err by 1.3 cm and
  # 0.36 deg (median against the corrected poses) and the map holds (ATE ~1.2 m).
  source: icp
  # Covariance of a matched increment: hessian_scale * max(s2, residual_floor^2) * H^-1
  # plus trans_per_m^2 d + trans_floor^2 (x, y) and rot_per_rad^2 |dtheta| + rot_floor^2;
  # calibrated on the Intel log (increment NEES median 2.0, chi2(3) median 2.37).
  hessian_scale: 10.0
  residual_floor: 0.01      # m
  trans_per_m: 0.02         # m / sqrt(m)
  trans_floor: 0.02         # m
  rot_per_rad: 0.01         # rad / sqrt(rad)
  rot_floor: 0.0052         # rad (0.3 deg)
  # A match is accepted on its own statistics (odometry.quality: overlap and residuals
  # against the noise expected at that range and point spacing), not a fixed residual.
  # A wheel-seeded match this far from the seed, or a missing wheel increment, starts a
  # global rotation/translation search (odometry.global_search).
  max_deviation_trans: 0.5  # m
  max_deviation_rot: 0.35   # rad (20 deg)
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 5.0
