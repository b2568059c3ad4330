# cml run --dataset urg FILE: default configuration.
# reader: UrgConfig (rover geometry, wheel noise); frontend: ScanFrontEndConfig;
# odometry: ScanOdometryConfig; filter: FilterConfig; run: RunOptions.
reader:
  wheel_noise: 0.03
frontend:
  kind: segments
  line_sigma_rho: 0.03      # m, wall roughness beyond the beams' noise
  line_sigma_theta: 0.0175  # rad (1 deg)
odometry:
  # Motion input of the EKF: wheel (encoder odometry) or icp (scan-to-scan point-to-line
  # ICP seeded by the wheels, falling back to them when a match is refused). The log has
  # no reference to choose by; icp as on the CARMEN logs (the scan-matching baseline
  # ranks the wheels worst on this log by overlap residual). Covariance model and
  # refusal rules: the ScanOdometryConfig defaults (see carmen.yaml).
  source: icp
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 3.0
