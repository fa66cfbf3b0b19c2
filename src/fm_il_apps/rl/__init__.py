"""Reinforcement learning for fm-il policies: fine-tuning BC checkpoints (``fm-il finetune``: residual TD3 on
the frozen policy by default, whole-network PPO as the comparison) and the state-based experts (``fm-il expert``)."""
