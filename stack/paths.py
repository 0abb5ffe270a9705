"""Where the project's files and the shared real datasets live."""

from __future__ import annotations

import os
from pathlib import Path

REPO_ROOT = Path(__file__).resolve().parent.parent
CONFIG_DIR = REPO_ROOT / "config"
MODELS_DIR = REPO_ROOT / "data" / "models"


def data_root() -> Path:
    """The real-data folder: ``$CURBSIDE_DATA``, else ``../shared/data`` beside the checkout."""
    env = os.environ.get("CURBSIDE_DATA")
    return Path(env) if env else REPO_ROOT.parent / "shared" / "data"
