# cml run --dataset carmen FILE: default configuration.
# reader: CarmenConfig; frontend: ScanFrontEndConfig; filter: FilterConfig; run: RunOptions.
reader:
  noise:
    trans_per_m: 0.05
    rot_per_m: 0.02
    rot_per_rad: 0.05
frontend:
  kind: segments
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 5.0
