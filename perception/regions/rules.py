"""Region rules in TOML: parsing and validation.

A rules file holds ``[[platform]]`` tables (see :class:`PlatformProfile`) and ordered
``[[rule]]`` tables::

    [[rule]]
    name = "too_close_to_obstacle"                       # unique
    when = ["distance_to_obstacle <= platform.radius"]   # all must hold; empty: always
    navigable = { ground = "no" }                        # or "no" for every platform
    terrain = "argmax"                                   # or a class name (optional)
    confidence = 1.0                                     # optional, 0..1

For each output (``terrain`` and each platform's navigability) the first rule in file
order that sets the output and matches the cell decides it. Conditions:

- ``<cue> <op> <rhs>``: ``op`` in ``< <= > >= == !=``; ``rhs`` a number or
  ``platform.<radius|max_step|max_slope|altitude_min|altitude_max>``;
- ``<cue> is unknown`` / ``<cue> is known`` (NaN test);
- ``class [not] in [a, b]`` or ``class [not] in platform.<allowed_classes|no_fly_classes>``
  (the cell's terrain class as decided by the terrain rules);
- ``nav.<platform> == yes|no|unknown`` (another platform's decision).

Cues are those of ``semslam.core.cues`` plus ``region_size`` (m^2 of the connected
region of equal terrain class). Validation errors (:class:`RulesError`) name the file,
the line and the rule: an unknown cue, class, platform or attribute, outputs that depend
on each other in a cycle, a rule whose conditions contradict each other, or two rules
with the same conditions that decide the same output differently.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

from perception.errors import PerceptionError
from perception.regions.platforms import CLASS_ATTRIBUTES, NUMERIC_ATTRIBUTES, PlatformProfile
from semslam.core.classes import CLASS_BY_NAME
from semslam.core.cues import cue_names

TERRAIN = "terrain"
REGION_SIZE = "region_size"
NAV_VALUES: tuple[str, ...] = ("unknown", "no", "yes")
_RULE_KEYS = {"name", "when", "terrain", "navigable", "platforms", "confidence"}
_PLATFORM_KEYS = {
    "name",
    "kind",
    "radius",
    "max_step",
    "max_slope",
    "allowed_classes",
    "altitude_min",
    "altitude_max",
    "no_fly_classes",
}


class RulesError(PerceptionError):
    """A rules file is invalid; the message names the file, line and rule."""

    exit_status = 1


@dataclass(frozen=True, slots=True)
class Condition:
    """One parsed condition. ``kind``: ``compare``, ``known``, ``class`` or ``nav``."""

    text: str
    line: int
    kind: str
    cue: str = ""
    op: str = ""
    value: float = math.nan
    #: ``platform.<attr>`` reference instead of a constant
    ref: str = ""
    classes: tuple[str, ...] = ()
    negate: bool = False
    #: for ``nav`` conditions: the platform referenced and the value compared
    platform: str = ""
    nav: str = ""

    @property
    def key(self) -> str:
        return " ".join(self.text.split())


@dataclass(frozen=True, slots=True)
class Rule:
    name: str
    line: int
    conditions: tuple[Condition, ...]
    #: ``None``, ``"argmax"`` or a terrain class name
    terrain: str | None
    #: platform -> ``unknown`` / ``no`` / ``yes``
    navigable: Mapping[str, str]
    confidence: float = 1.0

    def outputs(self) -> tuple[str, ...]:
        return ((TERRAIN,) if self.terrain is not None else ()) + tuple(self.navigable)

    def value(self, output: str) -> str:
        if output == TERRAIN:
            assert self.terrain is not None
            return self.terrain
        return self.navigable[output]

    def references_class(self) -> bool:
        return any(c.kind == "class" or c.cue == REGION_SIZE for c in self.conditions)


@dataclass(frozen=True, slots=True)
class RuleSet:
    """Validated rules with their platforms; ``order`` is the evaluation order of outputs."""

    platforms: Mapping[str, PlatformProfile]
    rules: tuple[Rule, ...]
    source: str = "<rules>"
    order: tuple[str, ...] = field(default=())

    @property
    def rule_names(self) -> tuple[str, ...]:
        return tuple(r.name for r in self.rules)

    def depends_on_terrain(self, output: str) -> bool:
        """Whether a platform's decisions depend (directly) on the terrain class."""
        return any(output in r.navigable and r.references_class() for r in self.rules)

    def terrain_dependent(self, output: str) -> tuple[bool, ...]:
        """Per rule that sets ``output`` (file order): whether a cell's decision by it
        rests on the terrain class, so that its confidence carries the class's.

        It does when the rule tests the class (or the region size), or when an earlier
        rule for ``output`` does and no class-free rule between the two takes every cell
        that one could (its conditions a subset of the earlier rule's other conditions:
        whether the earlier one held or not, the cells beyond it fail it either way). A
        class test over no classes (``class in platform.no_fly_classes`` with none) does
        not depend on the class. So a ground robot's ``ground_clear`` follows
        ``terrain_not_traversable`` and carries the class's confidence, while a lidar
        return's ``lidar_occupied`` does not; the aerial ``airspace_clear`` follows
        ``building_of_unknown_height``, whose cells ``overhead_of_unknown_height`` takes
        whatever their class."""
        ctx = self.platforms.get(output)

        def tests_class(c: Condition) -> bool:
            if c.cue == REGION_SIZE:
                return True
            if c.kind != "class":
                return False
            classes = ctx.classes(c.ref) if c.ref and ctx is not None else c.classes
            return bool(classes)

        out: list[bool] = []
        pending: list[frozenset[str]] = []  # other conditions of earlier class rules
        for r in self.rules:
            if output not in r.outputs():
                continue
            own = any(tests_class(c) for c in r.conditions)
            keys = frozenset(c.key for c in r.conditions if not tests_class(c))
            out.append(own or bool(pending))
            if own:
                pending.append(keys)
            else:
                # the rules after this one see none of the cells those could take
                pending = [q for q in pending if not keys <= q]
        return tuple(out)

    def uses_region_size(self) -> bool:
        return any(c.cue == REGION_SIZE for r in self.rules for c in r.conditions)

    def with_platforms(self, profiles: Sequence[PlatformProfile]) -> RuleSet:
        """The same rules with some profiles replaced (by name); re-validated."""
        plats = dict(self.platforms)
        for p in profiles:
            plats[p.name] = p
        return _validate(plats, list(self.rules), self.source)


_CMP = re.compile(r"^([A-Za-z_][A-Za-z0-9_.]*)\s*(<=|>=|==|!=|<|>)\s*(.+)$")
_KNOWN = re.compile(r"^([A-Za-z_][A-Za-z0-9_]*)\s+is\s+(unknown|known)$")
_CLASS = re.compile(r"^class\s+(not\s+)?in\s+(.+)$")
_CLASS_EQ = re.compile(r"^class\s*(==|!=)\s*([A-Za-z_]+)$")


def _err(source: str, line: int, rule: str, msg: str) -> RulesError:
    where = f"{source}:{line}" if line else source
    return RulesError(f"{where}: rule {rule!r}: {msg}")


def _parse_class_list(text: str) -> tuple[str, ...] | None:
    t = text.strip()
    if not (t.startswith("[") and t.endswith("]")):
        return None
    items = [s.strip().strip("'\"") for s in t[1:-1].split(",")]
    return tuple(s for s in items if s)


def parse_condition(text: str, line: int, source: str, rule: str) -> Condition:
    """Parse one condition string (see the module docstring)."""
    t = " ".join(str(text).split())
    known_cues = set(cue_names()) | {REGION_SIZE}
    m = _CLASS_EQ.match(t)
    if m:
        return Condition(t, line, "class", classes=(m.group(2),), negate=m.group(1) == "!=")
    m = _CLASS.match(t)
    if m:
        rhs = m.group(2).strip()
        classes = _parse_class_list(rhs)
        if classes is not None:
            return Condition(t, line, "class", classes=classes, negate=bool(m.group(1)))
        if rhs.startswith("platform."):
            return Condition(t, line, "class", ref=rhs[len("platform.") :], negate=bool(m.group(1)))
        raise _err(source, line, rule, f"condition {t!r}: expected a [list] or platform.<attr>")
    m = _KNOWN.match(t)
    if m:
        cue = m.group(1)
        if cue not in known_cues:
            raise _err(
                source,
                line,
                rule,
                f"unknown cue {cue!r} in {t!r} (known: {', '.join(sorted(known_cues))})",
            )
        return Condition(t, line, "known", cue=cue, negate=m.group(2) == "known")
    m = _CMP.match(t)
    if not m:
        raise _err(source, line, rule, f"cannot parse condition {t!r}")
    lhs, op, rhs = m.group(1), m.group(2), m.group(3).strip()
    if lhs.startswith("nav."):
        plat = lhs[4:]
        if op not in ("==", "!="):
            raise _err(source, line, rule, f"condition {t!r}: nav.<platform> takes == or !=")
        val = rhs.strip("'\"")
        if val not in NAV_VALUES:
            raise _err(source, line, rule, f"condition {t!r}: nav values are yes, no, unknown")
        return Condition(t, line, "nav", platform=plat, nav=val, negate=op == "!=")
    if lhs not in known_cues:
        raise _err(
            source,
            line,
            rule,
            f"unknown cue {lhs!r} in {t!r} (known: {', '.join(sorted(known_cues))})",
        )
    if rhs.startswith("platform."):
        return Condition(t, line, "compare", cue=lhs, op=op, ref=rhs[len("platform.") :])
    try:
        value = float(rhs)
    except ValueError:
        raise _err(source, line, rule, f"condition {t!r}: {rhs!r} is not a number") from None
    if math.isnan(value):
        raise _err(
            source, line, rule, f"condition {t!r}: NaN is not a threshold (use 'is unknown')"
        )
    return Condition(t, line, "compare", cue=lhs, op=op, value=value)


def _line_index(text: str) -> tuple[list[int], list[int], list[str]]:
    """Line numbers of each ``[[rule]]`` and ``[[platform]]`` header, and all lines."""
    lines = text.splitlines()
    rules, plats = [], []
    for i, ln in enumerate(lines, start=1):
        s = ln.strip()
        if re.match(r"^\[\[\s*rule\s*\]\]", s):
            rules.append(i)
        elif re.match(r"^\[\[\s*platform\s*\]\]", s):
            plats.append(i)
    return rules, plats, lines


def _find_line(lines: list[str], start: int, needle: str) -> int:
    """The first line at or after ``start`` (1-based) containing ``needle``, else ``start``."""
    for i in range(max(start, 1), len(lines) + 1):
        nxt = lines[i - 1].strip()
        if i > start and re.match(r"^\[\[", nxt):
            break
        if needle in lines[i - 1]:
            return i
    return start


def parse_rules(text: str, source: str = "<rules>") -> RuleSet:
    """Parse and validate a rules document."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise RulesError(f"{source}: invalid TOML ({err})") from err
    rule_lines, plat_lines, lines = _line_index(text)
    unknown = sorted(set(data) - {"rule", "platform"})
    if unknown:
        raise RulesError(
            f"{source}: unknown top-level key(s) {unknown} (expected [[platform]] and [[rule]])"
        )
    raw_plats = data.get("platform", [])
    raw_rules = data.get("rule", [])
    if not isinstance(raw_plats, list) or not isinstance(raw_rules, list):
        raise RulesError(f"{source}: 'platform' and 'rule' must be arrays of tables ([[...]])")
    platforms: dict[str, PlatformProfile] = {}
    for i, rp in enumerate(raw_plats):
        line = plat_lines[i] if i < len(plat_lines) else 0
        where = f"{source}:{line}" if line else source
        if not isinstance(rp, dict):
            raise RulesError(f"{where}: platform must be a table")
        bad = sorted(set(rp) - _PLATFORM_KEYS)
        if bad:
            raise RulesError(
                f"{where}: platform: unknown key(s) {bad} (known: {', '.join(sorted(_PLATFORM_KEYS))})"
            )
        try:
            kw: dict[str, Any] = dict(rp)
            for k in CLASS_ATTRIBUTES:
                if k in kw:
                    kw[k] = tuple(kw[k])
            prof = PlatformProfile(**kw)
        except (TypeError, ValueError) as err:
            raise RulesError(f"{where}: platform: {err}") from err
        if prof.name in platforms:
            raise RulesError(f"{where}: platform {prof.name!r} defined twice")
        platforms[prof.name] = prof
    rules: list[Rule] = []
    for i, rr in enumerate(raw_rules):
        line = rule_lines[i] if i < len(rule_lines) else 0
        rules.append(_parse_rule(rr, line, lines, source, platforms))
    return _validate(platforms, rules, source)


def _parse_rule(
    rr: Any, line: int, lines: list[str], source: str, platforms: Mapping[str, PlatformProfile]
) -> Rule:
    if not isinstance(rr, dict):
        raise RulesError(f"{source}:{line}: rule must be a table")
    name = rr.get("name")
    if not isinstance(name, str) or not name:
        raise _err(source, line, "?", "every rule needs a name")
    bad = sorted(set(rr) - _RULE_KEYS)
    if bad:
        raise _err(
            source, line, name, f"unknown key(s) {bad} (known: {', '.join(sorted(_RULE_KEYS))})"
        )
    when = rr.get("when", [])
    if isinstance(when, str):
        when = [when]
    if not isinstance(when, list) or not all(isinstance(w, str) for w in when):
        raise _err(source, line, name, "'when' must be a list of condition strings")
    conds = tuple(
        parse_condition(w, _find_line(lines, line, w) if line else 0, source, name) for w in when
    )
    terrain = rr.get("terrain")
    if terrain is not None:
        if not isinstance(terrain, str) or (terrain != "argmax" and terrain not in CLASS_BY_NAME):
            tl = _find_line(lines, line, "terrain") if line else 0
            raise _err(
                source,
                tl,
                name,
                f"unknown terrain class {terrain!r} (known: argmax, {', '.join(CLASS_BY_NAME)})",
            )
    nav_raw = rr.get("navigable")
    nl = _find_line(lines, line, "navigable") if line else 0
    navigable: dict[str, str] = {}
    if isinstance(nav_raw, str):
        targets = rr.get("platforms", list(platforms))
        if not isinstance(targets, list):
            raise _err(source, nl, name, "'platforms' must be a list of platform names")
        navigable = {str(p): nav_raw for p in targets}
    elif isinstance(nav_raw, dict):
        if "platforms" in rr:
            raise _err(source, nl, name, "'platforms' only goes with a single navigable value")
        navigable = {str(k): v for k, v in nav_raw.items()}
    elif nav_raw is not None:
        raise _err(source, nl, name, "'navigable' must be a value or a {platform = value} table")
    for p, v in navigable.items():
        if p not in platforms:
            raise _err(
                source,
                nl,
                name,
                f"unknown platform {p!r} (known: {', '.join(platforms) or 'none'})",
            )
        if v not in NAV_VALUES:
            raise _err(
                source, nl, name, f"navigable value for {p} must be yes, no or unknown, got {v!r}"
            )
    if terrain is None and not navigable:
        raise _err(source, line, name, "rule sets neither terrain nor navigable")
    conf = rr.get("confidence", 1.0)
    if isinstance(conf, bool) or not isinstance(conf, (int, float)) or not 0.0 <= conf <= 1.0:
        raise _err(source, line, name, f"confidence must be a number in [0, 1], got {conf!r}")
    return Rule(name, line, conds, terrain, navigable, float(conf))


def _interval_contradiction(conds: Sequence[tuple[Condition, float]]) -> str | None:
    """For comparisons (with resolved values) on one cue: why they cannot all hold."""
    lo, lo_inc, hi, hi_inc = -math.inf, True, math.inf, True
    for c, v in conds:
        if c.op in (">", ">="):
            inc = c.op == ">="
            if v > lo or (v == lo and not inc):
                lo, lo_inc = v, inc
        elif c.op in ("<", "<="):
            inc = c.op == "<="
            if v < hi or (v == hi and not inc):
                hi, hi_inc = v, inc
        elif c.op == "==":
            if v > lo or (v == lo and lo_inc):
                lo, lo_inc = v, True
            if v < hi or (v == hi and hi_inc):
                hi, hi_inc = v, True
    if lo > hi or (lo == hi and not (lo_inc and hi_inc)):
        return " and ".join(repr(c.text) for c, _ in conds) + " cannot all hold"
    return None


def _check_rule_consistency(
    rule: Rule, platforms: Mapping[str, PlatformProfile], source: str
) -> None:
    contexts: list[PlatformProfile | None] = [platforms[p] for p in rule.navigable] or [None]
    if rule.terrain is not None and rule.navigable:
        contexts.append(None)
    for ctx in contexts:
        by_cue: dict[str, list[tuple[Condition, float]]] = {}
        unknown_cues = {c.cue for c in rule.conditions if c.kind == "known" and not c.negate}
        allowed = set(CLASS_BY_NAME)
        n_class = 0
        for c in rule.conditions:
            if c.kind == "compare":
                if c.ref:
                    if ctx is None:
                        continue
                    v = ctx.numeric(c.ref)
                else:
                    v = c.value
                if c.cue in unknown_cues:
                    raise _err(
                        source,
                        c.line,
                        rule.name,
                        f"contradiction: {c.text!r} never holds on an unknown {c.cue}",
                    )
                by_cue.setdefault(c.cue, []).append((c, v))
            elif c.kind == "known" and c.negate and c.cue in unknown_cues:
                raise _err(
                    source, c.line, rule.name, f"contradiction: {c.cue} is both known and unknown"
                )
            elif c.kind == "class":
                if c.ref:
                    if ctx is None:
                        continue
                    cls = set(ctx.classes(c.ref))
                else:
                    cls = set(c.classes)
                allowed = allowed - cls if c.negate else allowed & cls
                n_class += 1
                # an empty platform list alone just disables the rule for that platform
                if not allowed and (n_class > 1 or not c.ref):
                    raise _err(
                        source,
                        c.line,
                        rule.name,
                        "contradiction: no terrain class satisfies its class conditions",
                    )
        for cue, cs in by_cue.items():
            # a single bound that cannot hold (e.g. step > inf) just disables the rule
            why = _interval_contradiction(cs) if len(cs) > 1 else None
            if why:
                raise _err(source, cs[-1][0].line, rule.name, f"contradiction on {cue}: {why}")


def _validate(platforms: Mapping[str, PlatformProfile], rules: list[Rule], source: str) -> RuleSet:
    names: dict[str, Rule] = {}
    for r in rules:
        if r.name in names:
            raise _err(
                source, r.line, r.name, f"duplicate rule name (first at line {names[r.name].line})"
            )
        names[r.name] = r
    # references: classes, platforms, platform attributes
    for r in rules:
        for c in r.conditions:
            if c.kind == "class":
                for k in c.classes:
                    if k not in CLASS_BY_NAME:
                        raise _err(
                            source,
                            c.line,
                            r.name,
                            f"unknown terrain class {k!r} in {c.text!r} (known: {', '.join(CLASS_BY_NAME)})",
                        )
                if c.ref and c.ref not in CLASS_ATTRIBUTES:
                    raise _err(
                        source,
                        c.line,
                        r.name,
                        f"unknown platform attribute {c.ref!r} (class lists: {', '.join(CLASS_ATTRIBUTES)})",
                    )
            if c.kind == "compare" and c.ref and c.ref not in NUMERIC_ATTRIBUTES:
                raise _err(
                    source,
                    c.line,
                    r.name,
                    f"unknown platform attribute {c.ref!r} (numbers: {', '.join(NUMERIC_ATTRIBUTES)})",
                )
            if c.kind == "nav" and c.platform not in platforms:
                raise _err(
                    source,
                    c.line,
                    r.name,
                    f"unknown platform {c.platform!r} in {c.text!r} (known: {', '.join(platforms) or 'none'})",
                )
            if c.ref and r.terrain is not None:
                raise _err(
                    source,
                    c.line,
                    r.name,
                    f"{c.text!r}: platform.{c.ref} has no meaning in a rule that sets the terrain class",
                )
        _check_rule_consistency(r, platforms, source)
    # contradictions between rules with the same conditions
    seen: dict[tuple[str, frozenset[str]], Rule] = {}
    for r in rules:
        key = frozenset(c.key for c in r.conditions)
        for out in r.outputs():
            prev = seen.get((out, key))
            if prev is None:
                seen[(out, key)] = r
            elif prev.value(out) != r.value(out):
                raise _err(
                    source,
                    r.line,
                    r.name,
                    f"contradiction: same conditions as rule {prev.name!r} (line {prev.line}) "
                    f"but {out} = {r.value(out)!r} instead of {prev.value(out)!r}",
                )
    # dependencies between outputs, and their cycles
    outputs = [TERRAIN, *platforms]
    edges: dict[str, dict[str, Rule]] = {o: {} for o in outputs}
    for r in rules:
        deps: set[str] = set()
        for c in r.conditions:
            if c.kind == "class" or c.cue == REGION_SIZE:
                deps.add(TERRAIN)
            if c.kind == "nav":
                deps.add(c.platform)
        for out in r.outputs():
            for d in deps:
                edges[out].setdefault(d, r)
    order = _toposort(outputs, edges, source)
    return RuleSet(dict(platforms), tuple(rules), source, order)


def _toposort(
    outputs: list[str], edges: Mapping[str, Mapping[str, Rule]], source: str
) -> tuple[str, ...]:
    state: dict[str, int] = {}
    order: list[str] = []

    def visit(o: str, path: list[str]) -> None:
        if state.get(o) == 2:
            return
        if state.get(o) == 1:
            cyc = [*path[path.index(o) :], o]
            # the rule that closes the cycle: the one making path[-1] depend on o
            r = edges[path[-1]][o]
            raise _err(
                source, r.line, r.name, "cycle: " + " -> ".join(cyc) + " (each depends on the next)"
            )
        state[o] = 1
        for d in edges[o]:
            visit(d, [*path, o])
        state[o] = 2
        order.append(o)

    for o in outputs:
        visit(o, [])
    return tuple(order)


def default_rules_text() -> str:
    return resources.files("perception.regions").joinpath("default_rules.toml").read_text()


def load_rules(path: str | Path | None = None) -> RuleSet:
    """The rules in ``path``, or the built-in default rules when ``path`` is empty/None."""
    if path is None or str(path) == "":
        return parse_rules(default_rules_text(), "default_rules.toml")
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as err:
        raise RulesError(f"{p}: cannot read rules file ({err.strerror})") from err
    return parse_rules(text, str(p))
