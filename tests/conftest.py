"""Shared test setup: rerun analytics off, no home-directory writes by rerun's CLI."""

from __future__ import annotations

import os
import sys
from pathlib import Path

os.environ.setdefault("RERUN_ANALYTICS", "0")
os.environ.setdefault("RERUN_TELEMETRY", "0")
sys.path.insert(0, str(Path(__file__).parent))
