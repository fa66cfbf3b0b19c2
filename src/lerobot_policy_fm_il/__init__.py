"""LeRobot policy plugin of fm-il (distribution ``lerobot_policy_fm_il``).

LeRobot's ``register_third_party_plugins()`` imports this module by the distribution's name; importing
it registers the policy configs (``--policy.type=fm_pointnet``), the fm-il processor steps and the
``frame_mining`` env type, so ``lerobot-train`` and ``lerobot-eval`` need no extra flag.
"""

import fm_il  # noqa: F401  (registers the env config and gym envs)
import lerobot_policy_fm_il.common.depth_to_cloud  # noqa: F401  (registers the processor steps)
import lerobot_policy_fm_il.common.ee_pose_step  # noqa: F401
import lerobot_policy_fm_il.common.frame_transform  # noqa: F401
import lerobot_policy_fm_il.common.kinematics_step  # noqa: F401
import lerobot_policy_fm_il.common.target_step  # noqa: F401
from lerobot_policy_fm_il.fm_pointnet.configuration_fm_pointnet import FMPointNetConfig
from lerobot_policy_fm_il.fm_pointnet.modeling_fm_pointnet import FMPointNetPolicy
from lerobot_policy_fm_il.fm_pointnet.processor_fm_pointnet import make_fm_pointnet_pre_post_processors
from lerobot_policy_fm_il.frameminer_fc.configuration_frameminer_fc import FrameMinerFCConfig
from lerobot_policy_fm_il.frameminer_fc.modeling_frameminer_fc import FrameMinerFCPolicy
from lerobot_policy_fm_il.frameminer_fc.processor_frameminer_fc import make_frameminer_fc_pre_post_processors
from lerobot_policy_fm_il.frameminer_ma.configuration_frameminer_ma import FrameMinerMAConfig
from lerobot_policy_fm_il.frameminer_ma.modeling_frameminer_ma import FrameMinerMAPolicy
from lerobot_policy_fm_il.frameminer_ma.processor_frameminer_ma import make_frameminer_ma_pre_post_processors
from lerobot_policy_fm_il.frameminer_tg.configuration_frameminer_tg import FrameMinerTGConfig
from lerobot_policy_fm_il.frameminer_tg.modeling_frameminer_tg import FrameMinerTGPolicy
from lerobot_policy_fm_il.frameminer_tg.processor_frameminer_tg import make_frameminer_tg_pre_post_processors
from lerobot_policy_fm_il.lerobot_train_hook import (
    exit_after_distributed_lerobot_train,
    name_damaged_dataset_in_lerobot_train,
)

name_damaged_dataset_in_lerobot_train()
exit_after_distributed_lerobot_train()

# policy type -> (config, policy, processor factory), for fm-il's own tools and tests.
POLICIES = {
    "fm_pointnet": (FMPointNetConfig, FMPointNetPolicy, make_fm_pointnet_pre_post_processors),
    "frameminer_ma": (FrameMinerMAConfig, FrameMinerMAPolicy, make_frameminer_ma_pre_post_processors),
    "frameminer_fc": (FrameMinerFCConfig, FrameMinerFCPolicy, make_frameminer_fc_pre_post_processors),
    "frameminer_tg": (FrameMinerTGConfig, FrameMinerTGPolicy, make_frameminer_tg_pre_post_processors),
}

__all__ = [
    "POLICIES", "FMPointNetConfig", "FMPointNetPolicy", "FrameMinerFCConfig", "FrameMinerFCPolicy",
    "FrameMinerMAConfig", "FrameMinerMAPolicy", "FrameMinerTGConfig", "FrameMinerTGPolicy",
    "make_fm_pointnet_pre_post_processors", "make_frameminer_fc_pre_post_processors",
    "make_frameminer_ma_pre_post_processors", "make_frameminer_tg_pre_post_processors",
]  # fmt: skip
