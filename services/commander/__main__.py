"""``python -m services.commander cmd vel --vx 0.3`` (same functions as ``wbmpc cmd``)."""
import sys

from services.commander.cli import main

sys.exit(main())
