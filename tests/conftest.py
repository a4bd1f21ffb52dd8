"""Shared test setup: rerun analytics off, no home-directory writes by rerun's CLI."""

from __future__ import annotations

import os
import sys
import tempfile
from pathlib import Path

# rerun 0.41 reads no RERUN_ANALYTICS variable: CI (any value) is what turns its analytics
# off, and XDG dirs in a temp folder keep anything it writes out of the home directory
os.environ.setdefault("CI", "1")
_xdg = tempfile.mkdtemp(prefix="hqm-test-xdg-")
os.environ.setdefault("XDG_CONFIG_HOME", os.path.join(_xdg, "config"))
os.environ.setdefault("XDG_DATA_HOME", os.path.join(_xdg, "data"))
# the testbed's netconvert cache: inside the temp folder, not ~/.cache, during tests
os.environ.setdefault("HQM_CACHE_DIR", os.path.join(_xdg, "cache"))
sys.path.insert(0, str(Path(__file__).parent))
