"""The one validated configuration of the whole system.

Every robot parameter, rate, noise level and hyperparameter lives in this package, with the
paper's values as defaults (Table I for the robot). Services and the core library receive the
sub-models they need; nothing reads a constant from anywhere else. This module is the package's
public interface: import every name from ``mfrpinp.config``.

Modules, one job each:

- :mod:`~mfrpinp.config.base`: :class:`ConfigError` and the base every section derives from,
- :mod:`~mfrpinp.config.robot`: the robot's physical parameters (Table I) and the rates,
- :mod:`~mfrpinp.config.sim`: simulator (plant, terrain, teleop, sensor noise), log replay,
  ground-truth fuser,
- :mod:`~mfrpinp.config.model`: MFR-PINP architecture and features, training, the DKF baseline,
- :mod:`~mfrpinp.config.services`: the trainer, inference and calibrator services,
- :mod:`~mfrpinp.config.transport`: Zenoh, security, ROS 2 (topics, IMU mount), Foxglove,
- :mod:`~mfrpinp.config.tree`: the root :class:`Config` and its fingerprint,
- :mod:`~mfrpinp.config.loader`: :func:`load_config` — defaults, a YAML file
  (``--config FILE`` or ``MFRPINP_CONFIG``), environment variables
  ``MFRPINP__SECTION__FIELD=value`` and ``--set section.field=value``, later ones winning.

An invalid value fails at start with a :class:`ConfigError` that names the field.
"""

from mfrpinp.config.base import ConfigError
from mfrpinp.config.loader import ENV_PREFIX, load_config
from mfrpinp.config.model import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.config.robot import RatesConfig, RobotParams
from mfrpinp.config.services import CalibratorConfig, InferenceConfig, TrainerServiceConfig
from mfrpinp.config.sim import (
    GroundTruthConfig,
    PlantConfig,
    ReplayConfig,
    SensorNoiseConfig,
    SimConfig,
    TeleopConfig,
    TerrainSegment,
)
from mfrpinp.config.transport import (
    FoxgloveConfig,
    ImuMountConfig,
    RosConfig,
    RosTopics,
    SecurityConfig,
    ZenohConfig,
)
from mfrpinp.config.tree import Config

__all__ = [
    "ENV_PREFIX",
    "CalibratorConfig",
    "Config",
    "ConfigError",
    "DkfConfig",
    "FoxgloveConfig",
    "GroundTruthConfig",
    "ImuMountConfig",
    "InferenceConfig",
    "ModelConfig",
    "PlantConfig",
    "RatesConfig",
    "ReplayConfig",
    "RobotParams",
    "RosConfig",
    "RosTopics",
    "SecurityConfig",
    "SensorNoiseConfig",
    "SimConfig",
    "TeleopConfig",
    "TerrainSegment",
    "TrainConfig",
    "TrainerServiceConfig",
    "ZenohConfig",
    "load_config",
]
