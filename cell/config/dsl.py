"""The configuration DSL's reader: YAML with positions, Klipper-style typed options.

Every option is read through a :class:`Section` with its type and bounds; every problem is
collected (file, line, column, option, rule) instead of raised at once, so a user sees all
the errors of a file in one go.  Options nobody read are reported as unknown — they are
usually typos.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterator, Sequence, TypeVar

import yaml

T = TypeVar("T")
_REQUIRED = object()


@dataclass(frozen=True)
class Problem:
    file: str
    line: int  # 1-based
    column: int  # 1-based
    option: str  # dotted path, e.g. "devices.encoder.port"
    rule: str

    def __str__(self) -> str:
        return f"{self.file}:{self.line}:{self.column}: {self.option}: {self.rule}"


@dataclass(frozen=True)
class Mark:
    """Where an option was written: a problem found later (by a layer that resolves the value,
    e.g. the driver loading a named profile) still names the file, line and column."""

    file: str
    line: int
    column: int
    option: str

    def problem(self, rule: str) -> Problem:
        return Problem(self.file, self.line, self.column, self.option, rule)


class ConfigError(Exception):
    """All problems found in one load; ``str()`` lists them one per line."""

    def __init__(self, problems: Sequence[Problem]):
        self.problems = list(problems)
        super().__init__("\n".join(str(p) for p in self.problems))


@dataclass
class Problems:
    """Collects problems across files; raise once at the end with :meth:`raise_if_any`."""

    items: list[Problem] = field(default_factory=list)

    def add(self, file: str, node: yaml.Node | None, option: str, rule: str) -> None:
        line, col = _where(node)
        self.items.append(Problem(file, line, col, option, rule))

    def raise_if_any(self) -> None:
        if self.items:
            raise ConfigError(self.items)


def _where(node: yaml.Node | None) -> tuple[int, int]:
    """1-based line and column of a node (1, 1 for a node that was not read from a file)."""
    mark = getattr(node, "start_mark", None)
    return (mark.line + 1, mark.column + 1) if mark is not None else (1, 1)


def _line_col(text: str | bytes, pos: int) -> tuple[int, int]:
    nl = b"\n" if isinstance(text, bytes) else "\n"
    return text.count(nl, 0, pos) + 1, pos - (text.rfind(nl, 0, pos) + 1) + 1


def _read(path: Path, problems: Problems) -> str | None:
    """The file's text, or None with the reason among the problems."""
    try:
        raw = path.read_bytes()
    except OSError as exc:
        # A relative path is read from the current folder: say which file that was, so a
        # command started in the wrong folder is recognised at once.
        where = f" (looked for {path.resolve()})" if not path.is_absolute() else ""
        problems.items.append(Problem(str(path), 1, 1, "(file)", f"cannot read: {exc.strerror}{where}; "
                                      "run where the file is, or give its path"))
        return None
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        line, col = _line_col(raw, exc.start)
        problems.items.append(Problem(str(path), line, col, "(file)",
                                      f"not UTF-8 text (byte 0x{raw[exc.start]:02x}): is it a binary or "
                                      "damaged file? save it as UTF-8 text, or give the right file"))
        return None


def _bad_scalars(node: yaml.Node) -> Iterator[tuple[yaml.Node, str]]:
    """Scalars YAML cannot turn into a value (``!!int abc``, an unknown ``!tag``): each with why."""
    seen: set[int] = set()
    todo = [node]
    while todo:
        n = todo.pop()
        if id(n) in seen:  # an alias: the same node again (may even be a cycle)
            continue
        seen.add(id(n))
        if isinstance(n, yaml.ScalarNode):
            try:
                _scalar(n)
            except Exception as exc:  # noqa: BLE001 — PyYAML's constructors raise many kinds
                tag = n.tag.replace("tag:yaml.org,2002:", "!!")
                unknown = isinstance(exc, yaml.constructor.ConstructorError) and exc.problem
                yield n, str(exc.problem) if unknown else f"{n.value!r} is not a valid {tag}"
        elif isinstance(n, yaml.SequenceNode):
            todo.extend(n.value)
        elif isinstance(n, yaml.MappingNode):
            todo.extend(x for kv in n.value for x in kv)


def load_node(path: Path | str, problems: Problems, text: str | None = None, *,
              empty: str = "fill it in, or give the right file") -> yaml.Node | None:
    """Compose a YAML file into a node tree (keeps line/column marks); None when the file cannot
    be read, is not UTF-8, is empty (``empty`` says what to do then) or is not valid YAML."""
    path = Path(path)
    source = _read(path, problems) if text is None else text
    if source is None:
        return None
    file = str(path)
    try:
        node = yaml.compose(source, Loader=yaml.SafeLoader)
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line, col = (mark.line + 1, mark.column + 1) if mark else (1, 1)
        what = exc.problem or "syntax error"
        problems.items.append(Problem(file, line, col, "(yaml)", f"YAML syntax error: {what}; fix the file"))
        return None
    except yaml.reader.ReaderError as exc:  # a character YAML text may not hold (NUL, other controls)
        line, col = _line_col(source, exc.position)
        problems.items.append(Problem(file, line, col, "(file)",
                                      f"not a text file: character #x{exc.character:04x} is not allowed in YAML; "
                                      "is it a binary or damaged file? give the right file"))
        return None
    except (yaml.YAMLError, RecursionError) as exc:
        what = "nested too deeply" if isinstance(exc, RecursionError) else str(exc)
        problems.items.append(Problem(file, 1, 1, "(yaml)", f"not valid YAML: {what}; fix the file"))
        return None
    if node is None:
        problems.items.append(Problem(file, 1, 1, "(file)", f"the file is empty (no options at all); {empty}"))
        return None
    bad = sorted(_bad_scalars(node), key=lambda b: _where(b[0]))
    for n, why in bad:
        problems.add(file, n, "(yaml)", f"{why}; write a plain value")
    return None if bad else node


def _scalar(node: yaml.Node) -> Any:
    return yaml.SafeLoader(" ").construct_object(node, deep=True) if node is not None else None


class Section:
    """A mapping in a config file, read option by option with types and bounds."""

    def __init__(self, node: yaml.Node | None, file: str, problems: Problems, path: str = ""):
        self.file = file
        self.problems = problems
        self.path = path
        self.node = node
        self._items: dict[str, tuple[yaml.Node, yaml.Node]] = {}
        self._read: set[str] = set()
        self.valid = isinstance(node, yaml.MappingNode)
        if node is not None and not self.valid:
            problems.add(file, node, path or "(top)", "must be a mapping of options")
        elif node is not None:
            for key_node, value_node in node.value:
                key = str(key_node.value)
                if key in self._items:
                    problems.add(file, key_node, self._opt(key), "option given twice")
                self._items[key] = (key_node, value_node)

    # -- helpers -----------------------------------------------------------------------
    def _opt(self, key: str) -> str:
        return f"{self.path}.{key}" if self.path else key

    def error(self, key: str, rule: str) -> None:
        """Report a problem with option ``key`` (or with the section itself if absent)."""
        self.problems.items.append(self.mark(key).problem(rule))

    def mark(self, key: str) -> Mark:
        """Where option ``key`` is written (the section itself if it is not, or if key is "")."""
        node = self._items[key][1] if key in self._items else self.node
        line, col = _where(node)
        return Mark(self.file, line, col, self._opt(key) if key else self.path)

    def has(self, key: str) -> bool:
        return key in self._items

    def keys(self) -> list[str]:
        return list(self._items)

    def node_of(self, key: str) -> yaml.Node | None:
        return self._items[key][1] if key in self._items else None

    def _raw(self, key: str, default: Any) -> tuple[bool, Any, yaml.Node | None]:
        self._read.add(key)
        if key not in self._items:
            if default is _REQUIRED:
                self.problems.add(self.file, self.node, self._opt(key), "required option is missing")
            return False, default, None
        node = self._items[key][1]
        if isinstance(node, yaml.ScalarNode):
            return True, _scalar(node), node
        return True, node, node

    # -- typed getters -----------------------------------------------------------------
    def getfloat(self, key: str, default: Any = _REQUIRED, *, minval: float | None = None,
                 maxval: float | None = None, above: float | None = None,
                 below: float | None = None, unit: str = "") -> float:
        found, value, node = self._raw(key, default)
        if not found:
            return float(value) if isinstance(value, (int, float)) else math.nan
        u = f" {unit}" if unit else ""
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            self.error(key, f"must be a number{(' in' + u) if unit else ''}, got {_show(value)}")
            return math.nan
        value = float(value)
        if minval is not None and value < minval:
            self.error(key, f"must be >= {minval:g}{u}, got {value:g}")
        if maxval is not None and value > maxval:
            self.error(key, f"must be <= {maxval:g}{u}, got {value:g}")
        if above is not None and value <= above:
            self.error(key, f"must be > {above:g}{u}, got {value:g}")
        if below is not None and value >= below:
            self.error(key, f"must be < {below:g}{u}, got {value:g}")
        return value

    def getint(self, key: str, default: Any = _REQUIRED, *, minval: int | None = None,
               maxval: int | None = None) -> int:
        found, value, node = self._raw(key, default)
        if not found:
            return value if isinstance(value, int) else 0
        if isinstance(value, bool) or not isinstance(value, int):
            self.error(key, f"must be an integer, got {_show(value)}")
            return 0
        if minval is not None and value < minval:
            self.error(key, f"must be >= {minval}, got {value}")
        if maxval is not None and value > maxval:
            self.error(key, f"must be <= {maxval}, got {value}")
        return value

    def getbool(self, key: str, default: Any = _REQUIRED) -> bool:
        found, value, node = self._raw(key, default)
        if not found:
            return bool(value) if value is not _REQUIRED else False
        if not isinstance(value, bool):
            self.error(key, f"must be true or false, got {_show(value)}")
            return False
        return value

    def getstr(self, key: str, default: Any = _REQUIRED, *, nonempty: bool = True) -> str:
        found, value, node = self._raw(key, default)
        if not found:
            return value if isinstance(value, str) else ""
        if not isinstance(value, str):
            self.error(key, f"must be a text string, got {_show(value)}")
            return ""
        if nonempty and not value.strip():
            self.error(key, "must not be empty")
        return value

    def getchoice(self, key: str, choices: Sequence[str], default: Any = _REQUIRED) -> str:
        value = self.getstr(key, default)
        if self.has(key) and isinstance(value, str) and value not in choices:
            self.error(key, f"must be one of {', '.join(choices)}; got {value!r}")
            return choices[0]
        return value if value in choices else (default if isinstance(default, str) else choices[0])

    def getlist(self, key: str, default: Any = _REQUIRED, *, of: Callable[[Any], T] = float,
                length: int | None = None, minlen: int = 0) -> tuple[T, ...]:
        found, value, node = self._raw(key, default)
        if not found:
            return tuple(value) if isinstance(value, (list, tuple)) else ()
        if not isinstance(node, yaml.SequenceNode):
            self.error(key, f"must be a list, got {_show(value if not isinstance(value, yaml.Node) else '(mapping)')}")
            return ()
        items = [_scalar(n) if isinstance(n, yaml.ScalarNode) else n for n in node.value]
        if length is not None and len(items) != length:
            self.error(key, f"must have exactly {length} items, got {len(items)}")
            return ()
        if len(items) < minlen:
            self.error(key, f"must have at least {minlen} items, got {len(items)}")
        out: list[T] = []
        for i, item in enumerate(items):
            bad = isinstance(item, yaml.Node) or (of is float and (isinstance(item, bool) or not isinstance(item, (int, float))))
            bad = bad or (of is str and not isinstance(item, str)) or (of is int and (isinstance(item, bool) or not isinstance(item, int)))
            if bad:
                self.problems.add(self.file, node.value[i], f"{self._opt(key)}[{i}]",
                                  f"must be a {'number' if of in (float, int) else 'text string'}, got {_show(item)}")
                continue
            if of is float and not math.isfinite(item):
                self.problems.add(self.file, node.value[i], f"{self._opt(key)}[{i}]", "must be finite")
                continue
            out.append(of(item))
        return tuple(out)

    def getxyz(self, key: str, default: Any = _REQUIRED) -> tuple[float, float, float]:
        """A point or vector ``[x, y, z]`` (NaNs after a reported problem)."""
        v = self.getlist(key, default, length=3)
        return (v[0], v[1], v[2]) if len(v) == 3 else (math.nan, math.nan, math.nan)

    def getsection(self, key: str, required: bool = True) -> "Section":
        self._read.add(key)
        node = self._items[key][1] if key in self._items else None
        if node is None and required:
            self.problems.add(self.file, self.node, self._opt(key), "required section is missing")
        return Section(node, self.file, self.problems, self._opt(key))

    def getsections(self, key: str, required: bool = True) -> Iterator[tuple[str, "Section"]]:
        """A mapping of named subsections, e.g. ``devices: {encoder: {...}, robot: {...}}``."""
        sec = self.getsection(key, required)
        sec._read.update(sec._items)
        for name in sec.keys():
            yield name, Section(sec._items[name][1], self.file, self.problems, sec._opt(name))

    def getseq(self, key: str, required: bool = True) -> list["Section"]:
        """A list of mappings, e.g. ``bins: [{name: glass, ...}, ...]``."""
        self._read.add(key)
        node = self._items[key][1] if key in self._items else None
        if node is None:
            if required:
                self.problems.add(self.file, self.node, self._opt(key), "required list is missing")
            return []
        if not isinstance(node, yaml.SequenceNode):
            self.error(key, "must be a list")
            return []
        return [Section(n, self.file, self.problems, f"{self._opt(key)}[{i}]") for i, n in enumerate(node.value)]

    def ignore_rest(self) -> None:
        """Leave the other options unchecked (the section's kind is wrong: they would only be noise)."""
        self._read.update(self._items)

    def finish(self) -> None:
        """Report every option that was given but never read (unknown, usually a typo)."""
        for key, (key_node, _value) in self._items.items():
            if key not in self._read:
                known = sorted(self._read)
                hint = f"; known options: {', '.join(known)}" if known else ""
                self.problems.add(self.file, key_node, self._opt(key), f"unknown option{hint}")


def _show(value: Any) -> str:
    if isinstance(value, yaml.Node):
        return "a list" if isinstance(value, yaml.SequenceNode) else "a mapping"
    if value is None:
        return "nothing (null)"
    return repr(value)


def open_file(path: Path | str, problems: Problems, text: str | None = None, *,
              empty: str = "fill it in, or give the right file") -> Section:
    """Load a YAML file as its top-level :class:`Section` (empty, invalid section on error)."""
    node = load_node(path, problems, text, empty=empty)
    sec = Section(node, str(path), problems)
    if node is None:
        sec.valid = False
        sec._read.update(sec._items)
    return sec
