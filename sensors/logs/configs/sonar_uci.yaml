# cml run --dataset sonar_uci [FILE]: default configuration.
# reader: UciSonarConfig; frontend: SonarFrontEndConfig; filter: FilterConfig;
# run: RunOptions.
filter:
  association: jcbb
  association_options: {unique_features: false}
  initialization: delayed   # the sonar front end groups returns over several poses
  delayed:
    window: 40
    keep: oldest
    min_spacing: 0.1
    grouping: external
