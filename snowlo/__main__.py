"""``python -m snowlo ...``: the same as the ``snowlo`` command (also under ``torchrun -m snowlo``)."""

from snowlo.launcher import main

main()
