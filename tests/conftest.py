"""Test-wide settings that must precede any torch import."""

import os

# OpenMP's default busy-waiting makes 2-thread torch 60-300x slower when the two cores are
# shared (other test processes, DDS children); passive waiting avoids it.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
