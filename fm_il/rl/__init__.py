"""Reinforcement learning for fm-il policies: PPO fine-tuning of BC checkpoints (``fm-il finetune``)."""
