"""``python -m sim_hw.models [DIR]``: write the static model files (``sim_hw.models``)."""
import sys
from pathlib import Path

from sim_hw.models import MODEL_DIR, write

for path in write(Path(sys.argv[1]) if len(sys.argv) > 1 else MODEL_DIR):
    print(path)
