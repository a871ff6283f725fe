"""``python -m radswarm_tools.impair``: the relay's command line (``radswarm_tools.impair.cli``)."""

from radswarm_tools.impair.cli import main

raise SystemExit(main())
