# cml run --dataset rosbag BAG: default configuration.
# reader: RosbagConfig; frontend: ScanFrontEndConfig; odometry: ScanOdometryConfig;
# filter: FilterConfig; run: RunOptions.
reader:
  scan_topics: []           # empty: every sensor_msgs/LaserScan topic
  laser_pose: [0.0, 0.0, 0.0]
frontend:
  kind: segments
  line_sigma_rho: 0.03      # m, wall roughness beyond the beams' noise
  line_sigma_theta: 0.035   # rad
odometry:
  source: wheel             # the bag's nav_msgs/Odometry; icp: scan matching seeded by it
filter:
  association: jcbb
  initialization: immediate
run:
  provisional:
    min_observations: 2
    window: 5.0
