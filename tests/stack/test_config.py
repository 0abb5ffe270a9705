from __future__ import annotations

from pathlib import Path

import pytest
from pydantic import Field

from stack.config import ConfigError, Section, load_section
from stack.launch import StackConfig, load_stack


class Demo(Section):
    rate_hz: float = Field(10.0, gt=0)
    max_range_m: float = 40.0


def test_typo_in_key_names_file_key_and_suggests(tmp_path: Path) -> None:
    f = tmp_path / "node.yaml"
    f.write_text("demo:\n  rate_hz: 5\n  max_rnage_m: 30\n")
    with pytest.raises(ConfigError) as e:
        load_section(Demo, f, key="demo")
    msg = str(e.value)
    assert str(f) in msg and "max_rnage_m" in msg and "max_range_m" in msg and "30" in msg


def test_wrong_type_and_range(tmp_path: Path) -> None:
    f = tmp_path / "node.yaml"
    f.write_text("rate_hz: -1\n")
    with pytest.raises(ConfigError, match=r"rate_hz.*-1"):
        load_section(Demo, f)
    f.write_text("rate_hz: fast\n")
    with pytest.raises(ConfigError, match=r"rate_hz.*'fast'"):
        load_section(Demo, f)


def test_defaults_and_shipped_stack_valid() -> None:
    assert load_section(Demo, None).rate_hz == 10.0
    cfg = load_stack()
    assert isinstance(cfg, StackConfig)


def test_stack_typo_refused(tmp_path: Path) -> None:
    f = tmp_path / "stack.yaml"
    f.write_text("processes:\n  - name: sim\n    module: x\n    restrat: always\n")
    with pytest.raises(ConfigError, match="restrat"):
        load_stack(f)
