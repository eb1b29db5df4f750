"""The MuJoCo reach-and-grasp task: a UR10e with a 2F-85-like gripper and eight objects.

Importing this package registers ``gcrl/ReachGrasp-v0`` with gymnasium, so
``gymnasium.make("actors.sim:gcrl/ReachGrasp-v0")`` works from a bare interpreter
(gymnasium >= 1.0 no longer loads ``gymnasium.envs`` entry points by itself).
"""

from actors.sim.env import ReachGraspEnv
from actors.sim.registration import ENV_ID, register_envs
from actors.sim.scripted import ScriptedGrasper

register_envs()

__all__ = ["ENV_ID", "ReachGraspEnv", "ScriptedGrasper", "register_envs"]
