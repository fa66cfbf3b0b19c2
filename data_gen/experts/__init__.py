"""Privileged-state experts, one per task."""

from fm_il_data_gen.experts.pick_object import PickObjectExpert

EXPERTS = {"PickObject-v0": PickObjectExpert}

__all__ = ["EXPERTS", "PickObjectExpert"]
