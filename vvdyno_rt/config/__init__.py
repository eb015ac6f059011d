"""Configuration: pydantic models, layered YAML files, --set overrides, errors that name file and field.

Two documents:
  * the controller config (what runs on the test cell): rig, vehicle, controller, loop, supervisor, can
    (config/models.py; the supervisor's limits and their protective bounds in config/safety.py)
  * the plant config (the emulator's truth, its own file: config/plant/*.yaml): config/plant.py

Both load the same way (config/loader.py): embedded defaults <- file 1 <- file 2 ... <- --set a.b.c=value
(later wins). A bad file or value raises ConfigError, whose message names the file (or --set), the dotted
field path and what was expected; the CLI turns it into exit status 2 before anything runs.

This module is the package's public face: each name below is defined once, in the module it is imported from.
"""

from vvdyno_rt.config.fields import ConfigError
from vvdyno_rt.config.loader import (MAX_DEPTH, MAX_FILE_BYTES, codec_problem, dump_yaml, load, load_config,
                                     load_plant, load_stored, parse_set, stored_document)
from vvdyno_rt.config.models import (CoastdownRoadLoad, Config, ControllerConfig, LoopConfig, PhysicalRoadLoad,
                                     RigConfig, RunConfig, VehicleConfig, lbf_to_si, si_to_lbf)
from vvdyno_rt.config.plant import (PlantActuator, PlantConfig, PlantDriver, PlantPressure, PlantShaft,
                                    PlantTorqueCell)
from vvdyno_rt.config.safety import (SAFE_LIMITS, UNSAFE_KEYS, SupervisorConfig, safety_violations,
                                     unsafe_settings)

__all__ = [
    "MAX_DEPTH", "MAX_FILE_BYTES", "SAFE_LIMITS", "UNSAFE_KEYS",
    "CoastdownRoadLoad", "Config", "ConfigError", "ControllerConfig", "LoopConfig", "PhysicalRoadLoad",
    "PlantActuator", "PlantConfig", "PlantDriver", "PlantPressure", "PlantShaft", "PlantTorqueCell", "RigConfig",
    "RunConfig", "SupervisorConfig", "VehicleConfig",
    "codec_problem", "dump_yaml", "lbf_to_si", "load", "load_config", "load_plant", "load_stored", "parse_set",
    "safety_violations", "si_to_lbf", "stored_document", "unsafe_settings",
]
