"""Tests for focusgs_warp.config (strict dataclass loading)."""

import enum
from dataclasses import dataclass, field
from typing import Literal

import pytest

from focusgs_warp.config import ConfigError, apply_overrides, from_dict, load_yaml, to_dict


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
