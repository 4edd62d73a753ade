"""The layout a recording opens on: the top-down arena, the plots and state lanes, the event log.

With two sources the arenas stand side by side and each plot overlays both, so the step where
they diverge shows as the first place their curves or state lanes part.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import rerun.blueprint as rrb

from opfor.arena import ArenaConfig


@dataclass(frozen=True)
class Pane:
    """One source's subtree in the recording and what it logs."""

    prefix: str
    title: str
    has_labels: bool
    has_action_probs: bool
    explains: bool = False  # logs behavior/why and percepts


# The view's origin already names the source; the entity path column would repeat it on every row.
_LOG_COLUMNS = rrb.TextLogColumns(
    text_log_columns=[
        rrb.components.TextLogColumn("EntityPath", visible=False),
        rrb.components.TextLogColumn("LogLevel"),
        rrb.components.TextLogColumn("Body"),
    ]
)


def _arena_view(pane: Pane, arena: ArenaConfig) -> rrb.Spatial2DView:
    margin = arena.size * 0.03
    bounds = [-margin, arena.size + margin]
    return rrb.Spatial2DView(
        origin=pane.prefix,
        contents=f"{pane.prefix}/arena/**",
        name=pane.title,
        background=[24, 24, 28],
        visual_bounds=rrb.VisualBounds2D(x_range=bounds, y_range=bounds),
    )


def _series(name: str, panes: Sequence[Pane], key: str) -> rrb.TimeSeriesView:
    return rrb.TimeSeriesView(
        name=name,
        contents=[f"{p.prefix}/plots/{key}" for p in panes],
        plot_legend=rrb.PlotLegend(corner=rrb.Corner2D.LeftTop),
    )


def _plots(panes: Sequence[Pane]) -> list[rrb.View | rrb.Container]:
    """The return/reward/rounds tabs, the state lanes and (for policies) the action distribution."""
    percepts = [
        rrb.TimeSeriesView(name=f"{p.title}: percepts", origin=f"{p.prefix}/percepts")
        for p in panes
        if p.explains
    ]
    plots: list[rrb.View | rrb.Container] = [
        rrb.Tabs(
            _series("return", panes, "return"),
            _series("reward", panes, "reward"),
            _series("rounds in the magazine", panes, "ammo"),
            *percepts,
        ),
        rrb.StateTimelineView(
            name="state and action" if any(p.has_labels for p in panes) else "action",
            contents=[f"{p.prefix}/behavior/**" for p in panes],
        ),
    ]
    probs = [p for p in panes if p.has_action_probs]
    if probs:
        plots.append(
            rrb.Tabs(
                *(
                    rrb.TimeSeriesView(
                        name=f"{p.title}: action probabilities", origin=f"{p.prefix}/policy/probs"
                    )
                    for p in probs
                ),
                *(
                    rrb.BarChartView(name=f"{p.title}: this step", origin=f"{p.prefix}/policy/action_probs")
                    for p in probs
                ),
            )
        )
    return plots


def _logs(panes: Sequence[Pane]) -> list[rrb.View | rrb.Container]:
    def log(p: Pane) -> rrb.View | rrb.Container:
        events = rrb.TextLogView(name=f"{p.title}: events", origin=f"{p.prefix}/events", columns=_LOG_COLUMNS)
        if not p.explains:
            return events
        # Scrubbing the timeline scrolls this log to the decision under the cursor: why it was made.
        why = rrb.TextLogView(name=f"{p.title}: why", origin=f"{p.prefix}/behavior/why", columns=_LOG_COLUMNS)
        return rrb.Tabs(why, events)

    return [log(p) for p in panes]


def make_blueprint(panes: Sequence[Pane], arena: ArenaConfig) -> rrb.Blueprint:
    """One arena left of its plots and log; two arenas side by side above shared plots and both logs."""
    arenas = [_arena_view(p, arena) for p in panes]
    plots, logs = _plots(panes), _logs(panes)
    if len(panes) == 1:
        shares = [3.0, 2.0] + ([2.0] if panes[0].has_action_probs else []) + [3.0]
        layout = rrb.Horizontal(
            arenas[0], rrb.Vertical(*plots, *logs, row_shares=shares), column_shares=[3, 2]
        )
    else:
        layout = rrb.Vertical(
            rrb.Horizontal(*arenas), rrb.Horizontal(*plots), rrb.Horizontal(*logs), row_shares=[5, 2, 2]
        )
    return rrb.Blueprint(
        layout,
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="collapsed", timeline="step"),
        collapse_panels=False,
    )
