"""Sub-commands of ``synthesize``; each module has ``add_parser(subparsers)``."""
