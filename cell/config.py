"""Typed configuration: YAML files under ``config/`` loaded into frozen dataclasses.

Every tunable number of the cell lives in a YAML file; the dataclasses below give the types and
the loader rejects unknown keys, so a typo in a YAML file is an error rather than a silent default.
Subsystems define their own dataclasses and load them with :func:`load_dataclass`, the one typed
loader; :func:`cell.configs.load_all` loads the whole set a cell configuration names.

Rules, implemented here once:

- **Explicit paths.** A loader reads the file it is given; there is no search path and no
  default file name (the one default the CLI offers is :data:`CELL_YAML`).
- **Relative paths resolve against the file that names them.** A field typed
  :class:`ConfigPath` holding a relative name is resolved against the directory of the YAML
  file the value was written in (``""`` stays ``""``: "none"). A mapping built in code
  (:func:`from_dict` without ``origins``) resolves against the current directory, like a
  command-line argument.
- **One key per fact.** A value one file owns and another subsystem needs is passed in by the
  caller (``given=``), never written twice; a file that sets a given key is an error.
- **Variants extend a base.** A file whose top level holds ``extends: OTHER.yaml`` is ``OTHER``
  with the mappings of this file merged over it (mappings merge key by key, any other value
  replaces), so a variant (``docker/cell.docker.yaml``) holds only what differs.
"""

from __future__ import annotations

import dataclasses
import os
import types
import typing
from pathlib import Path
from typing import Annotated, Any, TypeVar

import yaml

from .errors import ConfigError

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
#: The repository's cell configuration: the default of the CLI's ``--config``, and what benches and
#: tests load (``cell.configs.load_all(CELL_YAML)``). It names every other file it uses.
CELL_YAML = CONFIG_DIR / "cell.yaml"

T = TypeVar("T")


#: Marker of a path field (``Annotated[str, PATH]``). ``drivers/`` depends on nothing in ``cell``,
#: so its dataclasses write ``Annotated[str, "path"]`` themselves.
PATH = "path"
#: A file or folder named in a YAML file, resolved when loaded (see the module rules): the loaded
#: value is an absolute path string, or ``""`` when the YAML holds ``""``.
ConfigPath = Annotated[str, PATH]


_SAFE_LOADER = getattr(yaml, "CSafeLoader", yaml.SafeLoader)


def read_yaml(path: str | Path) -> dict:
    """Read one YAML mapping from ``path`` (relative to the current directory), as written."""
    p = Path(path)
    try:
        with open(p, encoding="utf-8") as f:
            # libyaml's parser when present (the same safe constructor, ~10x faster: a service
            # start reads some twenty files)
            data = yaml.load(f, Loader=_SAFE_LOADER)
    except FileNotFoundError as e:
        raise ConfigError(f"config file not found: {p}") from e
    except yaml.YAMLError as e:
        raise ConfigError(f"config file {p} is not valid YAML: {e}") from e
    if not isinstance(data, dict):
        raise ConfigError(f"config file {p} must hold a mapping at the top level")
    return data


def _merge(base: dict, over: dict, over_dir: Path, origins: dict[str, Path], prefix: str = "") -> dict:
    """``over`` merged into ``base``; ``origins`` records ``over_dir`` for each key ``over`` sets."""
    out = dict(base)
    for k, v in over.items():
        key = f"{prefix}{k}"
        if isinstance(v, dict) and isinstance(base.get(k), dict):
            out[k] = _merge(base[k], v, over_dir, origins, key + ".")
        else:
            out[k] = v
            for o in [o for o in origins if o.startswith(key + ".")]:
                del origins[o]
            origins[key] = over_dir
    return out


def read_config(path: str | Path, _seen: frozenset = frozenset()) -> tuple[dict, dict[str, Path]]:
    """Read a YAML config file, following ``extends``.

    Returns
    -------
    data : dict
        The merged mapping (without ``extends``).
    origins : dict of str to Path
        Dotted key (``hardware.objects_dir``) -> directory of the file that set it; a key not
        listed belongs to its nearest listed parent, finally to ``""`` (the base file).
    """
    p = Path(os.path.normpath(Path(path).absolute()))
    if p in _seen:
        raise ConfigError(f"{p}: extends loops back to this file")
    data = read_yaml(p)
    ext = data.pop("extends", None)
    if ext is None:
        return data, {"": p.parent}
    if not isinstance(ext, str) or not ext:
        raise ConfigError(f"{p}: extends must name a YAML file")
    base, origins = read_config(p.parent / ext, _seen | {p})
    return _merge(base, data, p.parent, origins), origins


def _origin_dir(origins: dict[str, Path] | None, where: str) -> Path:
    if origins is None:
        return Path.cwd()
    key = where.split("[", 1)[0]
    while True:
        if key in origins:
            return origins[key]
        if "." not in key:
            return origins.get(key, origins[""])
        key = key.rsplit(".", 1)[0]


def _convert(tp: Any, value: Any, where: str, origins: dict[str, Path] | None = None) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if origin is Annotated:
        if PATH not in tp.__metadata__:
            return _convert(args[0], value, where, origins)
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a path string, got {value!r}")
        if not value or Path(value).is_absolute():
            return value
        return os.path.normpath(_origin_dir(origins, where) / value)
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping for {tp.__name__}")
        return from_dict(tp, value, where, origins)
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        non_none = [a for a in args if a is not type(None)]
        last: Exception | None = None
        for a in non_none:
            try:
                return _convert(a, value, where, origins)
            except ConfigError as e:
                last = e
        raise ConfigError(f"{where}: {last}")
    if origin in (tuple,):
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: expected a list")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{where}[{i}]", origins) for i, v in enumerate(value))
        if len(args) != len(value):
            raise ConfigError(f"{where}: expected {len(args)} items, got {len(value)}")
        return tuple(_convert(a, v, f"{where}[{i}]", origins) for i, (a, v) in enumerate(zip(args, value)))
    if origin in (list,):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list")
        return [_convert(args[0], v, f"{where}[{i}]", origins) for i, v in enumerate(value)]
    if origin in (dict,):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping")
        return {k: _convert(args[1], v, f"{where}.{k}", origins) for k, v in value.items()}
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: expected a number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true/false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {value!r}")
        return value
    if tp is Any:
        return value
    raise ConfigError(f"{where}: unsupported config type {tp!r}")


def from_dict(cls: type[T], data: dict, where: str = "", origins: dict[str, Path] | None = None) -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and missing required keys are errors.

    ``origins`` (from :func:`read_config`) gives the directory each key's relative
    :class:`ConfigPath` values resolve against; without it they resolve against the current
    directory.
    """
    hints = typing.get_type_hints(cls, include_extras=True)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    unknown = set(data) - set(fields)
    if unknown:
        raise ConfigError(f"{where or cls.__name__}: unknown keys {sorted(unknown)}")
    kwargs = {}
    for name, f in fields.items():
        if name in data:
            kwargs[name] = _convert(hints[name], data[name], f"{where}.{name}" if where else name, origins)
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where or cls.__name__}: missing key '{name}'")
    return cls(**kwargs)


def load_dataclass(cls: type[T], path: str | Path, section: str | None = None,
                   given: dict[str, Any] | None = None) -> T:
    """Load ``cls`` from YAML file ``path`` (optionally one top-level ``section`` of it).

    Parameters
    ----------
    cls : dataclass type
        The typed form; unknown keys, missing keys and wrong types are :class:`ConfigError`.
    path : str or Path
        The YAML file (relative to the current directory); ``extends`` is followed.
    section : str, optional
        Load only this top-level mapping of the file.
    given : dict, optional
        Values this file does not own, by dotted key within ``cls`` (``{"dt": 0.008}``,
        ``{"j519_sim.cycle_ms": 8.0}``): the caller passes them from the file that owns the
        fact. The file setting one of them is an error (the fact would be defined twice).
    """
    data, origins = read_config(path)
    if section is not None:
        if section not in data:
            raise ConfigError(f"{path}: missing section '{section}'")
        data = data[section]
        if not isinstance(data, dict):
            raise ConfigError(f"{path}: section '{section}' must be a mapping")
    for key, value in (given or {}).items():
        data = _give(data, key.split("."), value, f"{path}{':' + section if section else ''}")
    return from_dict(cls, data, section or "", origins)


def _give(data: dict, keys: list[str], value: Any, where: str) -> dict:
    """Copy of ``data`` with ``value`` at the dotted ``keys``; the file must not set it itself."""
    out = dict(data)
    head = keys[0]
    if len(keys) == 1:
        if head in out:
            raise ConfigError(f"{where}: key '{head}' is owned by another file and passed in; remove it here")
        out[head] = value
        return out
    sub = out.get(head)
    if not isinstance(sub, dict):
        raise ConfigError(f"{where}: missing section '{head}'")
    out[head] = _give(sub, keys[1:], value, f"{where}.{head}")
    return out
