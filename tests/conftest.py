"""Shared test set-up: isolated DDS, headless plotting, one torch thread per process."""

from __future__ import annotations

import os
import random
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

# A unique DDS domain per test run, discovery limited to this host (DEVELOPERS.md):
# parallel runs on one machine never see each other's nodes. Child processes inherit it.
os.environ.setdefault("ROS_DOMAIN_ID", str(random.Random(os.getpid()).randint(1, 100)))
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
os.environ.setdefault("MPLBACKEND", "Agg")
os.environ.setdefault("OMP_NUM_THREADS", "1")
# ament index lookups need the venv prefix (the ROS message packages are wheels there).
_prefix = sys.prefix
if _prefix not in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep):
    os.environ["AMENT_PREFIX_PATH"] = os.pathsep.join(p for p in (_prefix, os.environ.get("AMENT_PREFIX_PATH")) if p)
