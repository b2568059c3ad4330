"""Simulators: worlds, true trajectories, sensors and the scenario runner.

From Python, a scenario is a mapping in the schema of the scenario files::

    from sensors.sim import scenario_from_mapping, simulate

    scenario = scenario_from_mapping({"world": {...}, "trajectory": {...}, "sensors": [...]})
    result = simulate(scenario)          # a SimulationResult: the Cml, the truth, the scores

Names are resolved on first use, so importing a submodule stays light.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from cmlkernel._lazy import lazy_exports

_EXPORTS: dict[str, str] = {
    "Scenario": "sensors.sim.scenario",
    "load_scenario": "sensors.sim.scenario",
    "scenario_from_mapping": "sensors.sim.scenario",
    "simulate": "sensors.sim.run",
    "SimulationResult": "sensors.sim.run",
    "World": "sensors.sim.world",
    "WorldConfig": "sensors.sim.world",
}

__all__ = [
    "Scenario", "load_scenario", "scenario_from_mapping", "simulate", "SimulationResult",
    "World", "WorldConfig",
]

if TYPE_CHECKING:
    from sensors.sim.run import SimulationResult, simulate
    from sensors.sim.scenario import Scenario, load_scenario, scenario_from_mapping
    from sensors.sim.world import World, WorldConfig


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals(), __all__)
