"""The ManiSkill3 tasks rl4d registers: static facts only (no ``mani_skill`` import), read by ``envs.tasks``.

Every task here is a Panda table-top task of ``mani-skill==3.0.1`` that builds from the assets inside the package
(no download). rl4d drives them with ManiSkill's ``pd_joint_pos`` controller, the mode its motion-planning
solutions emit, so demonstrations need no conversion: the action is the 7 arm joint targets + the gripper command
(``panda_stick``, PushT: 7 joint targets), scaled to ``[-1, 1]`` from the controller's joint limits.

World frame: ManiSkill's ``TableSceneBuilder`` puts the table top at z = 0 and the robot base at x = -0.615; the
objects start within ~0.25 m of the origin. The default box x, y in [-0.35, 0.35], z in [0.005, 0.45] keeps the
gripper, the objects and PickCube's goal sphere (z <= 0.32) and drops the table, the floor and the robot's base and
upper arm. Flat goal discs (PushCube, PullCube, PushT, RollBall, PokeCube) lie ~1 mm above the table: they stay out of
the cropped cloud's geometry (at the renderer's 1 mm depth resolution they cannot be told from the table top).

Goals in the observations: the flat goal discs are not in the cloud's geometry, so a point-cloud policy cannot know
where to push the object. PickCube's goal sphere (2.5 cm) is one of ManiSkill's ``_hidden_objects`` (its own sensor
cameras hide it); rl4d renders the cameras itself and shows it, but from the default camera it is occluded in 2 of
20 first frames and covers 0-22 of the 512 cloud points (median 10; validation seeds 200000-200019, 84x84). Those
tasks append the goal's world position to ``agent_pos`` (``GOAL_ACTORS``), as ManiSkill's own visual baselines do
with its ``goal_pos`` "extra" observation (PushT's goal is fixed and needs none).

Episode lengths are rl4d's, not ManiSkill's (its 50-step limits are for delta-pose RL controllers): the motion
planners' solutions take 50-110 steps (PickCube, PushCube, StackCube), up to 198 (PegInsertionSide) and 232
(PlugCharger), measured here, and the rest of the episode holds the final pose.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # envs.tasks imports this module; TaskSpec is imported where the specs are built
    from envs.tasks import TaskSpec

SUITE = "maniskill"
DEFAULT_CAMERA = "base_camera"
_BOX = ((-0.35, -0.35, 0.005), (0.35, 0.35, 0.45))
_QPOS = "the 7 arm joint positions (rad) + the 2 finger joint positions (m) of the Panda (robot qpos)"
_STICK_QPOS = "the 7 arm joint positions (rad) of the Panda with a stick (robot qpos)"
_GOAL = " + the goal's world position (3, m; a flat disc not in the cloud, or PickCube's small sphere)"

#: ManiSkill env id -> the env attribute (an actor) whose world position ends ``agent_pos`` (see the module docstring).
GOAL_ACTORS = {
    "PickCube-v1": "goal_site",
    "PushCube-v1": "goal_region",
    "PullCube-v1": "goal_region",
    "PokeCube-v1": "goal_region",
    "RollBall-v1": "goal_region",
}


def _task(env_id: str, instruction: str, steps: int, box=_BOX, stick: bool = False) -> TaskSpec:
    from envs.tasks import TaskSpec

    goal = env_id in GOAL_ACTORS
    state_dim = (7 if stick else 9) + (3 if goal else 0)
    state_doc = f"{state_dim}: " + (_STICK_QPOS if stick else _QPOS) + (_GOAL if goal else "")
    return TaskSpec(
        f"{SUITE}/{env_id}", SUITE, env_id, DEFAULT_CAMERA, box[0], box[1], instruction, steps,
        7 if stick else 8, state_dim, state_doc,
    )


def maniskill_tasks() -> list[TaskSpec]:
    """The registered ManiSkill tasks (``TaskSpec``s named ``maniskill/<ManiSkill env id>``)."""
    return [
        _task("PickCube-v1", "pick up the red cube and move it to the green goal", 100),
        _task("PushCube-v1", "push the cube to the red and white target", 100),
        _task("StackCube-v1", "stack the red cube on top of the green cube", 150),
        _task("PegInsertionSide-v1", "insert the peg into the hole in the box from the side", 250,
              box=((-0.35, -0.35, 0.005), (0.35, 0.45, 0.45))),
        _task("PlugCharger-v1", "plug the charger into the wall receptacle", 300),
        _task("PullCube-v1", "pull the cube back to the red and white target", 100),
        _task("LiftPegUpright-v1", "lift the peg lying on the table and stand it upright", 150),
        _task("PokeCube-v1", "use the peg to push the cube to the goal", 100,
              box=((-0.2, -0.35, 0.005), (0.45, 0.35, 0.45))),
        _task("PlaceSphere-v1", "place the sphere into the bin", 100),
        _task("PullCubeTool-v1", "use the L-shaped tool to pull the cube closer", 150),
        _task("RollBall-v1", "push the ball so that it rolls to the goal region", 100,
              box=((-0.5, -1.0, 0.005), (0.3, 0.8, 0.45))),
        _task("StackPyramid-v1", "stack the three cubes into a pyramid", 300),
        _task("PushT-v1", "push the T-shaped block onto the T-shaped target", 150,
              box=((-0.45, -0.4, 0.005), (0.2, 0.4, 0.3)), stick=True),
    ]


#: ManiSkill 3.0.1 tasks whose assets are downloaded on first use (not shipped in the package); rl4d names them
#: in its error instead of letting ManiSkill prompt for the download.
NEEDS_DOWNLOAD = {
    "AssemblingKits-v1": "assembling_kits",
    "InsertFlower-v1": "oakink-v2",
    "OpenCabinetDrawer-v1": "partnet_mobility",
    "PickClutterYCB-v1": "ycb, pick_clutter_ycb_configs",
    "PickSingleYCB-v1": "ycb",
    "PutCarrotOnPlateInScene-v1": "bridge_v2_real2sim",
    "PutEggplantInBasketScene-v1": "bridge_v2_real2sim",
    "PutSpoonOnTableClothInScene-v1": "bridge_v2_real2sim",
    "RoboCasaKitchen-v1": "RoboCasa",
    "RotateSingleObjectInHandLevel2-v1": "ycb",
    "RotateSingleObjectInHandLevel3-v1": "ycb",
    "StackGreenCubeOnYellowCubeBakedTexInScene-v1": "bridge_v2_real2sim",
    "TurnFaucet-v1": "partnet_mobility",
}
