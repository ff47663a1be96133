"""Test session setup: experiments/ on the import path (the tests share the virtual-fit statistics of
experiments/consistency.py with the Monte Carlo study, and run a tiny pose-set study)."""

import sys
from pathlib import Path

EXPERIMENTS = Path(__file__).resolve().parents[1] / "experiments"
if str(EXPERIMENTS) not in sys.path:
    sys.path.append(str(EXPERIMENTS))

# Hypothesis: a short default run; `--hypothesis-profile=long` (or HYPOTHESIS_PROFILE=long) for a long one.
try:
    import os

    from hypothesis import settings

    settings.register_profile("ci", max_examples=40, derandomize=True)
    settings.register_profile("long", max_examples=3000)
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))
except ImportError:  # the test extras are not installed: the fuzz tests will not be collected either
    pass
