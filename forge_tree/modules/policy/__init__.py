"""ForgeTreePolicy: the TorchRL policy that encodes, plans and executes."""

from forge_tree.modules.policy.policy import ForgeTreePolicy, VARIANTS

__all__ = [
    "ForgeTreePolicy",
    "VARIANTS",
]
