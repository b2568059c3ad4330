# The setting of paper 002 for `cml scanmatch --config`: the plain sum of distances
# (D_sum, section 2.3) and scan-to-scan matching chained by eq. (4) (the local map is the
# previous scan only).
dt_simplex:
  cost: sum
local_map:
  scans: 1
  keyframe_distance: 0.0
  keyframe_angle: 0.0
