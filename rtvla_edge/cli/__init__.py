"""The `rtvla-edge` command line: commands only, logic in the library below it.

    common.py       shared options (each spelled once), emit/progress, exit codes; imports no command
    main.py         the group, every command registered, errors -> exit codes
    checkpoints.py  init, profiles, info             bundles.py   export, quantize, validate
    offline.py      drive, explain                   signing.py   keygen, sign
    interchange.py  import                           vocab.py     vocab build|coverage
    profile.py      profile                          demo.py      demo
    distill.py      distill, distill-data

`rtvla_edge.cli:main` is the console entry point.
"""

from rtvla_edge.cli.common import EXIT_ERROR, EXIT_OK, EXIT_PARITY, EXIT_USAGE, EXPORT_OPSETS
from rtvla_edge.cli.main import main

__all__ = ["EXIT_ERROR", "EXIT_OK", "EXIT_PARITY", "EXIT_USAGE", "EXPORT_OPSETS", "main"]
