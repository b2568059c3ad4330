"""Sensor front ends, extractors, simulators, log readers and scan matching for cmlkernel."""
