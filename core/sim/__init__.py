"""The simulator: a physical world with the simulated drivers of every hardware role, and batch runs.

``build_sim_drivers(config, seed=None, scenario=None) -> DriverSet`` is what the driver
factory uses; ``SimWorld`` + ``drivers_for_world`` build the two separately; ``Scenario``
and its faults describe a run; ``core.sim.batch`` runs many scenarios at once.
"""

from __future__ import annotations

from core.sim.drivers import build_sim_drivers, drivers_for_world, world_of
from core.sim.scenarios import ActuatorFault, EstopPress, Push, Scenario, SensorFault
from core.sim.world import SimWorld

__all__ = [
    "ActuatorFault",
    "EstopPress",
    "Push",
    "Scenario",
    "SensorFault",
    "SimWorld",
    "build_sim_drivers",
    "drivers_for_world",
    "world_of",
]
