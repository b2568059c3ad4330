# Sonar CML in a corridor with door mouldings (paper 001, sections 3-4, Figs. 13-18).
#
# World: a 30 m corridor, 2.4 m wide, closed at both ends; in its walls eight door
# recesses (1 m wide, 30 cm deep) and four pilasters (30 cm wide, 10 cm proud). The same
# world is mapped with a laser in laser_corridor_same_world.yaml.
# Robot: 0.5 m/s, twice back and forth on two lanes 0.6 m apart, turning at the ends
# (about 2300 steps of 0.1 s).
# Sensor: a B21-like ring of 24 Polaroid sonars (30 deg beams, 0.15-10.7 m, 1 % noise,
# specular walls within 5 deg of normal incidence, corners and edges as points, 2 %
# multipath) firing at 10 Hz.
# Filter: sonar returns only. JCBB pairs returns with mapped walls and corners (several
# returns may come from one wall: unique_features false; the time budget is generous so
# that the node budget alone bounds the search and runs repeat exactly; JCBB's ambiguity
# rule is off, ambiguity_odds 0: a wall return near a corner is explained almost equally
# by the wall and the corner, and the returns it would leave out are buffered by the
# delayed initializer, where the Hough grouping made them into duplicate walls). Unexplained
# returns are buffered with trajectory states; every 5 new states the Hough grouping of
# the newest 20 proposes lines and points to the delayed initializer (least squares from
# several trajectory states, batch update). First-estimate Jacobians (fej) keep the
# unobservable orientation of the map from gaining spurious information over the long
# corridor. The delayed initializer's conditioning rule (default thresholds) judges a
# line in a frame local to its views, so a wall 20 m down the corridor is judged as one
# near the origin; the sonar front end screens hypotheses by their geometry as well
# (line extent, point conditioning).
name: sonar_corridor
seed: 1
world:
  walls:
    - [[0, 1.2], [4, 1.2]]
    - [[4, 1.2], [4, 1.5]]
    - [[4, 1.5], [5, 1.5]]
    - [[5, 1.5], [5, 1.2]]
    - [[5, 1.2], [10, 1.2]]
    - [[10, 1.2], [10, 1.5]]
    - [[10, 1.5], [11, 1.5]]
    - [[11, 1.5], [11, 1.2]]
    - [[11, 1.2], [13, 1.2]]
    - [[13, 1.2], [13, 1.1]]
    - [[13, 1.1], [13.3, 1.1]]
    - [[13.3, 1.1], [13.3, 1.2]]
    - [[13.3, 1.2], [16, 1.2]]
    - [[16, 1.2], [16, 1.5]]
    - [[16, 1.5], [17, 1.5]]
    - [[17, 1.5], [17, 1.2]]
    - [[17, 1.2], [22, 1.2]]
    - [[22, 1.2], [22, 1.5]]
    - [[22, 1.5], [23, 1.5]]
    - [[23, 1.5], [23, 1.2]]
    - [[23, 1.2], [26.5, 1.2]]
    - [[26.5, 1.2], [26.5, 1.1]]
    - [[26.5, 1.1], [26.8, 1.1]]
    - [[26.8, 1.1], [26.8, 1.2]]
    - [[26.8, 1.2], [30, 1.2]]
    - [[0, -1.2], [3, -1.2]]
    - [[3, -1.2], [3, -1.1]]
    - [[3, -1.1], [3.3, -1.1]]
    - [[3.3, -1.1], [3.3, -1.2]]
    - [[3.3, -1.2], [7, -1.2]]
    - [[7, -1.2], [7, -1.5]]
    - [[7, -1.5], [8, -1.5]]
    - [[8, -1.5], [8, -1.2]]
    - [[8, -1.2], [13, -1.2]]
    - [[13, -1.2], [13, -1.5]]
    - [[13, -1.5], [14, -1.5]]
    - [[14, -1.5], [14, -1.2]]
    - [[14, -1.2], [19, -1.2]]
    - [[19, -1.2], [19, -1.5]]
    - [[19, -1.5], [20, -1.5]]
    - [[20, -1.5], [20, -1.2]]
    - [[20, -1.2], [25, -1.2]]
    - [[25, -1.2], [25, -1.5]]
    - [[25, -1.5], [26, -1.5]]
    - [[26, -1.5], [26, -1.2]]
    - [[26, -1.2], [28, -1.2]]
    - [[28, -1.2], [28, -1.1]]
    - [[28, -1.1], [28.3, -1.1]]
    - [[28.3, -1.1], [28.3, -1.2]]
    - [[28.3, -1.2], [30, -1.2]]
    - [[0, -1.2], [0, 1.2]]
    - [[30, -1.2], [30, 1.2]]
trajectory:
  waypoints: [[1.5, 0.3], [28.5, 0.3], [28.5, -0.3], [1.5, -0.3]]
  speed: 0.5
  loops: 2
  dt: 0.1
  turn_gain: 2.0
  max_turn_deg: 60.0
  switch_distance: 1.0
robot: {sigma_v: 0.05, sigma_omega_deg: 1.0}
sensors:
  - type: sonar_ring
    count: 24
    beam_width_deg: 30
    min_range: 0.15
    max_range: 10.7
    sigma_range_frac: 0.01
    rate_hz: 10
    incidence_tol_deg: 5
    multipath_rate: 0.02
    radius: 0.25
    frontend:
      every: 5
      hough: {batch_positions: 20, line_votes: 10, line_selection_margin: 25.0}
filter:
  linearization: fej
  association: jcbb
  association_options: {unique_features: false, time_budget: 10.0, ambiguity_odds: 0}
  initialization: delayed
  delayed:
    window: 40
    keep: oldest
    min_spacing: 0.1
    max_buffered_per_candidate: 80
    grouping: external
