"""Simulators: worlds, true trajectories, sensors and the scenario runner."""
