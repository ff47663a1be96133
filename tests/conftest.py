"""Test session setup: experiments/ on the import path (the tests share the virtual-fit statistics of
experiments/consistency.py with the Monte Carlo study, and run a tiny pose-set study)."""

import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
if str(EXPERIMENTS) not in sys.path:
    sys.path.append(str(EXPERIMENTS))
