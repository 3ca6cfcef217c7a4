"""Task scenes, one module per category; `REGISTRY` maps task names to task definitions."""

from unitac_jax.sim.tasks.adjust import AdjustPencil, AdjustTube
from unitac_jax.sim.tasks.assemble import AssembleGearLarge, AssembleGearSmall
from unitac_jax.sim.tasks.base import Task
from unitac_jax.sim.tasks.insert import InsertPlug, InsertUSB
from unitac_jax.sim.tasks.wipe import WipeBoard, WipeVase

# Ordered as unitac_jax.schema.TASKS.
REGISTRY: dict[str, Task] = {
    t.name: t
    for t in (
        AdjustPencil(),
        AdjustTube(),
        WipeBoard(),
        WipeVase(),
        InsertUSB(),
        InsertPlug(),
        AssembleGearLarge(),
        AssembleGearSmall(),
    )
}
