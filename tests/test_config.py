"""Tests for focusgs_warp.config (strict dataclass loading)."""

import enum
from dataclasses import dataclass, field
from typing import Literal

import pytest

from focusgs_warp.config import ConfigError, apply_overrides, check_fields, check_layer, from_dict, load_yaml, merge, to_dict


class Mode(enum.Enum):
    A = "a"
    B = "b"


@dataclass(frozen=True)
class Inner:
    n: int = 3
    """a count"""
    size: tuple[int, int] = (2, 4)
    kind: Literal["x", "y"] = "x"

    def __post_init__(self):
        if self.n < 1:
            raise ValueError(f"n: expected >= 1, got {self.n}")


@dataclass(frozen=True)
class Outer:
    lr: float = 1e-4
    mode: Mode = Mode.A
    path: str | None = None
    inner: Inner = field(default_factory=Inner)


def test_nested_load_and_round_trip():
    """Nested values convert (tuple, enum, int->float) and to_dict inverts from_dict."""
    cfg = from_dict(Outer, {"lr": 1, "mode": "b", "inner": {"size": [5, 6], "kind": "y"}})
    assert cfg == Outer(lr=1.0, mode=Mode.B, inner=Inner(size=(5, 6), kind="y"))
    assert from_dict(Outer, to_dict(cfg)) == cfg


def test_errors_name_the_field_path():
    """Unknown keys, wrong types, bad choices and __post_init__ failures name the dotted path."""
    with pytest.raises(ConfigError, match=r"inner\.m: unknown key"):
        from_dict(Outer, {"inner": {"m": 1}})
    with pytest.raises(ConfigError, match=r"inner\.n: expected int, got str"):
        from_dict(Outer, {"inner": {"n": "3"}})
    with pytest.raises(ConfigError, match=r"inner\.kind: expected one of \['x', 'y'\]"):
        from_dict(Outer, {"inner": {"kind": "z"}})
    with pytest.raises(ConfigError, match=r"mode: expected one of \['a', 'b'\]"):
        from_dict(Outer, {"mode": "c"})
    with pytest.raises(ConfigError, match=r"inner\.n: expected >= 1"):
        from_dict(Outer, {"inner": {"n": 0}})
    with pytest.raises(ConfigError, match=r"inner\.size: expected 2 items"):
        from_dict(Outer, {"inner": {"size": [1]}})


def test_yaml_and_overrides(tmp_path):
    """YAML files load strictly and dotted overrides are parsed as YAML values."""
    p = tmp_path / "c.yaml"
    p.write_text("lr: 0.001\ninner:\n  n: 7\n")
    cfg = load_yaml(Outer, str(p), ["inner.kind=y", "path=/x"])
    assert cfg.lr == 0.001 and cfg.inner.n == 7 and cfg.inner.kind == "y" and cfg.path == "/x"
    with pytest.raises(ConfigError, match="expected key.path=value"):
        apply_overrides({}, ["nonsense"])
    with pytest.raises(ConfigError, match="config file not found"):
        load_yaml(Outer, str(tmp_path / "missing.yaml"))


@dataclass(frozen=True)
class Built:
    """A config with the loader's checks in __post_init__ (as every config of the project)."""

    n: int = 1
    mode: Mode = Mode.A
    size: tuple[int, int] = (2, 4)
    inner: Inner = field(default_factory=lambda: Inner(n=5))

    def __post_init__(self):
        check_fields(self)
        if self.n < 1:
            raise ValueError(f"n: expected >= 1, got {self.n}")


def test_check_fields_gives_python_construction_the_loaders_values_and_errors():
    """Built in Python: lists become tuples, strings enums, dicts nested configs; a wrong type is a TypeError too."""
    cfg = Built(mode="b", size=[3, 4], inner={"kind": "y"})
    assert cfg == from_dict(Built, {"mode": "b", "size": [3, 4], "inner": {"kind": "y"}})
    assert cfg.mode is Mode.B and cfg.size == (3, 4) and cfg.inner == Inner(n=5, kind="y") and hash(cfg)
    with pytest.raises(TypeError, match=r"^n: expected int, got str"):
        Built(n="2")
    with pytest.raises(ConfigError, match=r"^mode: expected one of \['a', 'b'\]"):
        Built(mode="c")
    with pytest.raises(ValueError, match=r"^n: expected >= 1"):
        Built(n=0)


def test_a_partial_section_changes_only_its_keys_of_the_fields_default():
    """``inner: {kind: y}`` keeps the parent's default ``Inner(n=5)``, not the class default n=3."""
    assert from_dict(Built, {"inner": {"kind": "y"}}).inner == Inner(n=5, kind="y")
    assert from_dict(Outer, {"inner": {"kind": "y"}}).inner == Inner(kind="y")


def test_check_layer_checks_keys_and_types_without_building():
    """A layer may leave anything out and break a relation between fields; keys and types must be right."""
    check_layer(Outer, {"inner": {"n": 0}})  # a range: checked once the layers are merged
    check_layer(Outer, None)
    with pytest.raises(ConfigError, match=r"^inner\.m: unknown key"):
        check_layer(Outer, {"inner": {"m": 1}})
    with pytest.raises(TypeError, match=r"^lr: expected float, got str"):
        check_layer(Outer, {"lr": "fast"})


def test_merge_puts_a_layer_on_top():
    """Mappings merge key by key; values, lists and null replace; the inputs are not changed."""
    base = {"a": {"b": 1, "c": [1, 2]}, "d": {"e": 1}}
    assert merge(base, {"a": {"c": [3]}, "d": None}) == {"a": {"b": 1, "c": [3]}, "d": None}
    assert merge(base, {"d": {"f": 2}})["d"] == {"e": 1, "f": 2}
    assert base == {"a": {"b": 1, "c": [1, 2]}, "d": {"e": 1}}
