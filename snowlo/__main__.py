"""``python -m snowlo ...``: the same as the ``snowlo`` command (also under ``torchrun -m snowlo``)."""

from snowlo.cli.main import main

main()
