# cml run --dataset urg FILE: default configuration.
# reader: UrgConfig (rover geometry, wheel noise); frontend: ScanFrontEndConfig;
# filter: FilterConfig; run: RunOptions.
reader:
  wheel_noise: 0.03
frontend:
  kind: segments
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 3.0
