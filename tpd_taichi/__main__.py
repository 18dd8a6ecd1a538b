"""``python -m tpd_taichi`` runs the CLI."""

from .cli import entry

entry()
