"""The sim's tasks: each one's instruction (what the episode's bag and truth carry), variants, gym-aloha
model and task class, and the module that scripts it and computes its ground truth."""
from __future__ import annotations

import importlib
from dataclasses import dataclass
from types import ModuleType

# Spelled out here (not imported from the scripts) so that the CLI can list them without loading scipy.
VARIANTS = ("success", "drop", "regrasp", "stall", "miss")
# Opt-in transfer variant, named explicitly (not in the default cycle, so recordings keep their mix): the
# left gripper takes the cube and then lets it fall, a failure after the task looked complete.
TRANSFER_EXTRA = ("letgo",)
STAGES = 3  # of the long task
LONG_VARIANTS = ("success", *(f"{flaw}{k}" for k in range(1, STAGES + 1) for flaw in VARIANTS[1:]))


@dataclass(frozen=True)
class SimTask:
    name: str
    instruction: str
    variants: tuple[str, ...]  # the default cycle of `arm sim record`
    xml: str  # gym-aloha's model file, patched with the cameras (arm_ros.sim.scene)
    env_task: str  # gym_aloha.tasks.sim's task class: physics reset and reward
    module: str  # timelines(), state(), observe(), progress() and OBJECT_JOINT for this task
    extra: tuple[str, ...] = ()  # variants recorded only when named

    @property
    def all_variants(self) -> tuple[str, ...]:
        return self.variants + self.extra

    @property
    def driver(self) -> ModuleType:
        return importlib.import_module(self.module)

    def bag_name(self, seed: int, variant: str) -> str:
        """Transfer bags keep the names they always had; other tasks' carry the task's name."""
        prefix = "episode" if self.name == "transfer" else self.name
        return f"{prefix}_{seed:04d}_{variant}"


TASKS = {t.name: t for t in (
    SimTask("transfer", "transfer the cube from the right gripper to the left gripper", VARIANTS,
            "bimanual_viperx_transfer_cube.xml", "TransferCubeTask", "arm_ros.sim.transfer", TRANSFER_EXTRA),
    SimTask("long", "pass the cube to the left gripper three times, putting it down between passes",
            LONG_VARIANTS, "bimanual_viperx_transfer_cube.xml", "TransferCubeTask",
            "arm_ros.sim.long_horizon"),
    SimTask("insertion", "insert the peg into the socket", VARIANTS, "bimanual_viperx_insertion.xml",
            "InsertionTask", "arm_ros.sim.insertion"),
)}


def get_task(name: str) -> SimTask:
    if name not in TASKS:
        raise ValueError(f"unknown task {name!r}; choose from {', '.join(TASKS)}")
    return TASKS[name]
