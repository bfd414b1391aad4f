"""robosuite's TwoArmLift and TwoArmHandover behind our wrapper: unchanged task, seeded reset, experts."""

import numpy as np
import pytest
from robosuite.environments.manipulation.two_arm_handover import TwoArmHandover
from robosuite.environments.manipulation.two_arm_lift import TwoArmLift
from scipy.spatial.transform import Rotation

from mgpp.sim.env import BimanualEnv
from mgpp.sim.experts import arm_action, hold, run_expert
from mgpp.sim.tasks.robosuite_tasks import RobosuiteTwoArmHandover, RobosuiteTwoArmLift
from mgpp.sim.types import BimanualAction

RES = 32
TASKS = {"robosuite_two_arm_lift": "pot", "robosuite_two_arm_handover": "hammer"}
EXPERT_SEEDS = (0, 7, 23)


def make(task: str) -> BimanualEnv:
    return BimanualEnv(task, resolution=RES, cameras=["front"], fast_render=False)


@pytest.fixture(scope="module", params=list(TASKS))
def env(request):
    e = make(request.param)
    yield e
    e.close()


def object_pose(env: BimanualEnv) -> np.ndarray:
    sim = env.env.sim
    bid = sim.model.body_name2id(env.env.task_objects()[TASKS[env.task]][0])
    return np.concatenate([sim.data.body_xpos[bid], sim.data.body_xquat[bid]])


@pytest.mark.parametrize(
    ("ours", "theirs"), [(RobosuiteTwoArmLift, TwoArmLift), (RobosuiteTwoArmHandover, TwoArmHandover)]
)
def test_task_logic_is_robosuites(ours, theirs):
    for name in ("reward", "_check_success", "_reset_internal", "_setup_references"):
        assert getattr(ours, name) is getattr(theirs, name), name


def test_reset_is_seeded(env):
    env.reset(5)
    pose, joints = object_pose(env), env.observe([]).arms["right"].joint_pos
    env.reset(6)
    assert not np.allclose(object_pose(env), pose, atol=1e-3)
    env.reset(5)
    np.testing.assert_allclose(object_pose(env), pose, atol=1e-9)
    np.testing.assert_allclose(env.observe([]).arms["right"].joint_pos, joints, atol=1e-9)


def test_handover_model_is_the_same_in_every_instance():
    """robosuite draws the hammer's dimensions when the model is built: MODEL_SEED fixes them."""
    first, other = make("robosuite_two_arm_handover"), make("robosuite_two_arm_handover")
    try:
        h0, h1 = first.env.hammer, other.env.hammer
        dims = ("handle_length", "handle_radius", "handle_density", "handle_friction", "head_halfsize")
        assert [getattr(h0, d) for d in dims] == [getattr(h1, d) for d in dims]
        first.reset(11, images=False)
        other.reset(11, images=False)
        np.testing.assert_allclose(object_pose(other), object_pose(first), atol=1e-9)
        assert first.env.prehensile, "robosuite's default: the hammer starts on the table"
    finally:
        first.close()
        other.close()


def test_reset_scene(env):
    obs = env.reset(3)
    assert not env.success()
    seg = obs.cameras["front"].seg
    for inst, name in env.instance_names.items():
        if inst >= 3:  # the task objects
            assert (seg == inst).sum() > 0, f"{name} not visible in the front camera"
    assert env.variation == 0 and env.instruction() == env.info.instruction_templates[0]
    assert env.info.source == "robosuite" and env.info.notes
    obj_z = object_pose(env)[2]
    assert env.env.table_offset[2] < obj_z < env.env.table_offset[2] + 0.1, "object rests on the table"


@pytest.mark.parametrize("seed", EXPERT_SEEDS)
def test_expert_succeeds(env, seed, opened):
    env.reset(seed, images=False)
    start = object_pose(env)[:3]
    handover = env.task == "robosuite_two_arm_handover"
    both_high = []  # TwoArmHandover: both hands on the hammer, lifted: the right one must let go first

    def check():
        right, left, height, table = env.env._get_task_info()
        if right and left and height - table > env.env.height_threshold:
            both_high.append(env.success())

    run = run_expert(env, on_control_step=check if handover else None)
    assert run.error is None, run.error
    assert run.success
    moved = object_pose(env)[:3] - start
    assert moved[2] > 0.1 and np.linalg.norm(moved) < 0.7, f"object moved implausibly: {moved}"
    if handover:
        assert both_high and not any(both_high)
    if handover and seed == EXPERT_SEEDS[0]:  # robosuite's condition, each of its other two parts
        done = env.sim_state()
        opened(env, "left")  # still up there, nobody holds it
        assert not env.env._get_task_info()[1] and not env.success()
        env.set_sim_state(done)
        _, _, height, table = env.env._get_task_info()
        pos, mat = env.eef_pose("left")  # held by the left hand, lowered below the threshold
        drop = height - table - env.env.height_threshold + 0.03
        low = arm_action(pos - (0.0, 0.0, drop), Rotation.from_matrix(mat).as_quat(), 0.0)
        assert (
            env.step(BimanualAction({"right": hold(env, "right"), "left": low}), images=False).error is None
        )
        right, left, height, table = env.env._get_task_info()
        assert left and not right and height - table <= env.env.height_threshold
        assert not env.success()


def test_mgpp_tasks_lists_the_papers_ten_rlbench2_tasks_and_robosuites_two(capsys):
    from mgpp import cli

    assert cli.main(["tasks"]) == 0
    out = capsys.readouterr().out
    listed = [line.split()[0] for line in out.splitlines() if line and not line.startswith(" ")]
    paper = {  # the ten tasks of the paper's main table
        "bimanual_lift_tray", "bimanual_push_box", "bimanual_dual_push_buttons", "bimanual_handover_item",
        "bimanual_handover_item_easy", "bimanual_pick_laptop", "bimanual_straighten_rope",
        "bimanual_put_bottle_in_fridge", "bimanual_sweep_to_dustpan", "bimanual_take_tray_out_of_oven",
    }  # fmt: skip
    assert set(listed) == paper | {"robosuite_two_arm_lift", "robosuite_two_arm_handover"}
    assert len(listed) == 12
