"""Causal evaluation: the learned model replayed on a trip, as the bus would run it.

Route/vehicle effects carry over with their values. Trip effects carry over as *structure*:
on the evaluation trip their value starts at the declared one and each effect's online tracker
(:meth:`~busenergy_ros.core.diagnose.effects.Effect.tracker`) re-estimates it from that trip's
measured power up to each instant only, inside the node's own
:class:`~busenergy_ros.core.live.LiveEstimator` (:meth:`~busenergy_ros.core.live.LiveEstimator.
track_effects`).
"""
from __future__ import annotations

from typing import Any

from busenergy_ros.core.diagnose.effects import TRIP_KIND
from busenergy_ros.core.diagnose.selection import Diagnosis
from busenergy_ros.core.route import Route
from busenergy_ros.core.settings import Settings


def before_after(trip: Any, params: Settings, route: Route | None,
                 learned: Settings,
                 learned_route: Route | None, diag: Diagnosis, causal: bool
                 ) -> tuple[Any, Any, dict[str, Any]]:
    """Replay ``trip`` with the declared and with the learned parameters (the node's code).

    Args:
        trip: The trip to evaluate on.
        params: Declared parameters.
        route: Declared route.
        learned: Learned parameters.
        learned_route: Learned route (or the declared one).
        diag: The diagnosis (which effects are trip effects).
        causal: Re-estimate the trip effects causally on ``trip`` (an evaluation trip),
            starting from the declared values; False: use the learned values as they are.

    Returns:
        ``(before, after, reestimated)``: two ``ReplayResult`` and the trip effects' final
        causal estimates (model fields, SI) with the times a change was detected
        (``<effect>_change_times_s``).
    """
    from busenergy_ros.core.live import LiveEstimator
    from busenergy_ros.core.replay import run_replay
    before = run_replay(trip, params, route)
    trip_fits = [f for f in diag.effects if f.kind == TRIP_KIND]
    reestimated: dict[str, Any] = {}
    if not (causal and trip_fits):
        return before, run_replay(trip, learned, learned_route), reestimated
    # The trackers' measurement noise: the power sensor's, as the diagnosis measured it at
    # standstill (not the declared model's misfit on this trip, which holds the very effects
    # they track: with it an HVAC step of 6 kW against a 9 kW misfit was never detected).
    noise = diag.noise_w
    # Trip effects start at their declared values (structure carries over, not the value).
    values = dict(learned.values)
    for fit in trip_fits:
        values.update(fit.effect.learned(diag.base))
    start = learned.with_values(values)
    live = LiveEstimator(start, learned_route, adaptation=True)
    trackers = [fit.effect.tracker(live.model, start, noise, fit) for fit in trip_fits]
    live.track_effects([t for t in trackers if t is not None])
    after = run_replay(trip, start, learned_route, live=live)
    for tracker in live.trackers:
        reestimated.update({k: float(v) for k, v in tracker.changes().items()})
        reestimated[f'{tracker.name}_change_times_s'] = tracker.change_times_s()
    return before, after, reestimated
