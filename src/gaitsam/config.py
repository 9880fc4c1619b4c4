"""Typed configuration: TOML files and ``--set FIELD=VALUE`` parsed by each field's declared type.

A configuration is a dataclass whose fields carry type annotations; this module turns
TOML values and command-line text into those types, and refuses anything else with
the field's name, the value and the fix.  A ``--set camera.refine=false``
is the boolean ``False``, never the (truthy) string ``'false'``; a TOML
``[imu] enabled = "no"`` is refused, not taken as true.

Types understood (``from __future__ import annotations`` is fine: annotations are
resolved with :func:`typing.get_type_hints`):

=========================  ===========================================  ==========================
annotation                 command-line text (``--set``)                TOML value
=========================  ===========================================  ==========================
``bool``                   true/false, yes/no, 1/0 (any case)           ``true`` / ``false`` only
``int``                    decimal digits, optional sign (not ``1_0``)  an integer (not a float)
``float``                  a decimal or scientific number, inf, nan     a number (not a boolean)
``str``                    the text (one pair of quotes stripped)       a string
``Path``                   the text                                     a string, relative to the
                                                                        TOML file's folder
``X | None``               ``none`` / ``null`` for None, else as X      ``"none"`` for None (when
                                                                        X is not ``str``), else X
``Literal[...]``, Enum     one of the choices                           one of the choices
``list[X]``, ``tuple``     ``[a, b]`` or ``a,b``                        an array
``np.ndarray``             a list of numbers                            an array of numbers
``dict[K, V]``, ``dict``   a TOML inline table                          a table
a dataclass                dotted keys ``section.field=value``          a table ``[section]``
=========================  ===========================================  ==========================

A bare ``list`` or ``dict`` (no element type) keeps TOML values as they are and reads
command-line text as a TOML literal (a number, ``true``/``false``, or else a string).
A field annotated ``Any`` is taken as given.

API for config sections (the estimators' and anything else's):

- :func:`load_config` ``(cls, path=None, overrides=None)``: build ``cls`` from an
  optional TOML file and overrides (TOML values or :class:`CommandLineText`), nested
  dataclass sections included; unknown keys are refused with the closest known name.
- :func:`parse_assignments` turns ``["a=1", "section.b=x"]`` into overrides of
  :class:`CommandLineText`; :func:`typed_overrides` gives the overrides as typed,
  JSON-able values (what provenance and input keys record).
- :func:`coerce` converts one value to one annotation; :func:`check_toml_value` checks
  a value read from any TOML file (a session's, a study's) the same way;
  :func:`read_toml` reads a TOML file with errors that name it.
- :func:`config_to_dict` is a config as plain JSON-able data.

Every error is a :class:`ConfigError` (a ``ValueError``) whose message names the
source (file or ``--set``), the dotted field name, the value and the fix.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import re
import tomllib
import types
import typing
from collections.abc import Iterable, Mapping
from pathlib import Path, PurePath
from typing import Any, TypeVar

import numpy as np

C = TypeVar("C")

_INT_TEXT = re.compile(r"[+-]?\d+")
_FLOAT_TEXT = re.compile(r"[+-]?(?:\d+\.?\d*(?:[eE][+-]?\d+)?|\.\d+(?:[eE][+-]?\d+)?|inf|nan)", re.IGNORECASE)
_TRUE = {"true", "yes", "1"}
_FALSE = {"false", "no", "0"}
_NONE = {"none", "null"}
_MISSING = object()


class ConfigError(ValueError):
    """A configuration value that cannot be used; the message names the source, the field and the fix."""


class CommandLineText(str):
    """Text typed on the command line: parsed by the field's type (``"false"`` → ``False``)."""


# =========================================================================== reading
def read_toml(path: str | Path, *, what: str = "config file") -> dict:
    """A TOML file as a dict; a missing, non-regular or invalid file is a :class:`ConfigError`."""
    from gaitsam.io.files import InputFileError, read_text

    path = Path(path)
    try:
        return tomllib.loads(read_text(path, what=what))
    except FileNotFoundError:
        raise ConfigError(f"{path}: {what} not found") from None
    except InputFileError as e:
        raise ConfigError(str(e)) from None
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"{path}: not valid TOML ({e}); fix the syntax at that line") from None


def parse_assignments(items: Iterable[str], *, option: str = "--set") -> dict[str, CommandLineText]:
    """``["q_theta=0.1", "online.lag_s=2"]`` → ``{"q_theta": "0.1", "online.lag_s": "2"}`` as command-line text.

    Keys may be dotted (``section.field``) for nested sections; the values are typed
    later, by :func:`load_config` / :func:`typed_overrides`, from the fields' types.
    """
    out: dict[str, CommandLineText] = {}
    for item in items:
        key, sep, value = item.partition("=")
        key = key.strip()
        if not sep or not key or not all(part.isidentifier() for part in key.split(".")):
            raise ConfigError(
                f"{option} {item!r}: expected FIELD=VALUE (or SECTION.FIELD=VALUE), e.g. {option} n_harmonics=4"
            )
        if key in out:
            raise ConfigError(f"{option} {key}: given twice ({out[key]!r} and {value.strip()!r}); keep one")
        out[key] = CommandLineText(value.strip())
    return out


def nest(values: Mapping[str, Any], *, source: str = "overrides") -> dict[str, Any]:
    """Dotted keys as nested tables: ``{"a.b": 1, "c": 2}`` → ``{"a": {"b": 1}, "c": 2}``."""
    out: dict[str, Any] = {}
    for key, value in values.items():
        parts = str(key).split(".")
        node = out
        for depth, part in enumerate(parts[:-1]):
            child = node.setdefault(part, {})
            if not isinstance(child, dict):
                raise ConfigError(f"{source}: {'.'.join(parts[: depth + 1])} is a value, not a section; drop {key}")
            node = child
        if isinstance(node.get(parts[-1]), dict) and not isinstance(value, dict):
            raise ConfigError(f"{source}: {key} is a section; set its fields as {key}.FIELD=VALUE")
        if isinstance(value, dict) and isinstance(node.get(parts[-1]), dict):
            node[parts[-1]] = merge(node[parts[-1]], value)
        else:
            node[parts[-1]] = value
    return out


def merge(base: Mapping[str, Any], update: Mapping[str, Any]) -> dict[str, Any]:
    """``update`` over ``base``, tables merged key by key."""
    out = dict(base)
    for key, value in update.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge(out[key], value)
        else:
            out[key] = value
    return out


# =========================================================================== types
def _describe(annotation: Any) -> str:
    origin = typing.get_origin(annotation)
    if annotation is bool:
        return "true or false"
    if annotation is int:
        return "a whole number"
    if annotation is float:
        return "a number"
    if annotation is str:
        return "a string"
    if isinstance(annotation, type) and issubclass(annotation, PurePath):
        return "a path"
    if annotation is np.ndarray:
        return "a list of numbers"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(annotation))
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        return "one of " + ", ".join(repr(m.value) for m in annotation)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        text = " or ".join(_describe(a) for a in args)
        return text + (" (or none)" if len(args) < len(typing.get_args(annotation)) else "")
    if origin in (list, tuple) or annotation in (list, tuple):
        args = typing.get_args(annotation)
        plural = {bool: "true/false values", int: "whole numbers", float: "numbers", str: "strings", Path: "paths"}
        return f"a list of {plural.get(args[0], 'values')}" if args and args[0] is not Ellipsis else "a list"
    if origin is dict or annotation is dict:
        return "a table"
    if dataclasses.is_dataclass(annotation):
        return f"a [{getattr(annotation, '__name__', 'section')}] table"
    return getattr(annotation, "__name__", str(annotation))


def _fail(name: str, value: Any, annotation: Any, source: str, hint: str = "") -> ConfigError:
    expected = _describe(annotation)
    if isinstance(value, CommandLineText):
        where = f"--set {name}={value}"
        return ConfigError(f"{where}: expected {expected}" + (f"; {hint}" if hint else ""))
    kind = "a string" if isinstance(value, str) else "true/false" if isinstance(value, bool) else type(value).__name__
    fix = hint or f"write {name} = <{expected}>"
    return ConfigError(f"{source}: {name} = {value!r} ({kind}): expected {expected}; {fix}")


def _strip_quotes(text: str) -> str:
    if len(text) >= 2 and text[0] == text[-1] and text[0] in "\"'":
        return text[1:-1]
    return text


def _split_list(text: str) -> list[str]:
    """``[a, "b,c", 3]`` or ``a,b`` → its items (commas inside quotes kept)."""
    body = text.strip()
    if body.startswith("[") and body.endswith("]"):
        body = body[1:-1]
    if not body.strip():
        return []
    items, current, quote = [], [], ""
    for ch in body:
        if quote:
            current.append(ch)
            if ch == quote:
                quote = ""
        elif ch in "\"'":
            quote = ch
            current.append(ch)
        elif ch == ",":
            items.append("".join(current).strip())
            current = []
        else:
            current.append(ch)
    items.append("".join(current).strip())
    return items


def _guess_text(text: str) -> Any:
    """Command-line text for an untyped slot: a TOML-style literal, else the text."""
    if _INT_TEXT.fullmatch(text):
        return int(text)
    if _FLOAT_TEXT.fullmatch(text):
        return float(text)
    if text in ("true", "false"):
        return text == "true"
    return _strip_quotes(text)


def coerce(value: Any, annotation: Any, name: str, *, source: str = "config", base: Path | None = None) -> Any:
    """``value`` (a TOML value or :class:`CommandLineText`) as type ``annotation``.

    ``name`` is the dotted field name and ``source`` the file (or ``--set``) used in
    errors; ``base`` is the folder relative paths of a TOML file are taken from.
    """
    text = value if isinstance(value, CommandLineText) else None
    origin = typing.get_origin(annotation)

    if annotation is Any or annotation is object:
        return _guess_text(text) if text is not None else value
    if origin in (types.UnionType, typing.Union):
        args = typing.get_args(annotation)
        optional = type(None) in args
        others = [a for a in args if a is not type(None)]
        if optional:
            if value is None:
                return None
            none_word = str(value).strip().lower() in _NONE if isinstance(value, str) else False
            if none_word and (text is not None or str not in others):
                return None
        for member in others:
            try:
                return coerce(value, member, name, source=source, base=base)
            except ConfigError:
                continue
        hint = "or none to leave it unset" if optional else ""
        raise _fail(name, value, annotation, source, hint)
    if origin is typing.Literal:
        choices = typing.get_args(annotation)
        for choice in choices:
            try:
                candidate = coerce(value, type(choice), name, source=source, base=base)
            except ConfigError:
                continue
            if candidate == choice:
                return choice
        raise _fail(name, value, annotation, source)
    if isinstance(annotation, type) and issubclass(annotation, enum.Enum):
        raw = _strip_quotes(text) if text is not None else value
        for member in annotation:
            if raw is member or raw == member.value or raw == member.name or str(member.value) == str(raw):
                return member
        raise _fail(name, value, annotation, source)
    if annotation is bool:
        if text is not None:
            word = text.strip().lower()
            if word in _TRUE or word in _FALSE:
                return word in _TRUE
        elif isinstance(value, bool):
            return value
        hint = "write true or false without quotes" if isinstance(value, str) else ""
        raise _fail(name, value, annotation, source, hint)
    if annotation is int:
        if text is not None:
            if _INT_TEXT.fullmatch(text.strip()):
                return int(text)
        elif isinstance(value, int) and not isinstance(value, bool):
            return value
        raise _fail(name, value, annotation, source)
    if annotation is float:
        if text is not None:
            if _FLOAT_TEXT.fullmatch(text.strip()):
                return float(text)
        elif isinstance(value, int | float) and not isinstance(value, bool):
            return float(value)
        raise _fail(name, value, annotation, source)
    if annotation is str:
        if text is not None:
            return _strip_quotes(text)
        if isinstance(value, str):
            return value
        raise _fail(name, value, annotation, source)
    if isinstance(annotation, type) and issubclass(annotation, PurePath):
        if isinstance(value, str) and "\x00" in value:
            raise _fail(name, value, annotation, source, "a path cannot hold a NUL character")
        if text is not None:
            raw = _strip_quotes(text)
            if raw:  # relative to the working directory, where the command was typed
                return annotation(Path(raw).absolute())
        elif isinstance(value, str) and value:
            path = annotation(value)
            return annotation(base / path) if base is not None and not path.is_absolute() else path
        elif isinstance(value, PurePath):
            return annotation(value)
        raise _fail(name, value, annotation, source)
    if annotation is np.ndarray:
        items = _list_items(value, name, annotation, source)
        numbers = [coerce(v, float, f"{name}[{i}]", source=source, base=base) for i, v in enumerate(items)]
        return np.asarray(numbers, dtype=float)
    if annotation in (list, tuple) or origin in (list, tuple):
        items = _list_items(value, name, annotation, source)
        args = typing.get_args(annotation)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(items) != len(args):
                raise _fail(name, value, annotation, source, f"give exactly {len(args)} values")
            element_types = list(args)
        else:
            element_types = [args[0] if args else Any] * len(items)
        out = [
            coerce(v, t, f"{name}[{i}]", source=source, base=base) for i, (v, t) in enumerate(zip(items, element_types))
        ]
        return tuple(out) if (origin is tuple or annotation is tuple) else out
    if annotation is dict or origin is dict:
        table = _table(value, name, annotation, source)
        args = typing.get_args(annotation)
        key_type, value_type = args if args else (str, Any)
        return {
            coerce(CommandLineText(k) if text is not None else k, key_type, f"{name}.{k}", source=source): coerce(
                v, value_type, f"{name}.{k}", source=source, base=base
            )
            for k, v in table.items()
        }
    if dataclasses.is_dataclass(annotation) and isinstance(annotation, type):
        table = _table(value, name, annotation, source)
        return build_config(annotation, table, source=source, base=base, prefix=f"{name}.")
    return value  # an annotation this module does not know: the dataclass checks it


def _list_items(value: Any, name: str, annotation: Any, source: str) -> list:
    if isinstance(value, CommandLineText):
        return [CommandLineText(item) for item in _split_list(value)]
    if isinstance(value, list | tuple):
        return list(value)
    if isinstance(value, np.ndarray) and value.ndim == 1:
        return value.tolist()
    raise _fail(name, value, annotation, source, f"write {name} = [..., ...]")


def _table(value: Any, name: str, annotation: Any, source: str) -> dict:
    if isinstance(value, CommandLineText):
        try:
            table = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError:
            table = None
        if not isinstance(table, dict):
            raise _fail(name, value, annotation, source, f"set its fields as {name}.FIELD=VALUE")
        return table
    if isinstance(value, Mapping):
        return dict(value)
    raise _fail(name, value, annotation, source, f"write a [{name}] table (or {name}.FIELD = value)")


def _field_types(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls)
    except Exception:  # an annotation that cannot be resolved: fall back to the raw ones
        return {f.name: f.type for f in dataclasses.fields(cls)}


def _unknown_field(cls: type, key: object, prefix: str, fields) -> str:
    """``key`` with a hint: its new place when ``cls.renamed_fields`` knows it, else the closest field."""
    renamed_fields = getattr(cls, "renamed_fields", {})
    renamed = renamed_fields.get(str(key))
    if renamed is not None:
        section, _, name = renamed.rpartition(".")
        where = f"[{prefix}{section}] {name}" if section else f"{prefix}{name}"
        return f"{prefix}{key} (renamed {prefix}{renamed}: write {where} = ... in the file, or --set {prefix}{renamed}=...)"
    close = difflib.get_close_matches(str(key), sorted(fields) + sorted(renamed_fields), n=1)
    close = [renamed_fields.get(c, c) for c in close]  # an old name's close match: its new place
    return f"{prefix}{key}" + (f" (did you mean {prefix}{close[0]}?)" if close else "")


def build_config(
    cls: type[C], values: Mapping[str, Any], *, source: str = "config", base: Path | None = None, prefix: str = ""
) -> C:
    """Instance of dataclass ``cls`` from a table of values, each coerced to its field's type.

    Unknown keys are refused (a typo must not be silently ignored), with the closest
    known field name; nested dataclass fields take tables.  The dataclass's own
    validation (``__post_init__``) then runs; its :class:`ConfigError` is prefixed
    with ``source``.
    """
    if not isinstance(values, Mapping):
        raise ConfigError(f"{source}: {prefix.rstrip('.') or 'the config'} must be a table, got {values!r}")
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}  # type: ignore[arg-type]
    unknown = sorted(set(values) - set(fields))
    if unknown:
        hints = [_unknown_field(cls, key, prefix, fields) for key in unknown]
        raise ConfigError(
            f"{source}: unknown field(s) {', '.join(hints)} for {cls.__name__}; known: {', '.join(sorted(fields))}"
        )
    hints_by_field = _field_types(cls)
    kwargs = {
        key: coerce(value, hints_by_field.get(key, Any), f"{prefix}{key}", source=source, base=base)
        for key, value in values.items()
    }
    try:
        return cls(**kwargs)
    except ConfigError as e:
        message = str(e)
        raise ConfigError(message if message.startswith(source) else f"{source}: {message}") from None
    except (TypeError, ValueError) as e:
        raise ConfigError(f"{source}: {cls.__name__}: {e}") from None


def load_config(cls: type[C], path: str | Path | None = None, overrides: Mapping[str, Any] | None = None) -> C:
    """Build config dataclass ``cls`` from an optional TOML file plus overrides.

    Parameters
    ----------
    cls : dataclass type
    path : path, optional
        A TOML file: top-level keys are fields, tables are nested sections.
    overrides : dict, optional
        Field → value, dotted keys for nested fields.  Values are TOML-like (from a
        study file or code) or :class:`CommandLineText` (from ``--set``), each parsed by
        the field's type.  Overrides win over the file.
    """
    values: dict[str, Any] = {}
    source = "config"
    base = None
    if path is not None:
        path = Path(path)
        source = str(path)
        base = path.resolve().parent
        values = read_toml(path)
    if not overrides:
        return build_config(cls, values, source=source, base=base)
    override_source = "--set" if all(isinstance(v, CommandLineText) for v in overrides.values()) else "overrides"
    nested = nest(overrides, source=override_source)
    # Typed first with their own source named in errors, then merged over the file.
    typed = _typed_tree(cls, nested, source=override_source)
    try:
        return build_config(cls, merge(values, typed), source=source, base=base)
    except ConfigError as e:
        # A value check failed: blame the file only if the file alone fails it too.
        try:
            build_config(cls, values, source=source, base=base)
        except ConfigError:
            raise e from None
        message = str(e).removeprefix(f"{source}: ")
        raise ConfigError(f"{override_source}: {message} (over {source})") from None


def _typed_tree(cls: type, values: Mapping[str, Any], *, source: str, prefix: str = "") -> dict[str, Any]:
    """Overrides converted to their fields' types, keeping the nesting (without building ``cls``)."""
    if not isinstance(values, Mapping):
        raise ConfigError(f"{source}: {prefix.rstrip('.')} must be a table")
    fields = {f.name for f in dataclasses.fields(cls) if f.init}
    types_ = _field_types(cls)
    out: dict[str, Any] = {}
    for key, value in values.items():
        if key not in fields:
            raise ConfigError(
                f"{source}: unknown field {_unknown_field(cls, key, prefix, fields)} for {cls.__name__}; "
                f"known: {', '.join(sorted(fields))}"
            )
        annotation = types_.get(key, Any)
        if dataclasses.is_dataclass(annotation) and isinstance(value, Mapping):
            out[key] = _typed_tree(annotation, value, source=source, prefix=f"{prefix}{key}.")
        else:
            out[key] = coerce(value, annotation, f"{prefix}{key}", source=source)
    return out


def typed_overrides(cls: type, overrides: Mapping[str, Any] | None, *, source: str | None = None) -> dict[str, Any]:
    """The overrides as typed, JSON-able values (nested tables for dotted keys).

    This is what provenance and input keys record: ``{"imu.enabled": CommandLineText("no")}``
    becomes ``{"imu.enabled": False}``.  Unknown fields and ill-typed values are refused.
    """
    if not overrides:
        return {}
    if source is None:
        source = "--set" if all(isinstance(v, CommandLineText) for v in overrides.values()) else "overrides"
    return to_plain(_typed_tree(cls, nest(overrides, source=source), source=source))


def check_toml_value(value: Any, annotation: Any, name: str, *, source: str, default: Any = _MISSING) -> Any:
    """A value read from a TOML file (a session's, a study's) checked and converted like a config field.

    ``value`` None means absent: ``default`` is returned when given.
    """
    if value is None and default is not _MISSING:
        return default
    return coerce(value, annotation, name, source=source)


def to_plain(obj: Any) -> Any:
    """Plain JSON-able data: arrays as lists, paths as strings, enums as values, dataclasses as dicts."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, Mapping):
        return {str(k): to_plain(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [to_plain(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if isinstance(obj, PurePath):
        return str(obj)
    if isinstance(obj, enum.Enum):
        return obj.value
    if isinstance(obj, CommandLineText):
        return str(obj)
    return obj


def config_to_dict(config: Any) -> dict:
    """A config dataclass as plain JSON-able data (typed values, nested sections as dicts)."""
    if not (dataclasses.is_dataclass(config) and not isinstance(config, type)):
        raise TypeError(f"config_to_dict needs a dataclass instance, got {type(config).__name__}")
    return to_plain(config)


# =========================================================================== checks
# What config sections validate in ``__post_init__`` (ranges, counts, choices), beyond
# the types :func:`coerce` already enforces; each message names the dotted field.
def check_positive(name: str, value: Any, *, length: int | None = None, allow_zero: bool = False) -> np.ndarray:
    """Validate a variance-like scalar or vector; return it as a float array."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number, got {value!r}") from None
    if length is not None and arr.size != length:
        raise ConfigError(f"{name} must have {length} values, got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite, got {value!r}")
    bad = arr < 0 if allow_zero else arr <= 0
    if np.any(bad):
        raise ConfigError(f"{name} must be {'non-negative' if allow_zero else 'positive'}, got {value!r}")
    return arr


def check_positive_fields(section: Any, names: tuple[str, ...], prefix: str = "", *, allow_zero: bool = False) -> None:
    """:func:`check_positive` on each named field of ``section``."""
    for name in names:
        check_positive(prefix + name, getattr(section, name), allow_zero=allow_zero)


def check_bool(name: str, value: Any) -> None:
    if not isinstance(value, bool):
        raise ConfigError(f"{name} must be true or false, got {value!r}")


def check_count(name: str, value: Any, *, minimum: int = 1) -> None:
    """An integer of at least ``minimum`` (a bool is not a count)."""
    if not isinstance(value, int) or isinstance(value, bool) or value < minimum:
        raise ConfigError(f"{name} must be an integer of at least {minimum}, got {value!r}")


def check_choice(name: str, value: Any, choices: tuple[str, ...]) -> None:
    if value not in choices:
        raise ConfigError(f"{name} must be one of {choices}, got {value!r}")


__all__ = [
    "CommandLineText",
    "ConfigError",
    "build_config",
    "check_bool",
    "check_choice",
    "check_count",
    "check_positive",
    "check_positive_fields",
    "check_toml_value",
    "coerce",
    "config_to_dict",
    "load_config",
    "merge",
    "nest",
    "parse_assignments",
    "read_toml",
    "to_plain",
    "typed_overrides",
]
