"""The fleet file: YAML → validated :class:`~fleetctl.config.models.Fleet`.

Every problem is reported with the file, the line and the key path, one per line
(:class:`fleetctl.errors.ConfigError`).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import yaml
from pydantic import BaseModel, ValidationError

from fleetctl.config.models import (
    Adapter,
    Circle,
    ConstantScale,
    CosineScale,
    Fleet,
    Lemniscate,
    Line,
    PiecewiseLinearScale,
)
from fleetctl.control.graph import Role, graph_problems
from fleetctl.errors import AdapterError, ConfigError, ConfigProblem
from fleetctl.registry import (
    POSE_SOURCE_GROUP,
    ROBOT_LINK_GROUP,
    law_settings,
    load_adapter,
    load_law,
    validate_settings,
)


def _line_index(node: yaml.Node, path: tuple = ()) -> Iterator[tuple[tuple, int]]:
    """(key path, 1-based line) for every node of a composed YAML document."""
    yield path, node.start_mark.line + 1
    if isinstance(node, yaml.MappingNode):
        for key, value in node.value:
            yield (*path, key.value), key.start_mark.line + 1
            yield from _line_index(value, (*path, key.value))
    elif isinstance(node, yaml.SequenceNode):
        for i, item in enumerate(node.value):
            yield from _line_index(item, (*path, i))


def _normalise(path: tuple) -> tuple:
    return tuple(str(p) for p in path)


def _line_of(lines: dict[tuple, int], loc: tuple) -> int | None:
    """The line of the deepest part of ``loc`` present in the file."""
    loc = _normalise(loc)
    for n in range(len(loc), -1, -1):
        if loc[:n] in lines:
            return lines[loc[:n]]
    return None


def _clean_loc(loc: tuple) -> tuple:
    """Drop pydantic's union-branch tags (e.g. 'lemniscate', 'list[str]') from a path."""
    return tuple(p for p in loc if isinstance(p, int) or "[" not in str(p) and p not in _TAGS)


def _kinds(*models: type[BaseModel]) -> set[str]:
    return {m.model_fields["kind"].annotation.__args__[0] for m in models}


#: Tags pydantic puts in an error's path for the union branch it tried: the discriminated
#: unions' kinds, and ``float`` for a follower weight tried in place of a leader vector.
_TAGS = _kinds(Lemniscate, Circle, Line, ConstantScale, CosineScale, PiecewiseLinearScale) | {"float"}


def _problems(exc: ValidationError, file: str, lines: dict[tuple, int]) -> list[ConfigProblem]:
    problems, seen = [], set()
    for err in exc.errors(include_url=False):
        loc = _clean_loc(err["loc"])
        if err["type"] in ("union_tag_invalid", "union_tag_not_found"):
            loc = (*loc, "kind")  # the discriminator key is what is wrong
        key = _key(loc)
        msg = err["msg"].removeprefix("Value error, ")
        if (key, msg) in seen:
            continue
        seen.add((key, msg))
        problems.append(ConfigProblem(file, _line_of(lines, loc), key, msg))
    return problems


def parse_fleet(text: str, file: str = "<string>") -> tuple[Fleet, dict[tuple, int]]:
    """Validate fleet YAML ``text``; returns the fleet and its key-path → line index."""
    try:
        node = yaml.compose(text, Loader=yaml.SafeLoader)
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = mark.line + 1 if mark else None
        raise ConfigError([ConfigProblem(file, line, "", f"invalid YAML: {exc.problem or exc}")]) from None
    if not isinstance(data, dict):
        raise ConfigError([ConfigProblem(file, 1, "", "a fleet file is a mapping of keys")])
    lines: dict[tuple, int] = {}
    for p, ln in _line_index(node):
        lines.setdefault(_normalise(p), ln)  # a key's own line before its value's
    try:
        fleet = Fleet.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_problems(exc, file, lines)) from None
    problems = [ConfigProblem(file, _line_of(lines, loc), _key(loc), msg) for loc, msg in _semantic_problems(fleet)]
    if problems:
        raise ConfigError(problems)
    return fleet, lines


def _key(loc: tuple) -> str:
    return ".".join(str(p) if not isinstance(p, int) else f"[{p}]" for p in loc).replace(".[", "[")


def _semantic_problems(fleet: Fleet) -> list[tuple[tuple, str]]:
    """Problems pydantic cannot see: the law's settings, and each adapter's own."""
    problems = _law_problems(fleet)
    problems += [(("sim", "initial", rid), f"unknown robot {rid!r}") for rid in fleet.sim.initial if rid not in fleet.ids]
    problems += _shared_problems(fleet)
    hard = fleet.safety.hard_distance_m
    if hard is not None and hard >= fleet.avoidance.d:
        problems.append((("safety", "hard_distance_m"), f"must be below the law's d = {fleet.avoidance.d:g} m"))
    for section, group in (("pose_source", POSE_SOURCE_GROUP), ("robot_link", ROBOT_LINK_GROUP)):
        adapter: Adapter = getattr(fleet, section)
        try:
            validate_settings(load_adapter(group, adapter.kind), adapter.settings)
        except AdapterError as exc:
            problems.append(((section, "kind"), str(exc)))
        except ValidationError as exc:
            for err in exc.errors(include_url=False):
                problems.append(((section, "settings", *err["loc"]), err["msg"]))
    return problems


def _law_problems(fleet: Fleet) -> list[tuple[tuple, str]]:
    """The law's own settings: the containment sections, or ``law.settings`` by the law's model."""
    if fleet.law.kind == "containment":
        return _containment_problems(fleet)
    try:
        law_cls = load_law(fleet.law.kind)
        settings = law_settings(law_cls, fleet.law.settings)
    except AdapterError as exc:
        return [(("law", "kind" if "settings" not in str(exc) else "settings"), str(exc))]
    except ValidationError as exc:
        return [(("law", "settings", *err["loc"]), f"law {fleet.law.kind!r}: {err['msg']}")
                for err in exc.errors(include_url=False)]
    return [(("law", "settings", *loc), f"law {fleet.law.kind!r}: {msg}") for loc, msg in law_cls.problems(fleet, settings)]


def _containment_problems(fleet: Fleet) -> list[tuple[tuple, str]]:
    """The containment law needs its sections, a role for every robot and a sound graph."""
    if fleet.law.settings:
        return [(("law", "settings"), "law 'containment': its settings are the fleet file's own sections "
                                      "(graph, trajectory, formation, gains, avoidance), not law.settings")]
    missing = [((key,), "Field required") for key in ("graph", "trajectory", "gains") if key not in fleet.model_fields_set]
    missing += [(("robots", k, "role"), "Field required (the containment law's: main_leader, leader or follower)")
                for k, r in enumerate(fleet.robots) if r.role is Role.agent]
    return missing or graph_problems(fleet.ids, [r.role for r in fleet.robots], fleet.graph)


def _shared_problems(fleet: Fleet) -> list[tuple[tuple, str]]:
    """Two robots cannot share a tracked body or a (real) link."""
    out, bodies, links = [], {}, {}
    for k, r in enumerate(fleet.robots):
        if r.body_key in bodies:
            out.append((("robots", k, "body"), f"{r.id} and {bodies[r.body_key]} share the body {r.body_key!r}"))
        bodies.setdefault(r.body_key, r.id)
        if r.link != "loop://" and r.link in links:
            out.append((("robots", k, "link"), f"{r.id} and {links[r.link]} share the link {r.link!r}"))
        links.setdefault(r.link, r.id)
    return out


def load_fleet(path: str | Path) -> Fleet:
    """Load and validate a fleet file; raises ConfigError naming file, line and key."""
    return load_fleet_with_source(path)[0]


def load_fleet_with_source(path: str | Path) -> tuple[Fleet, str]:
    """Like load_fleet, also returning the file's text (a recording attaches it)."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([ConfigProblem(str(path), None, "", exc.strerror or str(exc))]) from None
    except UnicodeDecodeError as exc:
        raise ConfigError([ConfigProblem(str(path), None, "", f"not UTF-8 text ({exc.reason} at byte {exc.start})")]) from None
    return parse_fleet(text, str(path))[0], text
