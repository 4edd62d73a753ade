"""opfor: author opposing-force agents, clone them into neural policies, refine and audit them.

The pipeline, one package per stage: ``behavior`` (YAML state machines and behavior trees) →
``arena`` (the kill-box gymnasium env) → recording → cloning → refinement → retention and
inspection. Importing ``opfor`` registers the ``opfor/KillBox-v0`` environment id.
"""

from opfor.arena import register_envs

__version__ = "0.1.0"

register_envs()

__all__ = ["__version__"]
