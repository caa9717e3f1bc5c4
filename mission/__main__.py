"""`python -m mission`: the `formation` command (mission.app.cli)."""
import sys

from mission.app.cli import main

sys.exit(main())
