"""``python -m tpd_taichi`` runs the CLI."""

import sys

from .cli import main

sys.exit(main())
