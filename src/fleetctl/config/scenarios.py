"""Fleets built in code, of any size: for benchmarks, tests, experiments and ``fleetctl scenario``.

``scenario_text(kind, n)``: a commented fleet file of n robots, ``kind`` one of
:data:`KINDS`:

- ``ring``: leaders on a circle, followers on a square lattice filling the disc inside;
- ``grid``: robots on a rectangular lattice, the outer lattice rows and columns leaders,
  the interior followers.

Every follower listens to its four lattice neighbours; where a neighbour is missing (the
lattice's edge) it listens to the leader nearest that missing point instead. The target
of a follower is then close to a discrete harmonic interpolation of the leaders, which
for the grid is the lattice itself: the fleet starts near its desired configuration and
the start poses keep every pair at least ``spacing`` apart. Secondary leaders hold their
place relative to the main leader; the main leader drives a straight line while the
formation slowly breathes (cosine scaling), so followers move too.

``ring_fleet(n)`` is the older benchmark fleet (a circle trajectory), kept as it was.
"""

from __future__ import annotations

import math
from collections import deque

import numpy as np
import yaml

from fleetctl.config import Fleet

#: The layouts ``scenario_text`` knows.
KINDS = ("ring", "grid")

_SPEED = 0.1  # m/s of the main leader: well inside the limits below
_SCALE = {"kind": "cosine", "amplitude": 0.1, "period": 60.0}  # s = 1 + 0.1 (1 − cos 2πt/60)


def _ring_layout(n: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(leaders L×2, followers F×2) in the trajectory frame, centred on the origin."""
    if n < 4:
        raise ValueError("a ring fleet needs at least 4 robots")
    side = math.ceil(math.sqrt(n)) + 4
    # lattice offset by half a cell, so the points nearest the centre come in symmetric fours
    g = (np.arange(side) - (side - 1) / 2) * spacing
    lattice = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    order = np.lexsort((np.arctan2(lattice[:, 1], lattice[:, 0]), np.round(np.hypot(*lattice.T), 9)))
    lattice = lattice[order]
    n_leaders = max(3, min(n // 2, round(math.sqrt(n))))
    for _ in range(20):  # the ring's size depends on how many followers it holds, and back
        followers = lattice[: n - n_leaders]
        radius = float(np.hypot(*followers.T).max()) + spacing if len(followers) else spacing
        want = max(3, min(n // 2, math.floor(2 * math.pi * radius / (2 * spacing))))
        if want == n_leaders:
            break
        n_leaders = want
    ang = 2 * math.pi * np.arange(n_leaders) / n_leaders
    leaders = radius * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
    return leaders, followers


def _grid_layout(n: int, spacing: float) -> tuple[np.ndarray, np.ndarray]:
    """(leaders, followers): a W×H lattice, its border leaders; lattice points beyond n
    are left out of the interior's last row."""
    if n < 9:
        raise ValueError("a grid fleet needs at least 9 robots (a 3×3 lattice); use ring")
    width = math.ceil(math.sqrt(n))
    height = math.ceil(n / width)
    if height < 3:
        height = 3
    border, inner = [], []
    for row in range(height):
        for col in range(width):
            p = ((col - (width - 1) / 2) * spacing, (row - (height - 1) / 2) * spacing)
            (border if row in (0, height - 1) or col in (0, width - 1) else inner).append(p)
    excess = len(border) + len(inner) - n
    if excess > len(inner) - 1:
        raise ValueError(f"no grid of {n} robots has a follower; use ring")
    return np.array(border), np.array(inner[: len(inner) - excess])


def _follower_graph(leaders: np.ndarray, followers: np.ndarray, spacing: float,
                    leader_ids: list[str], follower_ids: list[str]) -> dict[str, list[str]]:
    """Each follower: its lattice neighbours, a missing one replaced by the leader nearest it."""
    key = {tuple(np.round(p / spacing * 2).astype(int)): k for k, p in enumerate(followers)}
    leader_at = {tuple(np.round(p / spacing * 2).astype(int)): k for k, p in enumerate(leaders)}
    graph: dict[str, list[str]] = {}
    for k, p in enumerate(followers):
        names: list[str] = []
        for step in ((1, 0), (0, 1), (-1, 0), (0, -1)):
            q = p + np.array(step) * spacing
            cell = tuple(np.round(q / spacing * 2).astype(int))
            if cell in key:
                name = follower_ids[key[cell]]
            elif cell in leader_at:
                name = leader_ids[leader_at[cell]]
            else:
                name = leader_ids[int(np.argmin(np.hypot(*(leaders - q).T)))]
            if name not in names:
                names.append(name)
        graph[follower_ids[k]] = names
    return graph


def _connected(graph: dict, leader_ids: list[str]) -> bool:
    """Every follower reaches a leader by following whom it listens to (A1)."""
    reach, todo = set(leader_ids), deque(leader_ids)
    heard_by: dict[str, list[str]] = {}
    for f, names in graph.items():
        for name in names if isinstance(names, list) else names.keys():
            heard_by.setdefault(name, []).append(f)
    while todo:
        for f in heard_by.get(todo.popleft(), ()):
            if f not in reach:
                reach.add(f)
                todo.append(f)
    return reach >= set(graph)


def scenario_data(kind: str, n: int, rate_hz: float = 100.0, spacing: float = 0.5) -> dict:
    """The fleet file of ``scenario_text`` as a dict."""
    if kind not in KINDS:
        raise ValueError(f"unknown scenario {kind!r}; known: {', '.join(KINDS)}")
    if spacing <= 0.4:  # d + w of the avoidance field below, with room to spare
        raise ValueError("spacing must be above 0.4 m")
    leaders, followers = (_ring_layout if kind == "ring" else _grid_layout)(n, spacing)
    # the main leader: the leader with the largest x (front of the formation), ties lowest y
    main = int(np.lexsort((leaders[:, 1], -leaders[:, 0]))[0])
    leaders = np.concatenate([np.delete(leaders, main, axis=0), leaders[main:main + 1]])
    n_f = len(followers)
    follower_ids = [f"R{k + 1}" for k in range(n_f)]
    leader_ids = [f"R{k + 1}" for k in range(n_f, n)]
    main_id, origin = leader_ids[-1], leaders[-1]
    graph: dict = {rid: {main_id: [round(float(c), 6) for c in p - origin]}
                   for rid, p in zip(leader_ids[:-1], leaders[:-1])}
    graph.update(_follower_graph(leaders, followers, spacing, leader_ids, follower_ids))
    if not _connected(graph, leader_ids):  # a lattice is connected; a bug here must not ship
        raise ValueError(f"the {kind} graph of {n} robots is not connected")
    start = -origin  # the main leader starts at the world origin
    initial = {rid: {"front": [round(float(c), 6) for c in p + start], "theta": 0.0}
               for rid, p in zip(follower_ids + leader_ids, np.concatenate([followers, leaders]))}
    robots = ([{"id": r, "role": "follower"} for r in follower_ids]
              + [{"id": r, "role": "leader"} for r in leader_ids[:-1]] + [{"id": main_id, "role": "main_leader"}])
    return {
        "version": 1,
        "name": f"{kind}{n}",
        "rate_hz": rate_hz,
        "duration_s": 30.0,
        "limits": {"l": 0.15, "v_max": 0.5, "w_max": 2.0},
        "robots": robots,
        "graph": graph,
        "trajectory": {"kind": "line", "start": [0.0, 0.0], "direction": [1.0, 0.0], "speed": _SPEED},
        "formation": {"rotation": "trajectory_heading", "scaling": dict(_SCALE)},
        "gains": {"k_m": 1.0, "k_f": 2.0, "k_c": 3.0},
        "avoidance": {"d": 0.2, "epsilon": 0.5, "w": 0.1, "rho_max": 50.0},
        "feedforward": "nominal",
        "followers": "decentralized",
        "pose_source": {"kind": "sim"},
        "robot_link": {"kind": "sim"},
        "sim": {"initial": initial},
    }


def _flow(value) -> str:
    return yaml.safe_dump(value, default_flow_style=True, width=10**9).strip()


def scenario_text(kind: str, n: int, rate_hz: float = 100.0, spacing: float = 0.5) -> str:
    """A commented fleet file (YAML) of ``n`` robots laid out as ``kind``."""
    data = scenario_data(kind, n, rate_hz, spacing)
    roles = [r["role"] for r in data["robots"]]
    n_f, n_l = roles.count("follower"), len(roles) - roles.count("follower")
    layout = ("leaders on a ring, followers on a lattice inside it" if kind == "ring"
              else "a lattice: its border leaders, its interior followers")
    out = [
        f"# {data['name']}: {n} robots ({n_l} leaders, {n_f} followers), {layout}.",
        f"# Written by `fleetctl scenario {kind} --robots {n}`; start poses at least {spacing:g} m apart.",
        "# Followers listen to their lattice neighbours (a leader stands in at the lattice's edge);",
        "# the main leader drives a straight line while the formation breathes.",
        "version: 1",
        f"name: {data['name']}",
        f"rate_hz: {data['rate_hz']:g}          # Hz",
        f"duration_s: {data['duration_s']:g}       # s, default for --duration",
        "",
        f"limits: {_flow(data['limits'])}   # m, m/s, rad/s",
        "",
        "robots:",
        *(f"  - {_flow(r)}" for r in data["robots"]),
        "",
        "graph:",
        "  # secondary leaders: main leader -> formation vector c_ji (m, trajectory frame: x forward)",
        *(f"  {rid}: {_flow(v)}" for rid, v in data["graph"].items() if isinstance(v, dict)),
        "  # followers: the neighbours they listen to (weight 1)",
        *(f"  {rid}: {_flow(v)}" for rid, v in data["graph"].items() if isinstance(v, list)),
        "",
        f"trajectory: {_flow(data['trajectory'])}   # m, m/s",
        "",
        "formation:",
        "  rotation: trajectory_heading",
        f"  scaling: {_flow(data['formation']['scaling'])}   # s = 1 + a (1 - cos 2πt/T)",
        "",
        f"gains: {_flow(data['gains'])}   # m/s",
        f"avoidance: {_flow(data['avoidance'])}   # m, m/s",
        "feedforward: nominal",
        "followers: decentralized",
        "",
        "pose_source: {kind: sim}",
        "robot_link: {kind: sim}",
        "",
        "sim:",
        "  initial:   # front point z(0) (m, control frame) and heading (rad)",
        *(f"    {rid}: {_flow(v)}" for rid, v in data["sim"]["initial"].items()),
        "",
    ]
    return "\n".join(out)


def scenario_fleet(kind: str, n: int, rate_hz: float = 100.0, spacing: float = 0.5) -> Fleet:
    """The validated fleet of ``scenario_text``."""
    from fleetctl.config import parse_fleet

    return parse_fleet(scenario_text(kind, n, rate_hz, spacing), f"<{kind}{n}>")[0]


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

    return parse_fleet(yaml.safe_dump(data), f"<ring{n}>")[0]
