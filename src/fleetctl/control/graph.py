"""The formation graph: roles, edges, the containment Laplacian and W = −L_F⁻¹ L_FL.

An edge (i, j) means robot i receives the position and broadcast velocity of robot j
(control-law.md §2). Leader edges carry a formation vector c_ji; follower edges a weight.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from enum import Enum

import numpy as np


class Role(str, Enum):
    """A robot's part in the containment law; ``agent``: a robot of a law without roles."""

    main_leader = "main_leader"
    leader = "leader"
    follower = "follower"
    agent = "agent"


#: Per robot, whom it listens to: a leader maps a neighbour to its formation vector c_ji
#: (x, y); a follower lists its neighbours (weight 1) or maps them to weights.
Edges = Mapping[str, Sequence[str] | Mapping[str, tuple[float, float] | float]]


@dataclass(frozen=True)
class Graph:
    """The fleet's graph compiled to index arrays (robot order = fleet file order).

    main: index of the main leader.
    leaders, followers: indices of the leaders (main included) and followers.
    leader_edges: (dst, src) index pairs into secondary leaders, with vectors ``c`` (E×2, m).
    follower_edges: (dst, src) index pairs into followers, with weights ``a``.
    """

    ids: tuple[str, ...]
    roles: tuple[Role, ...]
    main: int
    leaders: np.ndarray
    followers: np.ndarray
    leader_dst: np.ndarray
    leader_src: np.ndarray
    leader_c: np.ndarray
    follower_dst: np.ndarray
    follower_src: np.ndarray
    follower_a: np.ndarray

    @property
    def n(self) -> int:
        return len(self.ids)

    @property
    def secondary(self) -> np.ndarray:
        return self.leaders[self.leaders != self.main]

    def containment_laplacian(self) -> tuple[np.ndarray, np.ndarray]:
        """(L_F, L_FL), rows = followers, L_FL columns = leaders (in ``self.leaders`` order)."""
        f_pos = {int(f): k for k, f in enumerate(self.followers)}
        l_pos = {int(j): k for k, j in enumerate(self.leaders)}
        lf = np.zeros((len(self.followers), len(self.followers)))
        lfl = np.zeros((len(self.followers), len(self.leaders)))
        for i, j, a in zip(self.follower_dst, self.follower_src, self.follower_a):
            row = f_pos[int(i)]
            lf[row, row] += a
            if int(j) in f_pos:
                lf[row, f_pos[int(j)]] -= a
            else:
                lfl[row, l_pos[int(j)]] -= a
        return lf, lfl

    def containment_matrix(self) -> np.ndarray:
        """W = −L_F⁻¹ L_FL: follower equilibria as convex combinations of the leaders."""
        lf, lfl = self.containment_laplacian()
        if lf.size == 0:
            return np.zeros((0, len(self.leaders)))
        return -np.linalg.solve(lf, lfl)


def graph_problems(ids: Sequence[str], roles: Sequence[Role], graph: Edges) -> list[tuple[tuple, str]]:
    """Every inconsistency of roles and graph, as (key path in the fleet file, message)."""
    problems: list[tuple[tuple, str]] = []
    for k, rid in enumerate(ids):
        if list(ids).index(rid) != k:
            problems.append((("robots", k, "id"), f"duplicate robot id {rid!r}"))
    mains = [k for k, r in enumerate(roles) if r is Role.main_leader]
    found = ", ".join(ids[k] for k in mains) or "none"
    for k in mains[1:] if mains else [None]:
        where = ("robots",) if k is None else ("robots", k, "role")
        problems.append((where, f"exactly one robot must be main_leader (found: {found})"))
    by_id = dict(zip(ids, roles))
    for rid, edges in graph.items():
        problems += _edge_problems(rid, edges, by_id)
    for rid, role in by_id.items():
        if role is not Role.main_leader and not graph.get(rid):
            problems.append((("graph",), f"{role.value} {rid} has no neighbours"))
    if not problems:
        problems += _reachability_problems(graph, by_id)
    return problems


def _edge_problems(rid: str, edges, roles: dict[str, Role]) -> list[tuple[tuple, str]]:
    where = ("graph", rid)
    if rid not in roles:
        return [(where, f"unknown robot {rid!r}")]
    role = roles[rid]
    names = list(edges)
    out = [((*where, j), f"unknown robot {j!r}") for j in names if j not in roles]
    out += [((*where, j), "a robot cannot listen to itself") for j in names if j == rid]
    if role is Role.main_leader and names:
        out.append((where, "the main leader listens to no one (it tracks the trajectory)"))
    elif role is Role.leader:
        if isinstance(edges, list):
            out.append((where, "a leader edge needs a formation vector: write {neighbour: [x, y]}"))
        else:
            for j, c in edges.items():
                if j in roles and roles[j] is Role.follower:
                    out.append(((*where, j), "a leader cannot listen to a follower"))
                elif not isinstance(c, tuple):
                    out.append(((*where, j), "a leader edge needs a formation vector [x, y]"))
    elif role is Role.follower and isinstance(edges, dict):
        for j, a in edges.items():
            if isinstance(a, tuple):
                out.append(((*where, j), "follower edges carry a weight, not a vector"))
    return out


def _reachability_problems(graph: Edges, roles: dict[str, Role]) -> list[tuple[tuple, str]]:
    """A1 for followers, and every secondary leader connected to the main leader."""
    listeners: dict[str, list[str]] = {rid: [] for rid in roles}
    for rid, edges in graph.items():
        for j in edges:
            listeners[j].append(rid)
    main = next(r for r, role in roles.items() if role is Role.main_leader)
    from_main = _reached({main}, listeners)
    from_leaders = _reached({r for r, role in roles.items() if role is not Role.follower}, listeners)
    out = []
    for rid, role in roles.items():
        if role is Role.leader and rid not in from_main:
            out.append((("graph", rid), f"leader {rid} is not connected to the main leader {main}"))
        if role is Role.follower and rid not in from_leaders:
            out.append((("graph", rid), f"follower {rid} is reached by no leader (assumption A1)"))
    return out


def _reached(start: set[str], listeners: dict[str, list[str]]) -> set[str]:
    seen, todo = set(start), deque(start)
    while todo:
        for nxt in listeners[todo.popleft()]:
            if nxt not in seen:
                seen.add(nxt)
                todo.append(nxt)
    return seen


def compile_graph(ids: Sequence[str], roles: Sequence[Role], graph: Edges) -> Graph:
    """Index arrays for a graph without problems (robot order = ``ids``)."""
    ids, roles = tuple(ids), tuple(roles)
    index = {rid: k for k, rid in enumerate(ids)}
    l_edges, f_edges = [], []
    for rid, edges in graph.items():
        i = index[rid]
        items = edges.items() if isinstance(edges, dict) else ((j, 1.0) for j in edges)
        for j, value in items:
            (l_edges if roles[i] is Role.leader else f_edges).append((i, index[j], value))
    return Graph(
        ids=ids,
        roles=roles,
        main=roles.index(Role.main_leader),
        leaders=np.array([k for k, r in enumerate(roles) if r is not Role.follower], dtype=int),
        followers=np.array([k for k, r in enumerate(roles) if r is Role.follower], dtype=int),
        leader_dst=np.array([e[0] for e in l_edges], dtype=int),
        leader_src=np.array([e[1] for e in l_edges], dtype=int),
        leader_c=np.array([e[2] for e in l_edges], dtype=float).reshape(-1, 2),
        follower_dst=np.array([e[0] for e in f_edges], dtype=int),
        follower_src=np.array([e[1] for e in f_edges], dtype=int),
        follower_a=np.array([e[2] for e in f_edges], dtype=float),
    )
