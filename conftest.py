# Makes the flat top-level modules (hev_model, cycles, dp, pasac_lag, ...) importable from tests/ and notebooks/.
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
