"""`python -m pipeline run|status|report [hydra overrides]` — see README.md.

The composition root: the one place that imports the `stages` package (importing it registers every
stage in `pipeline.stage.REGISTRY`). The pipeline's own modules read the registry and never import a
stage, so the pipeline stays below the stages that use it (tests/test_imports.py). A caller that drives
`pipeline.cli` or `pipeline.dag` from Python imports `stages` first, as here.
"""

import sys

import stages  # noqa: F401 — registers the stages
from pipeline.cli import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
