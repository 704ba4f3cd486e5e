"""Reading YAML config files so that every mistake can be reported as FILE:LINE: key: what.

Files are parsed with PyYAML's safe loader (a config never runs code); mappings and
sequences remember the line of each of their entries. `Section` walks the result the
way a schema would: each accessor names the key it reads, checks its type and range,
and raises `ConfigError` with the file, the line and the dotted key path. Unknown keys
are reported with a close-match suggestion when `Section.done()` is called.
"""

from __future__ import annotations

import difflib
import math
import os
import stat
from pathlib import Path
from typing import Any, Callable, Iterator

import yaml

from orthoglide.config.limits import MAX_FILE_BYTES, MAX_MAGNITUDE


class ConfigError(Exception):
    """A user mistake in a config file: printed as one line, exit status 2."""

    def __init__(self, file: str | Path, line: int | None, key: str, message: str):
        self.file = str(file)
        self.line = line
        self.key = key
        self.message = message
        super().__init__(str(self))

    def __str__(self) -> str:
        where = self.file if self.line is None else f"{self.file}:{self.line}"
        return f"{where}: {self.key}: {self.message}" if self.key else f"{where}: {self.message}"


class _Map(dict):
    """A YAML mapping that knows the line (1-based) of each key."""

    line: int = 0
    lines: dict


class _Seq(list):
    """A YAML sequence that knows the line (1-based) of each item."""

    line: int = 0
    lines: list


class _LineLoader(yaml.SafeLoader):
    """The safe loader, building `_Map` and `_Seq` with line numbers."""


def _construct_map(loader: _LineLoader, node: yaml.MappingNode) -> _Map:
    loader.flatten_mapping(node)
    result = _Map()
    result.line = node.start_mark.line + 1
    result.lines = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=True)
        if not isinstance(key, (str, int, float, bool)) or key is None:
            raise yaml.MarkedYAMLError("while reading a mapping", node.start_mark,
                                       "found an unhashable or empty key", key_node.start_mark)
        if key in result:
            raise yaml.MarkedYAMLError("while reading a mapping", node.start_mark,
                                       f"found duplicate key {key!r}", key_node.start_mark)
        result[key] = loader.construct_object(value_node, deep=True)
        result.lines[key] = key_node.start_mark.line + 1
    return result


def _construct_seq(loader: _LineLoader, node: yaml.SequenceNode) -> _Seq:
    result = _Seq(loader.construct_object(child, deep=True) for child in node.value)
    result.line = node.start_mark.line + 1
    result.lines = [child.start_mark.line + 1 for child in node.value]
    return result


_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_map)
_LineLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_SEQUENCE_TAG, _construct_seq)


def parse_yaml(text: str, file: str | Path) -> Any:
    """Parse YAML text safely; syntax errors become a `ConfigError` with their line."""
    try:
        return yaml.load(text, Loader=_LineLoader)  # noqa: S506 - _LineLoader is a SafeLoader
    except yaml.MarkedYAMLError as exc:
        mark = exc.problem_mark or exc.context_mark
        line = mark.line + 1 if mark is not None else None
        raise ConfigError(file, line, "", f"not valid YAML: {exc.problem or exc.context}") from None
    except yaml.YAMLError as exc:
        raise ConfigError(file, None, "", f"not valid YAML: {exc}") from None
    except ValueError:               # an integer of more digits than Python converts
        raise ConfigError(file, None, "", "not valid YAML: an integer of more digits than Python reads "
                          "(sys.get_int_max_str_digits())") from None


def read_text(path: str | Path, display: str | Path | None = None) -> str:
    """Read a config file, turning every OS error into one clear line.

    Only a regular file is read (a FIFO would block, a device never end), and at most
    `MAX_FILE_BYTES` of it; a UTF-8 byte-order mark is dropped.
    """
    shown = display if display is not None else path
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK)
    except FileNotFoundError:
        raise ConfigError(shown, None, "", "file not found") from None
    except OSError as exc:
        raise ConfigError(shown, None, "", f"cannot be read: {exc.strerror}") from None
    mode = os.fstat(fd).st_mode
    if not stat.S_ISREG(mode):
        os.close(fd)
        raise ConfigError(shown, None, "", "is a directory, not a file" if stat.S_ISDIR(mode)
                          else "is not a regular file (a pipe or a device?)")
    with os.fdopen(fd, "rb") as f:
        try:
            data = f.read(MAX_FILE_BYTES + 1)
        except OSError as exc:
            raise ConfigError(shown, None, "", f"cannot be read: {exc.strerror}") from None
    if len(data) > MAX_FILE_BYTES:
        raise ConfigError(shown, None, "", f"is larger than {MAX_FILE_BYTES // 2**20} MiB "
                          "(MAX_FILE_BYTES, see the README's limits on input)")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError:
        raise ConfigError(shown, None, "", "not a UTF-8 text file") from None


def load_section(path: str | Path) -> "Section":
    """Load a YAML file whose top level must be a mapping."""
    data = parse_yaml(read_text(path), path)
    if not isinstance(data, dict):
        raise ConfigError(path, getattr(data, "line", 1) or 1, "",
                          "must be a mapping of keys to values at the top level")
    return Section(data, path, "")


_MISSING = object()


def _finite(value: int | float) -> float | None:
    """The number as a float, or None if it is not finite or beyond `MAX_MAGNITUDE`
    (a 400-digit integer included: Python's float() would raise OverflowError)."""
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:
        return None
    number = float(value)
    return number if math.isfinite(number) and abs(number) <= MAX_MAGNITUDE else None


def _type_name(value: Any) -> str:
    if value is None:
        return "nothing"
    if isinstance(value, bool):
        return f"a boolean ({value})"
    if isinstance(value, int) and abs(value) > MAX_MAGNITUDE:
        return f"a number of {len(str(abs(value)))} digits"
    if isinstance(value, (int, float)):
        return f"a number ({value})"
    if isinstance(value, str):
        return f"a string ({value!r})"
    if isinstance(value, list):
        return "a list"
    if isinstance(value, dict):
        return "a mapping"
    return type(value).__name__


class Section:
    """One mapping of a config file, read key by key with checks and line-precise errors."""

    def __init__(self, data: dict, file: str | Path, path: str, line: int | None = None):
        self.data = data
        self.file = str(file)
        self.path = path
        self.line = line if line is not None else getattr(data, "line", None)
        self._read: set = set()

    # -- where things are -------------------------------------------------------------
    def key_path(self, key: str | int) -> str:
        if isinstance(key, int):
            return f"{self.path}[{key}]"
        return f"{self.path}.{key}" if self.path else str(key)

    def line_of(self, key: str) -> int | None:
        lines = getattr(self.data, "lines", {})
        return lines.get(key, self.line)

    def error(self, key: str, message: str) -> ConfigError:
        """An error about `key` of this section (the key need not exist)."""
        return ConfigError(self.file, self.line_of(key), self.key_path(key), message)

    def here_error(self, message: str) -> ConfigError:
        """An error about this section as a whole."""
        return ConfigError(self.file, self.line, self.path, message)

    def __contains__(self, key: str) -> bool:
        return key in self.data

    # -- raw access ---------------------------------------------------------------------
    def raw(self, key: str, default: Any = _MISSING) -> Any:
        self._read.add(key)
        if key not in self.data or self.data[key] is None:
            if default is _MISSING:
                unread = [str(k) for k in self.data if k not in self._read]
                misspelt = difflib.get_close_matches(key, unread, n=1)
                if misspelt and misspelt[0] != key:
                    raise self.error(misspelt[0], f"unknown key (did you mean '{key}'?)")
                raise ConfigError(self.file, self.line_of(key), self.key_path(key), "missing key")
            return default
        return self.data[key]

    # -- typed accessors ----------------------------------------------------------------
    def number(self, key: str, default: Any = _MISSING, *, min: float | None = None,
               max: float | None = None, above: float | None = None, unit: str = "") -> float:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        return self._check_number(key, value, min=min, max=max, above=above, unit=unit)

    def _check_number(self, key: str | int, value: Any, *, min=None, max=None, above=None,
                      unit: str = "") -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise self.error(key, f"must be a number, got {_type_name(value)}")
        number = _finite(value)
        if number is None:
            raise self.error(key, f"must be a finite number within +-{MAX_MAGNITUDE:g}, got {_type_name(value)}")
        value = number
        suffix = f" {unit}" if unit else ""
        if above is not None and not value > above:
            raise self.error(key, f"must be > {above:g}{suffix}, got {value:g}")
        if min is not None and value < min:
            raise self.error(key, f"must be >= {min:g}{suffix}, got {value:g}")
        if max is not None and value > max:
            raise self.error(key, f"must be <= {max:g}{suffix}, got {value:g}")
        return value

    def integer(self, key: str, default: Any = _MISSING, *, min: int | None = None,
                max: int | None = None) -> int:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.error(key, f"must be a whole number, got {_type_name(value)}")
        if min is not None and value < min or max is not None and value > max:
            shown = value if abs(value) <= MAX_MAGNITUDE else _type_name(value)
            raise self.error(key, f"must be >= {min}, got {shown}" if min is not None and value < min
                             else f"must be <= {max}, got {shown}")
        return value

    def string(self, key: str, default: Any = _MISSING, *, choices: tuple[str, ...] | None = None) -> str:
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, str):
            raise self.error(key, f"must be a string, got {_type_name(value)}")
        if choices is not None and value not in choices:
            close = difflib.get_close_matches(value, choices, n=1)
            hint = f" (did you mean '{close[0]}'?)" if close else ""
            raise self.error(key, f"must be one of {', '.join(choices)}; got '{value}'{hint}")
        return value

    def boolean(self, key: str, default: Any = _MISSING) -> bool:
        value = self.raw(key, default)
        if not isinstance(value, bool):
            raise self.error(key, f"must be true or false, got {_type_name(value)}")
        return value

    def vector(self, key: str, length: int, default: Any = _MISSING, *,
               check: Callable[[int, float], str | None] | None = None) -> tuple[float, ...]:
        """A list of `length` numbers; `check(i, v)` may return a message for a bad item."""
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return value
        if not isinstance(value, list) or len(value) != length:
            raise self.error(key, f"must be a list of {length} numbers, got {_type_name(value)}"
                             + (f" of {len(value)}" if isinstance(value, list) else ""))
        numbers = []
        for i, item in enumerate(value):
            number = None if isinstance(item, bool) or not isinstance(item, (int, float)) else _finite(item)
            if number is None:
                raise self.error(key, f"item {i + 1} must be a finite number within +-{MAX_MAGNITUDE:g}, "
                                 f"got {_type_name(item)}")
            if check is not None and (message := check(i, number)):
                raise self.error(key, message)
            numbers.append(number)
        return tuple(numbers)

    def section(self, key: str, default: Any = _MISSING) -> "Section":
        value = self.raw(key, default)
        if value is default and default is not _MISSING:
            return Section(_Map(), self.file, self.key_path(key), self.line_of(key)) if default is None else value
        if not isinstance(value, dict):
            raise self.error(key, f"must be a mapping of keys to values, got {_type_name(value)}")
        return Section(value, self.file, self.key_path(key), self.line_of(key))

    def sequence(self, key: str) -> Iterator[tuple[int, Any, int | None]]:
        """Yield (index, item, line) of a non-empty list."""
        value = self.raw(key)
        if not isinstance(value, list):
            raise self.error(key, f"must be a list, got {_type_name(value)}")
        if not value:
            raise self.error(key, "must not be empty")
        lines = getattr(value, "lines", [self.line_of(key)] * len(value))
        for i, item in enumerate(value):
            yield i, item, lines[i]

    # -- closing --------------------------------------------------------------------------
    def done(self) -> None:
        """Refuse keys that no accessor read, suggesting the closest known key."""
        known = self._read
        for key in self.data:
            if key not in known:
                close = difflib.get_close_matches(str(key), [str(k) for k in known], n=1)
                hint = f" (did you mean '{close[0]}'?)" if close else ""
                raise self.error(str(key), f"unknown key{hint}")

    def expect_keys(self, *keys: str) -> None:
        """Declare the keys this section may have (for `done`) without reading them."""
        self._read.update(keys)
