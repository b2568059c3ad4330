# cml run --dataset carmen FILE: default configuration.
# reader: CarmenConfig; frontend: ScanFrontEndConfig; filter: FilterConfig; run: RunOptions.
reader:
  noise:
    trans_per_m: 0.05
    rot_per_m: 0.02
    rot_per_rad: 0.05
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
    window: 5.0
