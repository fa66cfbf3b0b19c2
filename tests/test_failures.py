"""The failure analysis: a traced episode's records and its summary."""

import numpy as np

from benchmarks.failures import aggregate, load_policy, summarise, trace_episode
from fm_il_apps.shipped import shipped_policy

TASK = "PickObject-v0"


def test_a_trace_records_the_policy_and_the_expert_in_the_same_states():
    policy, pre, post = load_policy(shipped_policy(TASK))
    ep = trace_episode(policy, pre, post, TASK, seed=3, split="test", expert_kind="scripted", render=True,
                       max_steps=6)  # fmt: skip
    assert ep["n_steps"] == 6 and len(ep["frames"]) == 6 and ep["frames"][0].ndim == 3
    step = ep["steps"][0]
    assert (
        set(step["stages"]) == {"reach", "grasp", "lift", "at_goal"} and "tcp_to_object" in step["measures"]
    )
    assert sum(step["points"].values()) > 0 and len(step["action"]) == len(step["expert_action"]) == 4
    # the policy acts, the expert only shadows it: their actions differ somewhere
    assert not np.allclose([s["action"] for s in ep["steps"]], [s["expert_action"] for s in ep["steps"]])
    summary = summarise(ep, TASK)
    assert summary["first_missed_stage"] == "reach" or summary["first_missed_stage"] in step["stages"]
    assert set(summary["action_error"]) == {"arm", "gripper"}


def test_a_slipped_grasp_counts_as_lost():
    steps = [{"stages": {"grasp": g}, "measures": {"d": float(i)}, "points": {"object": 10},
              "action": [0.0] * 4, "expert_action": [0.5] * 4, "expert_phase": "p"}
             for i, g in enumerate([False, True, True, False, True, False])]  # fmt: skip
    ep = {"seed": 1, "split": "test", "success": False, "n_steps": 6, "steps": steps,
          "stages": {"reach": 0, "grasp": 1, "lift": None, "at_goal": None, "hold": None}}  # fmt: skip
    s = summarise(ep, TASK)
    assert s["times_lost"]["grasp"] == 2 and s["first_missed_stage"] == "lift"
    assert s["action_error"]["arm"] == 0.5 and s["measure_max"]["d"] == 5.0
    agg = aggregate([s])["test"]
    assert agg["success_rate"] == 0 and agg["failures_that_lost"]["grasp"] == 1
