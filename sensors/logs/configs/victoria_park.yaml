# cml run --dataset victoria-park: default configuration.
# reader: VictoriaParkConfig (car model, input noise, tree measurement noise);
# filter: FilterConfig; run: RunOptions. Figures of these settings: benchmarks/README.md.
reader:
  noise:
    sigma_speed: 0.5        # m/s, held over one 25 ms input
    speed_fraction: 0.05
    sigma_steer: 0.0524     # rad (3 deg)
  # tree noise: chosen on whole runs (smaller values map more spurious trees and follow
  # GPS worse; 3 m / 5.7 deg breaks the run); see benchmarks/README.md
  sigma_range: 2.0          # m
  sigma_bearing: 0.07       # rad (4 deg)
  max_range: 50.0           # m; farther trees are dropped
  # steering zero offset (and, with scale: true, gain error; with lateral: true, an error
  # of the laser's lateral offset car.b) as filter states: the trees fix them (+0.004 rad,
  # +3.5 %, b = 0.50 +- 0.02 m), but the whole run follows GPS no better (1.63-2.36 m
  # against 1.66 m, benchmarks/README.md), so off
  steer_bias:
    estimate: false
filter:
  association: jcbb
  association_options:
    gate_probability: 0.95
    new_feature_probability: 0.99999
    # view pre-filter: the laser's field of view (180 deg, plus 1.7 deg each side) and
    # the reader's max_range; features outside it are not candidates (faster; the
    # figures barely change, see benchmarks/README.md)
    fov: 3.2                # rad
    max_range: 50.0         # m
    node_budget: 3000
    time_budget: 1.0        # s: the node budget binds, so runs do not depend on load
  initialization: immediate
  # first-estimates Jacobians (Huang et al.): 1.66 m against 1.74 m with the standard
  # linearization; 1.68 / 1.68 / 1.84 against 1.74 / 1.78 / 1.75 m under three small
  # perturbations of the gate, new-feature gate and range (benchmarks/README.md)
  linearization: fej
run:
  provisional:              # trees not seen 4 times within 3 s are removed again
    min_observations: 4
    window: 3.0
