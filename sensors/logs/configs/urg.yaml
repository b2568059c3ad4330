# cml run --dataset urg FILE: default configuration.
# reader: UrgConfig (rover geometry, wheel noise); frontend: ScanFrontEndConfig;
# filter: FilterConfig; run: RunOptions.
reader:
  wheel_noise: 0.03
frontend:
  kind: segments
  line_sigma_rho: 0.03      # m, wall roughness beyond the beams' noise
  line_sigma_theta: 0.0175  # rad (1 deg)
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 3.0
