"""bimanual_dual_push_buttons (RLBench2): push the two named buttons out of three, one with each arm.

Each button is a real mechanism (assets/push_button.xml): a base fixed to the table and a cap on a
sprung, damped vertical slide joint. A button counts as pressed once its cap has gone down more than
PRESS_FRACTION of its travel, and stays pressed for the episode (a latch updated every control step,
like RLBench's button that stays activated). Success mirrors RLBench2: both named buttons pressed;
pressing the third one as well is not a failure.
"""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

import numpy as np
from robosuite.models.objects import MujocoXMLObject

from mgpp.sim.experts import arm_action, topdown_quat, waypoint
from mgpp.sim.scene import BimanualTaskEnv, TaskInfo

ASSET = Path(__file__).resolve().parent.parent / "assets" / "push_button.xml"
COLOURS = {  # name -> cap rgba; the base is a darker shade of the same colour
    "red": (0.85, 0.1, 0.1, 1.0),
    "green": (0.1, 0.7, 0.15, 1.0),
    "blue": (0.1, 0.25, 0.9, 1.0),
}
PAIRS = list(combinations(COLOURS, 2))  # the variations: unordered pairs of colours, named in COLOURS order
BASE_SHADE = 0.55  # base rgb = cap rgb * this
TRAVEL = 0.015  # cap travel (m), the slide joint's range in the XML
PRESS_FRACTION = 0.6  # pressed once the cap is down more than this fraction of TRAVEL
CAP_TOP = 0.064  # cap top above the button's root body (= the table top) at rest, from the XML
SLOT_Y = (-0.22, 0.0, 0.22)  # nominal y of the three buttons; which colour sits where is shuffled
SLOT_Y_JITTER = 0.04  # each button's y uniform within +- this of its slot (>= 14 cm apart)
X_RANGE = (-0.08, 0.12)  # each button's x uniform in this range (table centre is x=0)
FINGERTIP_DROP = 0.009  # closed fingertips (finger collision meshes) sit this far below the grip site
# The expert pushes the cap top this far down: past PRESS_FRACTION with margin for the arm's few-mm
# shortfall against the spring, short of the joint limit so the arm reaches its target and settles.
PRESS_DEPTH = 0.87 * TRAVEL
HOVER = 0.06  # the expert hovers this far above the cap top before and after pressing
YAW = np.pi / 2  # fingers along x: the hands are thin along y, so both fit over neighbouring buttons
PRESS_STEPS = 30  # budget for the press and release moves (short moves, a little extra to settle)


class ButtonObject(MujocoXMLObject):
    """One push button (fixed base, sprung cap); `joint` is the cap's slide joint."""

    def __init__(self, name: str, rgba: tuple[float, float, float, float]):
        super().__init__(str(ASSET), name=name, joints=None, obj_type="all", duplicate_collision_geoms=True)
        base_rgba = (*(np.array(rgba[:3]) * BASE_SHADE), rgba[3])
        for geom in self._obj.iter("geom"):
            if geom.get("group") != "1":  # collision copies are not rendered
                continue
            colour = base_rgba if geom.get("name").endswith("base_visual") else rgba
            geom.set("rgba", " ".join(f"{c:g}" for c in colour))

    @property
    def joint(self) -> str:
        return self.naming_prefix + "press"

    @property
    def cap_body(self) -> str:
        return self.naming_prefix + "cap"


class DualPushButtons(BimanualTaskEnv):
    info = TaskInfo(
        name="bimanual_dual_push_buttons",
        instruction_templates=["push the {c0} and the {c1} buttons"],
        stabilizing_arm="left",
        acting_arm="right",
        description="three coloured push buttons on the table; press the two named ones, one per arm",
        variations=len(PAIRS),
        notes=[
            "variations: the 3 unordered colour pairs (red+green, red+blue, green+blue), named in that order;"
            " which colour sits in which of the three y slots is shuffled every episode",
            "the named button with the smaller y is the right arm's, the other the left arm's",
            "both arms act (press) at the same time; left = stabilizing, right = acting by convention",
            f"pressed = cap down more than {PRESS_FRACTION:.0%} of its {TRAVEL * 1000:.0f} mm travel, latched",
        ],
    )

    # --- model -------------------------------------------------------------------------------------
    def _make_objects(self):
        self.buttons = {c: ButtonObject(f"{c}_button", rgba) for c, rgba in COLOURS.items()}
        for slot_y, button in zip(SLOT_Y, self.buttons.values(), strict=True):
            button.get_obj().set("pos", f"0 {slot_y} {self.table_top_z}")
        self.pressed = dict.fromkeys(COLOURS, False)
        return list(self.buttons.values()), None

    def _reset_internal(self):
        super()._reset_internal()
        if not self.deterministic_reset:
            order = self.rng.permutation(len(COLOURS))
            for slot, colour in zip(order, COLOURS, strict=True):
                y = SLOT_Y[slot] + self.rng.uniform(-SLOT_Y_JITTER, SLOT_Y_JITTER)
                x = self.rng.uniform(*X_RANGE)
                body = self.sim.model.body_name2id(self.buttons[colour].root_body)
                self.sim.model.body_pos[body] = (x, y, self.table_top_z)
            self.sim.forward()
        self.pressed = dict.fromkeys(COLOURS, False)

    def _post_action(self, action):
        self._update_latch()
        return super()._post_action(action)

    def instruction(self) -> str:
        c0, c1 = PAIRS[self.variation]
        return self.info.instruction_templates[0].format(c0=c0, c1=c1)

    def task_objects(self) -> dict[str, list[str]]:
        return {button.name: [button.root_body] for button in self.buttons.values()}

    # --- success -----------------------------------------------------------------------------------
    def press_depth(self, colour: str) -> float:
        """How far the cap is pushed down from rest (m)."""
        return -float(self.sim.data.get_joint_qpos(self.buttons[colour].joint))

    def _update_latch(self) -> None:
        for colour in COLOURS:
            self.pressed[colour] = self.pressed[colour] or self.press_depth(colour) > PRESS_FRACTION * TRAVEL

    def _check_success(self) -> bool:
        self._update_latch()
        return all(self.pressed[c] for c in PAIRS[self.variation])

    # --- expert ------------------------------------------------------------------------------------
    def targets(self) -> dict[str, np.ndarray]:
        """Per arm: the rest position of the top centre of the cap it must press."""
        tops = {c: self.body_pos(self.buttons[c].root_body) + (0, 0, CAP_TOP) for c in PAIRS[self.variation]}
        right, left = sorted(tops.values(), key=lambda p: p[1])
        return {"right": right, "left": left}

    def expert(self, env):
        tops = self.targets()
        quat = topdown_quat(YAW)

        def both(dz, note, max_steps=None):
            acts = {arm: arm_action(tops[arm] + (0, 0, dz + FINGERTIP_DROP), quat, 0.0) for arm in tops}
            return waypoint(acts["right"], acts["left"], "both", note, max_steps)

        yield both(HOVER, "close grippers above the buttons")
        yield both(-PRESS_DEPTH, "press the buttons", PRESS_STEPS)
        yield both(HOVER, "release the buttons", PRESS_STEPS)
