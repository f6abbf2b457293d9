"""Fleets built in code, of any size: for benchmarks, tests and experiments.

``ring_fleet(n)``: a main leader on a circle trajectory, secondary leaders on a ring
formation around it, and followers in a grid inside the ring, each listening to two
leaders and the previous follower (so A1 holds and W is dense enough to be interesting).
"""

from __future__ import annotations

import math

from fleetctl.config import Fleet


def ring_fleet(n: int, rate_hz: float = 100.0, spacing: float = 0.5) -> Fleet:
    """An n-robot fleet (n ≥ 4) whose start poses are at least ``spacing`` m apart."""
    if n < 4:
        raise ValueError("a ring fleet needs at least 4 robots")
    n_leaders = max(3, n // 4)
    n_followers = n - n_leaders
    side = math.ceil(math.sqrt(n_followers))
    radius = max(1.0, spacing * side * 0.75 + spacing)
    ids = [f"R{k + 1}" for k in range(n)]
    followers, leaders = ids[:n_followers], ids[n_followers:]
    main = leaders[-1]
    robots = [{"id": r, "role": "follower"} for r in followers]
    robots += [{"id": r, "role": "leader"} for r in leaders[:-1]] + [{"id": main, "role": "main_leader"}]
    graph: dict = {}
    initial: dict = {}
    for k, r in enumerate(leaders[:-1], start=1):
        ang = 2 * math.pi * k / n_leaders
        # the ring's centre lies `radius` behind the main leader (trajectory frame)
        c = [radius * (math.cos(ang) - 1.0), radius * math.sin(ang)]
        graph[r] = {main: c}
        initial[r] = {"front": c, "theta": 0.0}
    initial[main] = {"front": [0.0, 0.0], "theta": 0.0}
    for k, r in enumerate(followers):
        a, b = leaders[k % (n_leaders - 1)], leaders[(k + n_leaders // 2) % n_leaders]
        graph[r] = [a, b] + ([followers[k - 1]] if k else [])
        row, col = divmod(k, side)
        x = -radius + (col - (side - 1) / 2) * spacing
        y = (row - (side - 1) / 2) * spacing
        initial[r] = {"front": [x, y], "theta": 0.0}
    data = {
        "name": f"ring{n}",
        "rate_hz": rate_hz,
        "duration_s": 30.0,
        "limits": {"v_max": 0.5, "w_max": 2.0},
        "robots": robots,
        "graph": graph,
        "trajectory": {"kind": "circle", "center": [0.0, radius * 2], "radius": radius * 2, "period": 120.0,
                       "phase": -math.pi / 2},
        "formation": {"rotation": "trajectory_heading"},
        "gains": {"k_m": 1.0, "k_f": 2.0, "k_c": 3.0},
        "avoidance": {"d": 0.2, "epsilon": 0.5, "w": 0.1, "rho_max": 50.0},
        "sim": {"initial": initial},
    }
    from fleetctl.config import parse_fleet
    import yaml

    return parse_fleet(yaml.safe_dump(data), f"<ring{n}>")[0]
