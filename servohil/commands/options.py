"""Options that several subcommands share."""

from __future__ import annotations

import argparse


def add_cache_option(p: argparse.ArgumentParser) -> None:
    """``--no-cache``, for the subcommands that design a controller."""
    p.add_argument("--no-cache", action="store_true",
                   help="design the controller afresh: neither read nor write the design "
                        "cache ($SERVOHIL_CACHE_DIR, else the user's cache directory)")


def apply_cache_option(args: argparse.Namespace) -> None:
    """Turn the design cache off for this process if ``--no-cache`` was given."""
    if getattr(args, "no_cache", False):
        from servohil.controller import design_cache

        design_cache.disable()
