"""Run a benchmark script against a frozen copy of the package (``$FROZEN/torchrings``),
not the editable install, so that the tree can be edited while it runs:

    FROZEN=/tmp/before python benchmarks/issue19/frozen_run.py SCRIPT [ARGS ...]

The copy needs ``conf/`` inside it for the Hydra scripts: ``git archive COMMIT torchrings
conf | tar -x -C DIR && mv DIR/conf DIR/torchrings/conf``.
"""

import os
import runpy
import sys

sys.path.insert(0, os.environ["FROZEN"])  # before the editable install's finder
script = sys.argv[1]
sys.argv = sys.argv[1:]
sys.path.insert(0, os.path.dirname(os.path.abspath(script)))
runpy.run_path(script, run_name="__main__")
