"""`python -m viewer`: the same as the `viewer` console script."""

from viewer.cli import main

main()
