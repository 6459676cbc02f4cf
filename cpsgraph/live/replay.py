"""A campaign log replayed shot by shot through :class:`~cpsgraph.live.campaign.LiveCampaign`, as a
live run would meet it (attitude and odometry of each new stop, the shots in log order, the previous
stop released when the parent moves on): the innovation test of every shot before it is absorbed.

One loop for the innovation study (tests/test_live.py) and the blunder study
(experiments/live_blunders.py).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from cpsgraph.campaign.log import CampaignLog
from cpsgraph.live.campaign import Innovation, LiveCampaign, LiveConfig


@dataclass
class ReplayedShot:
    index: int  # in the log
    place: int  # 0: the stop's first shot, 1: its second ...
    test: Innovation


def replay_log(
    log: CampaignLog,
    config: LiveConfig | None = None,
    tested: Callable[[int], np.ndarray] | None = None,
) -> list[ReplayedShot]:
    """Every shot's test; ``tested(i)`` is the measurement tested for shot i (default: the logged one),
    the logged one is absorbed either way (as a re-shoot would leave the log)."""
    live = LiveCampaign(log.control, config or LiveConfig())
    odometry = {b: (a, f, left, d) for a, b, f, left, d in log.odometry}
    current, place, out = None, 0, []
    for i, (s, t) in enumerate(zip(log.shot_station, log.shot_target, strict=True)):
        if s != current:
            if current is not None:
                live.release_stop(current)
            current, place = s, 0
            live.add_attitude(s, *log.station_tilt[s])
            if s in odometry:
                live.add_odometry(odometry[s][0], s, *odometry[s][1:])
        z = log.shots_rae[i] if tested is None else tested(i)
        test = live.test_shot(s, t, z, log.shot_sigmas_rae[i])
        out.append(ReplayedShot(i, place, test))
        live.add_shot(s, t, log.shots_rae[i], log.shot_sigmas_rae[i], innovation=test if tested is None else None)
        place += 1
    return out
