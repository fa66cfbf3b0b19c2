"""Config of FrameMiner-MixAction (FM-MA)."""

from __future__ import annotations

from dataclasses import dataclass, field

from lerobot.configs import PreTrainedConfig

from fm_il.errors import ConfigError
from lerobot_policy_fm_il.common.frameminer_config import FrameMinerConfig

MIXINGS = ("wlc", "mw")


@PreTrainedConfig.register_subclass("frameminer_ma")
@dataclass
class FrameMinerMAConfig(FrameMinerConfig):
    """One expert per frame (own backbone + action MLP proposing the full action); a weight MLP on all
    frames' features gives ``n_frames x action_dim`` logits; softmax over frames per action dimension.

    ``mixing``: ``wlc`` (softmax, weighted linear combination: the paper's FM-MA) or ``mw`` (hard
    arg-max, FM-MA-MW) while training. ``eval_mixing`` overrides it at inference, e.g.
    ``lerobot-eval --policy.path=<wlc checkpoint> --policy.eval_mixing=mw``.
    """

    weight_mlp: list[int] = field(default_factory=lambda: [192])
    mixing: str = "wlc"
    eval_mixing: str | None = None

    def __post_init__(self):
        super().__post_init__()
        for name, value in (("mixing", self.mixing), ("eval_mixing", self.eval_mixing)):
            if value is not None and value not in MIXINGS:
                raise ConfigError(f"unknown {name} {value!r}; choose one of {list(MIXINGS)}")
