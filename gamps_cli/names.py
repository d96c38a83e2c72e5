"""Names the command line shows in its help, as plain strings, so that `gamps --help`
needs neither the domain registry nor torch (tests/test_imports.py checks them equal to
`gamps_cli.domains.domain_names()` and `gamps_cli.weighting.WEIGHTINGS`)."""

from __future__ import annotations

DOMAIN_NAMES = ("gridworld", "gridworld-v0", "minigolf", "swimmer")
"""The short env names, in the order of `gamps_cli.domains.domain_names()`."""

WEIGHTINGS = ("ml", "gamps")
"""The model weightings, as `gamps_cli.weighting.WEIGHTINGS`."""
