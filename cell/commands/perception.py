"""`cell` subcommands of the perception area (filled in by that area's work)."""


def add_parser(sub) -> None:
    """Register this area's subcommands on the top-level subparsers."""
