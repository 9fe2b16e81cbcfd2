"""Simulated robots for data generation and closed-loop evaluation (Meta-World on MuJoCo).

``metaworld_env`` holds the conventions (tasks, instructions, frames, action mapping, camera, renderer);
``generate`` drives the scripted experts into an RLDS dataset; ``evaluate`` runs a policy in closed loop.
Everything here imports metaworld/mujoco lazily: the ``sample`` extra is optional for the rest of the package.
"""
