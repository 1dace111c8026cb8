"""`python -m rtvla_edge.cli`: the same as the `rtvla-edge` command."""

from rtvla_edge.cli.main import main

main()
