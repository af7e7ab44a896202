"""`python -m pipeline run|status [hydra overrides]` — see README.md."""

import sys

from pipeline.cli import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
