"""Visual inspection in rerun: watch behaviors, policies and recorded datasets, alone or side by side.

- :func:`inspect_sources` -- play a source (and another beside it, on the same seeds) into a
  ``.rrd`` file or a viewer; what ``opfor inspect`` runs (:mod:`opfor.cli_inspect`)
- :class:`ArenaLogger` -- the per-decision logging of one agent in the kill-box, for any loop
  that steps a :class:`~opfor.arena.KillBoxEnv` (:mod:`opfor.inspect.logger`)
- :func:`load_source`, :class:`Source` -- behavior files, policy runs, dataset replays
- :func:`make_blueprint` -- the layout a recording opens on
"""

from opfor.inspect.blueprint import Pane, make_blueprint
from opfor.inspect.logger import ArenaLogger, frame_stride
from opfor.inspect.session import Inspection, can_spawn_viewer, inspect_sources, play
from opfor.inspect.sources import Source, load_source

__all__ = [
    "ArenaLogger",
    "Inspection",
    "Pane",
    "Source",
    "can_spawn_viewer",
    "frame_stride",
    "inspect_sources",
    "load_source",
    "make_blueprint",
    "play",
]
