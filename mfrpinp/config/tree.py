"""The root of the configuration tree (:class:`Config`) and its fingerprint."""

from __future__ import annotations

import hashlib
import json

from pydantic import Field

from mfrpinp.config.base import _Section
from mfrpinp.config.model import DkfConfig, ModelConfig, TrainConfig
from mfrpinp.config.robot import RatesConfig, RobotParams
from mfrpinp.config.services import CalibratorConfig, InferenceConfig, TrainerServiceConfig
from mfrpinp.config.sim import GroundTruthConfig, ReplayConfig, SimConfig
from mfrpinp.config.transport import FoxgloveConfig, RosConfig, SecurityConfig, ZenohConfig
from mfrpinp.core.ukf.settings import UkfConfig


class Config(_Section):
    """Root of the configuration tree."""

    robot_id: str = Field("sim0", pattern=r"^[A-Za-z0-9_\-]{1,64}$")
    key_prefix: str = Field("mfrpinp", pattern=r"^[A-Za-z0-9_\-]+(/[A-Za-z0-9_\-]+)*$")
    robot: RobotParams = RobotParams()
    rates: RatesConfig = RatesConfig()
    sim: SimConfig = SimConfig()
    replay: ReplayConfig = ReplayConfig()
    ukf: UkfConfig = UkfConfig()
    groundtruth: GroundTruthConfig = GroundTruthConfig()
    zenoh: ZenohConfig = ZenohConfig()
    security: SecurityConfig = SecurityConfig()
    model: ModelConfig = ModelConfig()
    train: TrainConfig = TrainConfig()
    calibrator: CalibratorConfig = CalibratorConfig()
    trainer: TrainerServiceConfig = TrainerServiceConfig()
    inference: InferenceConfig = InferenceConfig()
    ros: RosConfig = RosConfig()
    dkf: DkfConfig = DkfConfig()
    foxglove: FoxgloveConfig = FoxgloveConfig()

    def fingerprint(self, *sections: str) -> str:
        """Short stable hash of the named sections (by default all but ``security``).

        Used to tie weights to the robot and model configuration that produced them.
        """
        data = self.model_dump(mode="json")
        if sections:
            data = {s: data[s] for s in sections}
        else:
            # Key file paths say where a deployment keeps its keys, not what a result was
            # computed with (`up` makes new ones every run).
            data.pop("security")
        blob = json.dumps(data, sort_keys=True, separators=(",", ":")).encode()
        return hashlib.sha256(blob).hexdigest()[:16]
