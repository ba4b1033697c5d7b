"""Meta-World's tasks as data: names, instructions, DP3's difficulty groups and published results, the
cameras, the policy's state and action. Nothing here imports MuJoCo or metaworld.

A task is named as Meta-World names it without its version suffix ("pick-place" is metaworld 3.1.1's
"pick-place-v3"). The instructions are ours (Meta-World has none): one imperative sentence naming the
object and what to do with it, the prompt a VLA reads.
"""

from __future__ import annotations

METAWORLD_VERSION_SUFFIX = "-v3"

INSTRUCTIONS = {
    "assembly": "Pick up the ring by its handle and put it over the peg.",
    "basketball": "Pick up the ball and dunk it into the basket.",
    "bin-picking": "Pick up the block from the left bin and place it into the right bin.",
    "box-close": "Pick up the lid and close the box with it.",
    "button-press-topdown": "Press the button down from above.",
    "button-press-topdown-wall": "Press the button behind the wall down from above.",
    "button-press": "Press the button on the wall in front of you.",
    "button-press-wall": "Press the button behind the short wall.",
    "coffee-button": "Press the button on the coffee machine.",
    "coffee-pull": "Pull the mug away from the coffee machine.",
    "coffee-push": "Push the mug under the coffee machine.",
    "dial-turn": "Turn the dial a quarter turn.",
    "disassemble": "Pick the ring by its handle up off the peg.",
    "door-close": "Close the door.",
    "door-lock": "Turn the door's lock down to lock it.",
    "door-open": "Open the door by its handle.",
    "door-unlock": "Turn the door's lock up to unlock it.",
    "hand-insert": "Insert the gripper into the hole in the table.",
    "drawer-close": "Push the drawer closed.",
    "drawer-open": "Pull the drawer open by its handle.",
    "faucet-open": "Turn the faucet handle to open it.",
    "faucet-close": "Turn the faucet handle to close it.",
    "hammer": "Pick up the hammer and hammer the nail into the wall.",
    "handle-press-side": "Press the handle down from the side.",
    "handle-press": "Press the handle down.",
    "handle-pull-side": "Pull the handle up from the side.",
    "handle-pull": "Pull the handle up.",
    "lever-pull": "Pull the lever up.",
    "pick-place-wall": "Pick up the puck, move it over the wall and place it at the goal.",
    "pick-out-of-hole": "Pick the peg up out of the hole.",
    "pick-place": "Pick up the puck and place it at the goal.",
    "plate-slide": "Slide the plate into the goal.",
    "plate-slide-side": "Slide the plate sideways into the goal.",
    "plate-slide-back": "Slide the plate back out of the goal.",
    "plate-slide-back-side": "Slide the plate sideways back out of the goal.",
    "peg-insert-side": "Pick up the peg and insert it into the hole from the side.",
    "peg-unplug-side": "Unplug the peg from the side.",
    "soccer": "Push the ball into the goal.",
    "stick-push": "Grasp the stick and use it to push the bottle to the goal.",
    "stick-pull": "Grasp the stick and use it to pull the bottle to the goal.",
    "push": "Push the puck to the goal.",
    "push-wall": "Push the puck around the wall to the goal.",
    "push-back": "Pull the puck back to the goal.",
    "reach": "Reach the goal with the gripper.",
    "reach-wall": "Reach the goal behind the wall with the gripper.",
    "shelf-place": "Pick up the block and place it on the shelf.",
    "sweep-into": "Sweep the puck into the hole.",
    "sweep": "Sweep the puck off the table.",
    "window-open": "Slide the window open.",
    "window-close": "Slide the window closed.",
}
TASK_NAMES = tuple(INSTRUCTIONS)

# DP3's groups (Ze et al. 2024, after Seo et al. 2022); Easy is every other task.
DIFFICULTY_GROUPS = {
    "medium": ("basketball", "bin-picking", "box-close", "coffee-pull", "coffee-push", "hammer", "peg-insert-side",
               "push-wall", "soccer", "sweep", "sweep-into"),
    "hard": ("assembly", "hand-insert", "pick-out-of-hole", "pick-place", "push", "push-back"),
    "very_hard": ("shelf-place", "disassemble", "stick-pull", "stick-push", "pick-place-wall"),
}
DIFFICULTY_GROUPS = {"easy": tuple(t for t in TASK_NAMES if not any(t in g for g in DIFFICULTY_GROUPS.values())),
                     **DIFFICULTY_GROUPS}
BENCHMARK_TASKS = DIFFICULTY_GROUPS["medium"] + DIFFICULTY_GROUPS["hard"] + DIFFICULTY_GROUPS["very_hard"]
# Success rates (%) DP3's paper reports per group (v2 scenes, one policy per task, 10 demos, the mean of the 5
# best evaluations of 20 episodes over 3 training seeds): not our protocol, the numbers to stand beside.
PUBLISHED_GROUP_SUCCESS = {
    "DP3": {"easy": 90.9, "medium": 61.6, "hard": 31.7, "very_hard": 49.0},
    "Diffusion Policy": {"easy": 83.6, "medium": 31.1, "hard": 9.0, "very_hard": 26.6},
}

CAMERAS = ("topview", "corner", "corner2", "corner3", "corner4", "behindGripper", "gripperPOV")
# DP3's depth camera: corner2 moved in front of the table (its orientation kept).
DP3_CAMERA_POSITIONS = {"corner2": (0.6, 0.295, 0.8)}
# The proprioceptive state (DP3's agent_pos): the hand and the two finger sites, world frame, metres; what a
# real arm's forward kinematics gives. No object pose and no goal.
STATE_NAMES = tuple(f"{part}_{axis}" for part in ("hand", "right_finger", "left_finger") for axis in "xyz")
STATE_DIM = len(STATE_NAMES)
# The action: the hand's mocap displacement (1 cm per unit, clipped to [-1, 1]) and the gripper (-1 open, 1 closed).
ACTION_NAMES = ("dx", "dy", "dz", "gripper")
ACTION_DIM = len(ACTION_NAMES)
MAX_PATH_LENGTH = 500  # metaworld's: its step after the 500th raises
EPISODE_LEN = 200  # DP3's evaluation episodes
# Configurations: metaworld.MT1(task, seed=block) gives 50; an episode seed s takes configuration s % 50 of
# block s // 50.
CONFIGURATIONS_PER_BLOCK = 50
# World frame (metres): the table's top is z = 0; the box keeps the objects and the hand above it and drops the
# table itself, as DP3's crop does, and the table's back rim (y 0.98-1.0, which took ~15% of 512 points).
DEFAULT_CROP_LOW = (-0.55, 0.25, 0.005)
DEFAULT_CROP_HIGH = (0.55, 0.97, 0.65)


def check_task(name: str) -> str:
    """`name` if it is a Meta-World task (without "-v3"); a ValueError lists the valid ones otherwise."""
    if name not in INSTRUCTIONS:
        hint = f" (without the {METAWORLD_VERSION_SUFFIX!r} suffix)" if name.removesuffix(
            METAWORLD_VERSION_SUFFIX) in INSTRUCTIONS else ""
        raise ValueError(f"unknown Meta-World task {name!r}{hint}; expected one of {list(TASK_NAMES)}")
    return name


def difficulty(task: str) -> str:
    """The task's DP3 difficulty group: "easy", "medium", "hard" or "very_hard"."""
    check_task(task)
    return next(group for group, tasks in DIFFICULTY_GROUPS.items() if task in tasks)
