"""Instance labels from stored segmentation ids: role classes, literal names, unknown ids."""

import numpy as np
import pytest

from mgpp.data.labels import DEFAULT_CLASSES, instance_labels, label_table, task_roles
from mgpp.sim.tasks import task_info, task_names

NAMES = {0: "background", 1: "left_arm", 2: "right_arm", 3: "tray", 4: "cube"}


def test_default_classes_follow_roles():
    left_stab = label_table(NAMES, {"stabilizing": "left", "acting": "right"})
    right_stab = label_table(NAMES, {"stabilizing": "right", "acting": "left"})
    assert left_stab.tolist() == [0, 1, 2, 3, 3]
    assert right_stab.tolist() == [0, 2, 1, 3, 3]


def test_literal_names_and_missing_classes():
    roles = {"stabilizing": "left", "acting": "right"}
    upstream = {"background": 0, "right_arm": 1, "left_arm": 2}  # upstream's 3 classes: objects are "other"
    assert label_table(NAMES, roles, upstream).tolist() == [0, 2, 1, 0, 0]
    # a literal object name wins over its role class
    assert label_table(NAMES, roles, {**DEFAULT_CLASSES, "cube": 4}).tolist() == [0, 1, 2, 3, 4]


def test_instance_labels_maps_pixels_and_rejects_unknown_ids():
    roles = {"stabilizing": "right", "acting": "left"}
    seg = np.array([[0, 1], [2, 4]], np.int16)
    assert instance_labels(seg, NAMES, roles).tolist() == [[0, 2], [1, 3]]
    with pytest.raises(ValueError, match=r"seg ids \[7\]"):
        instance_labels(np.array([[0, 7]], np.int16), NAMES, roles)
    with pytest.raises(ValueError, match="roles"):
        instance_labels(seg, NAMES, {"stabilizing": "left", "acting": "left"})


@pytest.mark.parametrize("task", task_names())
def test_task_roles_from_task_info(task):
    roles = task_roles(task)
    info = task_info(task)
    assert roles == {"stabilizing": info.stabilizing_arm, "acting": info.acting_arm}
    assert sorted(roles.values()) == ["left", "right"]
