"""Distributed estimate of the leader's state by minimum-hop relay (``corrected``, ``leader_relay``).

Only the robots with b_i > 0 observe the leader. With Eq. 38 alone the others learn of its motion by
averaging their neighbours' positions and velocities, which on a large team is slow: one pinned
robot among n − 1 neighbours moves the team's centroid towards the leader by O(1/n²) of the gap per
step on a complete graph, and a ring of 30 needs far longer than an episode. The relay passes the
leader's state itself along the graph instead: each robot broadcasts its estimate
``(x, y, ẋ, ẏ)`` of the leader and the number of hops it has travelled; a receiver keeps the
estimate with the fewest hops (its own included, the mean of ties), moved on by one step at the
estimated velocity. Every robot then holds, after as many steps as it is hops away, the leader's
state delayed by its hop count and extrapolated at constant velocity: exact for a straight leader
at constant speed, off by about ½·|a|·(hops·dt)² for an accelerating one.
"""

from __future__ import annotations

from collections.abc import Iterable

__all__ = ["Estimate", "relay_estimate"]

Estimate = tuple[float, float, float, float]
"""``(x, y, ẋ, ẏ)`` of the leader [m, m, m/s, m/s]."""


def relay_estimate(observed: Estimate | None, received: Iterable[tuple[int, Estimate]],
                   own: tuple[int, Estimate] | None, dt: float) -> tuple[int, Estimate] | None:
    """This step's ``(hops, estimate)`` of one robot; None while nothing is known.

    ``observed``: the leader's state read from the robot's own observation (hops 0), or None;
    ``received``: ``(hops, estimate)`` from the in-neighbours' messages (their previous step's);
    ``own``: the robot's previous ``(hops, estimate)``; ``dt``: the step [s]. Estimates of the
    previous step are moved on by ``dt`` at their velocity and count one hop more.
    """
    if observed is not None:
        return 0, observed
    best = -1
    sx = sy = su = sv = 0.0
    count = 0
    candidates = list(received)
    if own is not None:
        candidates.append(own)
    for hops, (x, y, u, v) in candidates:
        if best < 0 or hops < best:
            best, count = hops, 0
            sx = sy = su = sv = 0.0
        if hops == best:
            sx += x + dt * u
            sy += y + dt * v
            su += u
            sv += v
            count += 1
    if count == 0:
        return None
    return best + 1, (sx / count, sy / count, su / count, sv / count)
