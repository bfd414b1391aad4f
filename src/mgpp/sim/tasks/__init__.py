"""Task registry: name -> robosuite env class (imported lazily: importing robosuite costs seconds)."""

from __future__ import annotations

import importlib

from mgpp.errors import UserError
from mgpp.sim.scene import TaskInfo

# name -> "module:Class" inside mgpp.sim.tasks
_REGISTRY = {
    "bimanual_lift_tray": "lift_tray:LiftTray",
    "bimanual_handover_item_easy": "handover_item:HandoverItemEasy",
    "bimanual_push_box": "push_box:PushBox",
    "bimanual_dual_push_buttons": "dual_push_buttons:DualPushButtons",
    "bimanual_handover_item": "handover_item:HandoverItem",
    "bimanual_straighten_rope": "straighten_rope:StraightenRope",
    "bimanual_sweep_to_dustpan": "sweep_to_dustpan:SweepToDustpan",
    "bimanual_pick_laptop": "pick_laptop:PickLaptop",
    "bimanual_put_bottle_in_fridge": "put_bottle_in_fridge:PutBottleInFridge",
    "bimanual_take_tray_out_of_oven": "take_tray_out_of_oven:TakeTrayOutOfOven",
    "robosuite_two_arm_lift": "robosuite_tasks:RobosuiteTwoArmLift",
    "robosuite_two_arm_handover": "robosuite_tasks:RobosuiteTwoArmHandover",
}


class UnknownTaskError(UserError):
    pass


def task_names() -> list[str]:
    return list(_REGISTRY)


def task_class(name: str) -> type:
    if name not in _REGISTRY:
        raise UnknownTaskError(f"unknown task {name!r}; known tasks: {', '.join(_REGISTRY)}")
    module, cls = _REGISTRY[name].split(":")
    return getattr(importlib.import_module(f"mgpp.sim.tasks.{module}"), cls)


def task_info(name: str) -> TaskInfo:
    return task_class(name).info


def make_task_env(name: str, fast_render: bool = True, **kwargs):
    return task_class(name)(fast_render=fast_render, **kwargs)
