"""Loading: strict YAML (no duplicate keys, aliases or deep nesting), layering (embedded defaults <- file 1 <-
file 2 ... <- --set a.b.c=value, later wins), and errors that name the file, the dotted field and what was
expected."""

from __future__ import annotations


import re
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import yaml
from pydantic import BaseModel, ValidationError

from vvdyno_rt.config.fields import ConfigError
from vvdyno_rt.config.models import CoastdownRoadLoad, Config, PhysicalRoadLoad
from vvdyno_rt.config.plant import PlantConfig
from vvdyno_rt.config.safety import safety_violations

# --------------------------------------------------------------------------------------------------
# Loading
# --------------------------------------------------------------------------------------------------
def _deep_merge(base: dict, over: dict, origin: dict[str, str], source: str, prefix: str = "") -> dict:
    out = dict(base)
    for k, v in over.items():
        path = f"{prefix}{k}"
        same_kind = not (isinstance(v, dict) and isinstance(out.get(k), dict) and "kind" in v and v.get("kind") != out[k].get("kind", v.get("kind")))
        if isinstance(v, dict) and isinstance(out.get(k), dict) and same_kind:
            out[k] = _deep_merge(out[k], v, origin, source, path + ".")
        else:
            out[k] = v
            origin[path] = source
            if isinstance(v, dict):
                for sub in _walk(v, path + "."):
                    origin[sub] = source
    return out


def _walk(d: dict, prefix: str) -> Iterable[str]:
    for k, v in d.items():
        yield prefix + str(k)
        if isinstance(v, dict):
            yield from _walk(v, prefix + str(k) + ".")


#: a config file larger than this is refused before it is parsed (ours are a few kB)
MAX_FILE_BYTES = 256 * 1024
#: deeper YAML nesting is refused (ours is 4 levels; the composer would otherwise recurse without bound)
MAX_DEPTH = 64
#: an echoed input value is cut to this many characters
MAX_ECHO = 80
#: at most this many problems are listed (then "... and N more")
MAX_ERRORS = 20


class _StructureError(yaml.YAMLError):
    """A document the strict loader refuses (alias, nesting, duplicate key): never downgraded to a string."""

    def __init__(self, line: int | None, problem: str) -> None:
        super().__init__(problem)
        self.line, self.problem = line, problem


class _StrictLoader(yaml.SafeLoader):
    """SafeLoader that refuses aliases (config files need none, and they allow "billion laughs" expansion),
    nesting deeper than MAX_DEPTH and duplicate keys at any level."""

    def __init__(self, stream: str) -> None:
        super().__init__(stream)
        self._depth = 0

    def compose_node(self, parent, index):  # type: ignore[override]
        if self.check_event(yaml.AliasEvent):
            ev = self.peek_event()
            raise _StructureError(ev.start_mark.line + 1, f"YAML aliases (*{ev.anchor}) are not allowed in config "
                                  "files: write the value out")
        self._depth += 1
        try:
            if self._depth > MAX_DEPTH:
                ev = self.peek_event()
                raise _StructureError(ev.start_mark.line + 1, f"nesting deeper than {MAX_DEPTH} levels")
            return super().compose_node(parent, index)
        finally:
            self._depth -= 1


# YAML 1.1 (PyYAML) reads `1e300` and `1e-5` (no dot) as strings; strict numbers would then refuse them as
# text, so the strict loader reads them as floats, as YAML 1.2 does
_StrictLoader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"),
)


def _check_duplicates(node: yaml.Node, path: str) -> None:
    if isinstance(node, yaml.MappingNode):
        seen: dict[tuple[str, str], int] = {}
        for k, v in node.value:
            if not isinstance(k, yaml.ScalarNode):
                raise _StructureError(k.start_mark.line + 1, f"{path or '(top level)'}: mapping keys must be plain scalars")
            key = (k.tag, k.value)
            dotted = f"{path}.{k.value}" if path else str(k.value)
            if key in seen:
                raise _StructureError(k.start_mark.line + 1, f"duplicate key {short_value(dotted)} (first at line {seen[key]})")
            seen[key] = k.start_mark.line + 1
            _check_duplicates(v, dotted)
    elif isinstance(node, yaml.SequenceNode):
        for i, v in enumerate(node.value):
            _check_duplicates(v, f"{path}[{i}]")


def _strict_yaml(text: str) -> Any:
    """Parse one YAML document strictly (see _StrictLoader); None for an empty document."""
    loader = _StrictLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        _check_duplicates(node, "")
        return loader.construct_document(node)
    finally:
        loader.dispose()


def short_value(v: Any, n: int = MAX_ECHO) -> str:
    """v as a short, printable string (control characters escaped, cut to n characters)."""
    s = v if isinstance(v, str) else repr(v)
    s = s[: n + 1]
    if not s.isprintable():
        s = "".join(c if c.isprintable() else repr(c)[1:-1] for c in s)
    return s if len(s) <= n else s[: n - 3] + "..."


def _read_yaml(path: Path) -> dict:
    try:
        with path.open("rb") as fh:
            data = fh.read(MAX_FILE_BYTES + 1)
    except OSError as e:
        raise ConfigError(f"{path}: cannot read config file: {e.strerror or e}") from None
    return _document(data, str(path))


def stored_document(text: str | bytes, where: str) -> dict:
    """A configuration stored in a run database (meta config_yaml / plant_yaml), parsed as strictly as a config
    file (size, UTF-8, no aliases, nesting, duplicate keys, a mapping of sections); a ConfigError names `where`."""
    if not isinstance(text, (str, bytes)):
        raise ConfigError(f"{where}: expected the stored YAML text, got {type(text).__name__}")
    return _document(text.encode("utf-8", "surrogatepass") if isinstance(text, str) else text, where)


def load_stored(model: type[BaseModel], text: str | bytes, where: str) -> BaseModel:
    """`model` from a stored configuration (stored_document), validated as a config file is."""
    return load(model, base=stored_document(text, where), base_source=where)


def _document(data: bytes, path: str) -> dict:
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(f"{path}: config file larger than {MAX_FILE_BYTES // 1024} KiB")
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{path}: not UTF-8 text (byte 0x{data[e.start]:02x} at offset {e.start})") from None
    try:
        doc = _strict_yaml(text)
    except _StructureError as e:
        raise ConfigError(f"{path}:{e.line}: {e.problem}") from None
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{path}:{mark.line + 1}:{mark.column + 1}" if mark else str(path)
        problem = getattr(e, "problem", None) or getattr(e, "reason", None) or str(e)
        raise ConfigError(f"{where}: invalid YAML: {short_value(problem, 200)}") from None
    if doc is None:
        raise ConfigError(f"empty config file: {path} (expected a mapping of sections)")
    if not isinstance(doc, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top level, got {type(doc).__name__}")
    if not doc:
        raise ConfigError(f"empty config file: {path} (expected a mapping of sections, got {{}})")
    bad = [k for k in doc if not isinstance(k, str)]
    if bad:
        raise ConfigError(f"{path}: section names must be strings, got {short_value(bad[0])}")
    return doc


def parse_set(item: str, label: str = "") -> tuple[list[str], Any]:
    """``a.b.c=value`` -> (["a", "b", "c"], value); the value is a YAML scalar/flow (strict loader), a plain
    string when it is not valid YAML. ``label`` is how errors name it (default ``--set ITEM``)."""
    label = label or f"--set {item}"
    if "=" not in item:
        raise ConfigError(f"{short_value(label)}: expected dotted.path=value")
    key, raw = item.split("=", 1)
    key = key.strip()
    if not key or any(not p for p in key.split(".")):
        raise ConfigError(f"{short_value(label)}: expected dotted.path=value")
    if len(raw) > MAX_FILE_BYTES:
        raise ConfigError(f"{short_value(label)}: value longer than {MAX_FILE_BYTES // 1024} KiB")
    try:
        value = _strict_yaml(raw) if raw.strip() else ""
    except _StructureError as e:
        raise ConfigError(f"{short_value(label)}: {e.problem}") from None
    except yaml.YAMLError:
        value = raw
    return key.split("."), value


def _fmt_loc(loc: Sequence[Any]) -> str:
    parts: list[str] = []
    for p in loc:
        if isinstance(p, int):
            parts.append(f"[{p}]")
        elif p in ("physical", "coastdown") and parts and parts[-1].endswith("road_load"):
            continue  # discriminated-union tag pydantic inserts in the location
        else:
            parts.append(("." if parts else "") + str(p))
    return "".join(parts)


#: paths whose safety check also depends on other fields (their sources are named too)
RELATED = {"supervisor.e2e_error_limit": ("supervisor.e2e_window_s", "loop.rate_hz"),
           "can.e2e": ("supervisor.unsafe_acknowledge",), "can.e2e_exempt": ("supervisor.unsafe_acknowledge",),
           "can.control_auth": ("supervisor.unsafe_acknowledge",)}


def _source_of(path: str, origin: dict[str, str], related: Sequence[str] = ()) -> str:
    """Where the value at ``path`` came from: the file or --set that set it (or a parent of it); for an error
    about a whole section (a cross-field check), the sources of what was set below it."""
    if related:
        srcs = [s for s in dict.fromkeys(_source_of(q, origin) for q in (path, *related)) if s != "embedded defaults"]
        return short_value(", ".join(srcs), 200) if srcs else "embedded defaults"
    path = re.sub(r"(\[\d+\])+$", "", path)  # a list element: who set the list
    probe = path
    while probe:
        if probe in origin:
            return origin[probe]
        probe = probe.rpartition(".")[0]
    below = list(dict.fromkeys(src for p, src in origin.items() if p.startswith(path + ".") or path == "(top level)"))
    if below:
        return short_value(", ".join(below), 200)
    return "embedded defaults"


_BOUND_ERRORS = {"greater_than": "gt", "greater_than_equal": "ge", "less_than": "lt", "less_than_equal": "le"}


def _range_text(model: type[BaseModel], loc: Sequence[Any], ctx: dict) -> str:
    """'expected 10 ≤ value ≤ 100000' from the field's declared range (or just the violated bound)."""
    b: dict[str, Any] = {}
    fi = _field_at(model, loc)
    if fi is not None:
        for m in _constraints(fi):
            for k in ("gt", "ge", "lt", "le"):
                if getattr(m, k, None) is not None:
                    b[k] = getattr(m, k)
    if not b:
        b = {k: v for k, v in ctx.items() if k in ("gt", "ge", "lt", "le")}
    lo = f"{b['ge']:g} ≤ " if "ge" in b else (f"{b['gt']:g} < " if "gt" in b else "")
    hi = f" ≤ {b['le']:g}" if "le" in b else (f" < {b['lt']:g}" if "lt" in b else "")
    return f"expected {lo}value{hi}" if lo and hi else ("expected " + (f"{lo}value" if lo else f"value{hi}"))


def _constraints(fi: Any) -> list[Any]:
    out = list(getattr(fi, "metadata", []) or [])
    ann = getattr(fi, "annotation", None)
    for a in getattr(ann, "__args__", ()) or ():
        for m in getattr(a, "__metadata__", ()) or ():
            out.extend(getattr(m, "metadata", []) or [])
    return out


def _field_at(model: type[BaseModel], loc: Sequence[Any]) -> Any:
    if not loc or isinstance(loc[-1], int):
        return None
    cur: Any = model
    for p in loc[:-1]:
        if isinstance(p, int) or cur is None:
            return None
        if p in ("physical", "coastdown"):
            cur = PhysicalRoadLoad if p == "physical" else CoastdownRoadLoad
            continue
        fields = getattr(cur, "model_fields", None)
        if not fields or p not in fields:
            return None
        cur = _model_in(fields[p].annotation)
    fields = getattr(cur, "model_fields", None) or {}
    return fields.get(loc[-1])


def _expected(err: dict, model: type[BaseModel], loc: Sequence[Any]) -> str:
    typ = err.get("type", "")
    if typ == "extra_forbidden":
        fields = _fields_at(model, loc[:-1])
        return "unknown key" + (f" (expected one of: {', '.join(fields)})" if fields else "")
    msg = err.get("msg", "invalid value")
    if typ in _BOUND_ERRORS:
        msg = f"{msg} ({_range_text(model, loc, err.get('ctx') or {})})"
    if "input" in err and typ not in ("missing",):
        inp = err["input"]
        shown = short_value(f"{inp:g}" if isinstance(inp, float) else repr(inp))
        return f"{msg}; got {shown}"
    return msg


def _fields_at(model: type[BaseModel], loc: Sequence[Any]) -> list[str]:
    cur: Any = model
    for p in loc:
        if isinstance(p, int) or cur is None:
            return []
        if p in ("physical", "coastdown"):
            cur = PhysicalRoadLoad if p == "physical" else CoastdownRoadLoad
            continue
        fields = getattr(cur, "model_fields", None)
        if not fields or p not in fields:
            return []
        ann = fields[p].annotation
        cur = _model_in(ann)
    fields = getattr(cur, "model_fields", None)
    return sorted(fields) if fields else []


def _model_in(ann: Any) -> Any:
    if isinstance(ann, type) and issubclass(ann, BaseModel):
        return ann
    for a in getattr(ann, "__args__", ()) or ():
        m = _model_in(a)
        if m is not None:
            return m
    return None


#: where a config file names a DBC: a relative path there is relative to the file (a device profile and its DBC
#: travel together: config/devices/); on the command line (--set) it is relative to the working directory
_DBC_KEYS = (("can", "dbc"), ("can", "signals", "speed", "dbc"), ("can", "signals", "torque", "dbc"),
             ("can", "drive", "command", "dbc"), ("can", "drive", "status", "dbc"))


def _file_relative_dbcs(doc: dict, path: Path) -> dict:
    for keys in _DBC_KEYS:
        cur = doc
        for k in keys[:-1]:
            cur = cur.get(k) if isinstance(cur, dict) else None
        if isinstance(cur, dict) and isinstance(cur.get(keys[-1]), str) and cur[keys[-1]]:
            v = Path(cur[keys[-1]])
            if not v.is_absolute():
                cur[keys[-1]] = str((path.parent / v).resolve())
    return doc


def load(
    model: type[BaseModel],
    files: Sequence[str | Path] = (),
    sets: Sequence[str] = (),
    base: dict | None = None,
    *,
    set_prefix: str = "",
    check_codec: bool = False,
    base_source: str = "",
) -> BaseModel:
    """Embedded defaults <- each file in order <- each --set; validate; raise ConfigError on any problem.

    ``set_prefix``: how the --set items were given (``plant.`` for the plant config), for the messages.
    ``base_source``: where ``base`` came from (a stored config's meta key), for the messages.
    ``check_codec``: also build the CAN codec (DBC file, signal map, E2E exemptions) so a bad catalogue is a
    ConfigError now, not a traceback once the bus is open."""
    origin: dict[str, str] = {}
    # start from the embedded defaults as a document, so a partial override of a tagged union
    # (`--set vehicle.road_load.crr=0`) keeps its `kind`
    doc: dict = _deep_merge(model().model_dump(mode="json"), dict(base or {}), origin if base_source else {},
                            base_source)
    for f in files:
        p = Path(f)
        doc = _deep_merge(doc, _file_relative_dbcs(_read_yaml(p), p), origin, str(p))
    for item in sets:
        label = short_value(f"--set {set_prefix}{item}", MAX_ECHO + 6)
        keys, value = parse_set(item, label)
        if len(keys) > MAX_DEPTH:
            raise ConfigError(f"{label}: path deeper than {MAX_DEPTH} levels")
        over: dict = {}
        cur = over
        for k in keys[:-1]:
            cur = cur.setdefault(k, {})
        cur[keys[-1]] = value
        doc = _deep_merge(doc, over, origin, label)

    def fail(problems: list[tuple[str, str]]) -> ConfigError:
        lines = [f"{_source_of(path, origin, RELATED.get(path, ()))}: {path}: {what}" for path, what in problems[:MAX_ERRORS]]
        if len(problems) > MAX_ERRORS:
            lines.append(f"... and {len(problems) - MAX_ERRORS} more")
        return ConfigError("invalid configuration:\n  " + "\n  ".join(lines))

    try:
        cfg = model.model_validate(doc, context={"defer_safety": True})
    except ValidationError as e:
        problems = []
        for err in e.errors():
            loc = err.get("loc", ())
            problems.append((_fmt_loc(loc) or "(top level)", _expected(err, model, loc)))
        raise fail(problems) from None
    if isinstance(cfg, Config):
        bad = safety_violations(cfg)
        if bad:
            raise fail(bad)
        if check_codec:
            problem = codec_problem(cfg)
            if problem:
                raise fail([problem])
    return cfg


def codec_problem(cfg: Config) -> tuple[str, str] | None:
    """(dotted path, message) when the CAN codec cannot be built from cfg.can (DBC missing, not a DBC, an
    unknown message or signal in can.signals, an unknown can.e2e_exempt / can.data_ids entry), else None."""
    import re

    from vvdyno_rt.bus.codec import Codec

    try:
        Codec(cfg.can)
    except (ValueError, OSError, KeyError) as e:
        msg = str(e)
        m = re.search(r"\bcan\.(signals\.(speed|torque)|e2e_exempt|data_ids)\b", msg)
        if m and m.group(1).startswith("signals."):
            field = "dbc" if "cannot load DBC" in msg else ("signal" if ": signal " in msg else "message")
            path = f"can.{m.group(1)}.{field}"
        elif m:
            path = "can.data_ids" if any(repr(n) in msg for n in cfg.can.data_ids) else "can.e2e_exempt"
        elif "cannot load DBC" in msg and cfg.can.dbc is None:
            for sub in ("speed", "torque"):
                if getattr(cfg.can.signals, sub).dbc is not None and str(getattr(cfg.can.signals, sub).dbc) in msg:
                    path = f"can.signals.{sub}.dbc"
                    break
            else:
                path = "can.dbc"
        else:
            path = "can.dbc"
        first = msg.strip().splitlines()[0] if msg.strip() else type(e).__name__
        return path, short_value(first, 300)
    return None


def load_config(files: Sequence[str | Path] = (), sets: Sequence[str] = (), *, check_codec: bool = False) -> Config:
    return load(Config, files, sets, check_codec=check_codec)  # type: ignore[return-value]


def load_plant(files: Sequence[str | Path] = (), sets: Sequence[str] = (), *, set_prefix: str = "") -> PlantConfig:
    return load(PlantConfig, files, sets, set_prefix=set_prefix)  # type: ignore[return-value]


def dump_yaml(cfg: BaseModel) -> str:
    return yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False)
