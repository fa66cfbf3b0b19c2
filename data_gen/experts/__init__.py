"""Privileged-state experts, one per task (each task's spec in ``fm_il.tasks`` names its expert)."""

from fm_il.tasks import TASKS
from fm_il_data_gen.experts.move_bucket import MoveBucketExpert
from fm_il_data_gen.experts.open_cabinet import OpenCabinetExpert
from fm_il_data_gen.experts.pick_object import PickObjectExpert
from fm_il_data_gen.experts.push_chair import PushChairExpert

EXPERTS = {name: spec.load_expert_class() for name, spec in TASKS.items()}

__all__ = ["EXPERTS", "MoveBucketExpert", "OpenCabinetExpert", "PickObjectExpert", "PushChairExpert"]
