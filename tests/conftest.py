import sys
from pathlib import Path

# Integration tests share tests/fleet_harness.py.
sys.path.insert(0, str(Path(__file__).resolve().parent))
