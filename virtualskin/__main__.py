"""``python -m virtualskin`` runs the ``vskin`` command line."""

from virtualskin.cli import main

main()
