"""Arm roles per task and instance labels from the stored instance segmentation.

Episodes store ``seg`` ids per ``BimanualEnv.instance_names`` (0 background, 1 left_arm, 2 right_arm,
3.. task objects) and the names themselves in the ``instance_names`` attribute, so labels are built from
the file's own names rather than from assumed ids.
"""

from __future__ import annotations

import numpy as np

from mgpp.sim.types import ARMS

# ManiGaussian++ adds task objects to upstream's {other, right arm, left arm}; arms go by role, not side
DEFAULT_CLASSES: dict[str, int] = {"background": 0, "stabilizing_arm": 1, "acting_arm": 2, "task_objects": 3}
ROLE_CLASSES = ("background", "stabilizing_arm", "acting_arm", "task_objects")
ARM_INSTANCES = {f"{arm}_arm" for arm in ARMS}


def task_roles(task: str) -> dict[str, str]:
    """``{"stabilizing": arm, "acting": arm}`` from the task's TaskInfo (arm names as in ``ARMS``)."""
    from mgpp.sim.tasks import task_info

    info = task_info(task)
    return {"stabilizing": info.stabilizing_arm, "acting": info.acting_arm}


def _check_roles(roles: dict[str, str]) -> None:
    if set(roles) != {"stabilizing", "acting"} or {roles["stabilizing"], roles["acting"]} != set(ARMS):
        raise ValueError(f"roles {roles}: expected stabilizing and acting, one each of {ARMS}")


def label_table(
    instance_names: dict[int, str], roles: dict[str, str], classes: dict[str, int] | None = None
) -> np.ndarray:
    """Lookup table [max_id + 1] int64: seg id -> class label.

    Keys of ``classes`` are role classes (``ROLE_CLASSES``) or literal instance names (e.g. "right_arm",
    "tray"); a literal name wins over its role class. Ids no key covers get the "background" label (0 when
    classes has no "background").
    """
    classes = DEFAULT_CLASSES if classes is None else classes
    _check_roles(roles)
    background = classes.get("background", 0)
    table = np.full(max(instance_names, default=0) + 1, background, np.int64)
    role_of = {f"{roles['stabilizing']}_arm": "stabilizing_arm", f"{roles['acting']}_arm": "acting_arm"}
    for inst, name in instance_names.items():
        if name in classes:
            table[inst] = classes[name]
        elif name in role_of and role_of[name] in classes:
            table[inst] = classes[role_of[name]]
        elif name != "background" and name not in ARM_INSTANCES and "task_objects" in classes:
            table[inst] = classes["task_objects"]
    return table


def instance_labels(
    seg: np.ndarray,  # [..., H, W] int16 instance ids
    instance_names: dict[int, str],
    roles: dict[str, str],
    classes: dict[str, int] | None = None,
) -> np.ndarray:
    """Class labels [..., H, W] int64 of a stored segmentation; ids outside ``instance_names`` are an error."""
    table = label_table(instance_names, roles, classes)
    seg = np.asarray(seg)
    known = np.zeros(len(table), bool)
    known[list(instance_names)] = True
    if seg.size and (seg.min() < 0 or seg.max() >= len(table) or not known[seg].all()):
        unknown = sorted(set(np.unique(seg).tolist()) - set(instance_names))
        raise ValueError(f"instance_labels: seg ids {unknown} not in instance_names {instance_names}")
    return table[seg]
