"""LeRobot policy plugin of fm-il (distribution ``lerobot_policy_fm_il``).

LeRobot's ``register_third_party_plugins()`` imports this module by the distribution's name; importing
it registers the policy configs (``--policy.type=fm_pointnet``), the fm-il processor steps and the
``frame_mining`` env type, so ``lerobot-train`` and ``lerobot-eval`` need no extra flag.
"""

import fm_il  # noqa: F401  (registers the env config and gym envs)
import fm_il.processors  # noqa: F401  (registers the processor steps)
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig
from lerobot_policy_fm_il.fm_pointnet.modeling_fm_pointnet import FMPointNetPolicy
from lerobot_policy_fm_il.fm_pointnet.processor_fm_pointnet import make_fm_pointnet_pre_post_processors

__all__ = ["FMPointNetConfig", "FMPointNetPolicy", "make_fm_pointnet_pre_post_processors"]
