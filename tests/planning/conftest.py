"""Fixtures of the planning tests: the real text encoder and a goal resolver on it."""

from __future__ import annotations

import pytest

from planning.goals import GoalConfig, GoalResolver


@pytest.fixture(scope="session")
def encoder():
    """all-MiniLM-L6-v2 from its wheel, on one thread (skips when it is not installed)."""
    import torch

    torch.set_num_threads(1)
    from perception.text import MiniLMEncoder

    try:
        return MiniLMEncoder()
    except (FileNotFoundError, ImportError, OSError) as exc:
        pytest.skip(f"all-MiniLM-L6-v2 not available: {exc}")


@pytest.fixture(scope="session")
def resolver(encoder):
    return GoalResolver(encoder, GoalConfig())
