# cml run --dataset victoria-park: default configuration.
# reader: VictoriaParkConfig (car model, input noise, tree measurement noise);
# filter: FilterConfig; run: RunOptions.
reader:
  noise:
    sigma_speed: 0.5        # m/s
    speed_fraction: 0.05
    sigma_steer: 0.0524     # rad (3 deg)
  sigma_range: 0.5          # m
  sigma_bearing: 0.0175     # rad (1 deg)
  max_range: 75.0
filter:
  association: jcbb
  association_options:
    gate_probability: 0.99
    new_feature_probability: 0.99999
    max_range: 80.0
    time_budget: 0.05
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 3.0
