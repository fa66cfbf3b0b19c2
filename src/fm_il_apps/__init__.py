"""fm-il's applications, on top of the core (``fm_il``) and the LeRobot policy plugin
(``lerobot_policy_fm_il``): the ``fm-il`` CLI, the training / evaluation wrappers around LeRobot's scripts,
RL fine-tuning and the state-based experts' training, publishing to the Hub and the shipped policies."""
