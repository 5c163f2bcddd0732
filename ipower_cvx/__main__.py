"""``python -m ipower_cvx`` runs the ``ipower-cvx`` command."""

from .cli import main

main()
