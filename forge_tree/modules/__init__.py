"""Torch / TensorDict modules, simulator-free, one sub-package per component of FORGE-Tree:

- :mod:`~forge_tree.modules.robot`: Panda kinematics, rotations, action frames;
- :mod:`~forge_tree.modules.diffusion`: noise schedule, eps-predictors, encoders, the Diffusion Forcing loss;
- :mod:`~forge_tree.modules.scene`: the scene graph, predicates, collisions, rollout dynamics, plan scores;
- :mod:`~forge_tree.modules.planning`: partial denoising, meta-actions, the search tree, MCTD, replanners;
- :mod:`~forge_tree.modules.policy`: ``ForgeTreePolicy``.
"""
