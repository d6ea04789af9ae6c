"""The MuJoCo experiment generator: balancing controller, scenarios, sensor models, log writing.

Library entry points: ``simulate`` (run a scenario, write a log), ``load_scenario`` (a
built-in by name or a user TOML), ``SimulationOptions``. MuJoCo is imported only when a
simulation runs.
"""

from __future__ import annotations

from virtualskin.data.sim.run import SimulationOptions, SimulationResult, simulate
from virtualskin.data.sim.scenarios import BUILTINS, Episode, Scenario, load_scenario

__all__ = ["BUILTINS", "Episode", "Scenario", "SimulationOptions", "SimulationResult",
           "load_scenario", "simulate"]
