"""The platoon headway policy Δ* implied by the learned HQM.

Δ* = (l/γ) / (F − b): the time the bottleneck needs, beyond serving the measured CAV inflow
b, to discharge one platoon's worth of equivalents. With F and b in veh/h the result is
converted to seconds. When F ≤ b no finite headway clears the bottleneck: the policy says so
(``finite = False`` and a reason) instead of dividing by zero or returning a negative time.
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class HeadwayPolicy:
    delta_star_s: float | None
    finite: bool
    reason: str


def delta_star(l: int, gamma: float, F_veh_per_h: float, b_veh_per_h: float) -> HeadwayPolicy:
    """Δ* in seconds for platoon size l, scaling γ, capacity F and CAV inflow b."""
    if l < 1 or gamma < 1 or F_veh_per_h <= 0 or b_veh_per_h < 0:
        raise ValueError(
            f"need l >= 1, gamma >= 1, F > 0, b >= 0; got l={l}, gamma={gamma}, "
            f"F={F_veh_per_h}, b={b_veh_per_h}"
        )
    spare = F_veh_per_h - b_veh_per_h
    if spare <= 0:
        return HeadwayPolicy(
            None,
            False,
            f"CAV inflow b={b_veh_per_h:.0f} veh/h is at or above capacity "
            f"F={F_veh_per_h:.0f} veh/h: no finite headway",
        )
    return HeadwayPolicy((l / gamma) / spare * 3600.0, True, "")
