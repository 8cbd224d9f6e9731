"""Configuration, validated at load: the scenario (``scenario``), the stack (``stack``) and
the TOML ↔ dataclass conversion they share (``toml``), and the ``[ros2]`` section
(``ros2``). The names are re-exported here."""

from vservo.shared.config.ros2 import Ros2Config
from vservo.shared.config.scenario import (
    ASSET_DIR,
    CameraConfig,
    ControlConfig,
    FeaturesConfig,
    PerturbationConfig,
    PoseConfig,
    RecordingConfig,
    RobotConfig,
    RunConfig,
    Scenario,
    TargetConfig,
    WorldConfig,
    load_scenario,
    scenario_from_toml,
)
from vservo.shared.config.stack import ServiceConfig, StackConfig, load_stack
from vservo.shared.config.toml import ConfigError, to_toml

__all__ = [
    "ASSET_DIR",
    "CameraConfig",
    "ConfigError",
    "ControlConfig",
    "FeaturesConfig",
    "PerturbationConfig",
    "WorldConfig",
    "PoseConfig",
    "RecordingConfig",
    "RobotConfig",
    "Ros2Config",
    "RunConfig",
    "Scenario",
    "ServiceConfig",
    "StackConfig",
    "TargetConfig",
    "load_scenario",
    "load_stack",
    "scenario_from_toml",
    "to_toml",
]
