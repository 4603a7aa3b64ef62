"""The one typed loader (cell/config.py): explicit paths, paths relative to the file naming them,
``extends`` variants, facts passed in with ``given`` (issue 15)."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from pathlib import Path

import pytest
import yaml

from cell.config import CELL_YAML, CONFIG_DIR, ConfigPath, from_dict, load_dataclass
from cell.configs import load_all
from cell.errors import ConfigError


@dataclass(frozen=True)
class Files:
    data: ConfigPath
    cache: ConfigPath
    label: str


@dataclass(frozen=True)
class Probe:
    rate_s: float
    files: Files


def _write(path: Path, data: dict) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(yaml.safe_dump(data), encoding="utf-8")
    return path


def test_relative_paths_resolve_against_the_file_that_names_them(tmp_path, monkeypatch):
    f = _write(tmp_path / "a" / "probe.yaml", {"rate_s": 0.5, "files": {"data": "../d/x.npy", "cache": "", "label": "k"}})
    monkeypatch.chdir(tmp_path)  # not the file's directory: the result must not depend on it
    p = load_dataclass(Probe, "a/probe.yaml")
    assert p.files.data == str(tmp_path / "d" / "x.npy")
    assert p.files.cache == ""  # "" stays "none"
    assert p.files.label == "k"  # a plain string is not a path
    assert load_dataclass(Probe, f) == p


def test_a_variant_replaces_keys_and_keeps_the_base_paths_relative_to_the_base(tmp_path):
    _write(tmp_path / "base" / "probe.yaml", {"rate_s": 0.5, "files": {"data": "d.npy", "cache": "c", "label": "b"}})
    v = _write(tmp_path / "v" / "probe.yaml", {"extends": "../base/probe.yaml", "files": {"cache": "mine"}})
    p = load_dataclass(Probe, v)
    assert p.rate_s == 0.5 and p.files.label == "b"
    assert p.files.data == str(tmp_path / "base" / "d.npy")  # written in the base
    assert p.files.cache == str(tmp_path / "v" / "mine")  # written in the variant


def test_extends_loop_and_unknown_keys_are_named_errors(tmp_path):
    _write(tmp_path / "a.yaml", {"extends": "b.yaml"})
    _write(tmp_path / "b.yaml", {"extends": "a.yaml"})
    with pytest.raises(ConfigError, match="loops"):
        load_dataclass(Probe, tmp_path / "a.yaml")
    bad = _write(tmp_path / "bad.yaml", {"rate_s": 0.5, "files": {"data": "", "cache": "", "label": "", "typo": 1}})
    with pytest.raises(ConfigError, match="unknown keys"):
        load_dataclass(Probe, bad)


def test_given_facts_are_passed_in_and_may_not_be_written_twice(tmp_path):
    f = _write(tmp_path / "p.yaml", {"files": {"data": "", "cache": "", "label": ""}})
    assert load_dataclass(Probe, f, given={"rate_s": 0.008}).rate_s == 0.008
    twice = _write(tmp_path / "q.yaml", {"rate_s": 0.008, "files": {"data": "", "cache": "", "label": ""}})
    with pytest.raises(ConfigError, match="owned by another file"):
        load_dataclass(Probe, twice, given={"rate_s": 0.008})


def test_no_loader_has_a_default_file_name():
    """Every public loader of a YAML file takes its path explicitly."""
    import cell.collision.config
    import cell.grasp.demos
    import cell.grasp.isf
    import cell.model.gripper
    import cell.motion.kinematics
    import cell.motion.trajectory
    import cell.pendant.config
    import cell.perception.clutter
    import cell.perception.localise
    import cell.perception.scene_match
    import cell.physics.config

    modules = [cell.collision.config, cell.grasp.demos, cell.grasp.isf, cell.model.gripper, cell.motion.kinematics,
               cell.motion.trajectory, cell.pendant.config, cell.perception.clutter, cell.perception.localise,
               cell.perception.scene_match, cell.physics.config]
    loaders = [(m.__name__, n, f) for m in modules for n, f in vars(m).items()
               if n.startswith("load_") and inspect.isfunction(f) and f.__module__ == m.__name__]
    assert len(loaders) >= 12
    for mod, name, f in loaders:
        for p in inspect.signature(f).parameters.values():
            assert not (isinstance(p.default, str) and p.default.endswith(".yaml")), f"{mod}.{name}({p.name}={p.default!r})"
    kin = cell.motion.kinematics.Kinematics.from_config
    assert inspect.signature(kin).parameters["path"].default is inspect.Parameter.empty


def test_load_all_reads_the_files_cell_yaml_names(tmp_path):
    """A cell.yaml naming another gripper file: that file is the one loaded."""
    g = yaml.safe_load((CONFIG_DIR / "gripper.yaml").read_text(encoding="utf-8"))
    g["stroke"]["d_max"] = 0.120
    _write(tmp_path / "grippers" / "narrow.yaml", g)
    cell = _write(tmp_path / "cell.yaml", {"extends": str(CELL_YAML), "files": {"gripper": "grippers/narrow.yaml"}})
    mine, repo = load_all(cell), load_all(CELL_YAML)
    assert mine.cell.files.gripper == str(tmp_path / "grippers" / "narrow.yaml")
    assert mine.gripper.config.stroke.d_max == 0.120 != repo.gripper.config.stroke.d_max
    assert mine.planner == repo.planner  # the other files are the repository's, as the base names them
    assert mine.cell.files.planner == repo.cell.files.planner == str(CONFIG_DIR / "planner.yaml")
    assert load_all(cell) is mine  # loaded once while the files are unchanged


def test_in_code_mappings_resolve_against_the_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    p = from_dict(Probe, {"rate_s": 1.0, "files": {"data": "x", "cache": "/abs/c", "label": ""}})
    assert p.files.data == str(tmp_path / "x") and p.files.cache == "/abs/c"
