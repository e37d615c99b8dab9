"""The options several commands share, declared once with their help and units."""

from __future__ import annotations

import argparse

from servohil.argtypes import positive_float

CLOCK_HELP = ("realtime: a SYNC every 1 ms of wall time (default); lockstep: the next SYNC "
              "as soon as the drives have answered, faster than real time and repeatable")


def add_clock(p: argparse.ArgumentParser) -> None:
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="realtime",
                   help=CLOCK_HELP)


def add_reference(p: argparse.ArgumentParser) -> None:
    p.add_argument("--reference", default="paper1",
                   help="paper1 or paper2 (the seed's), circle, or a CSV file of t [s], "
                        "x [rad], y [rad] of motor angle (default paper1)")


def add_duration(p: argparse.ArgumentParser) -> None:
    p.add_argument("--duration", type=positive_float, default=30.0, metavar="S",
                   help="seconds of the reference to run (default 30)")


def add_model(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", default="model",
                   help="the controller's model: a TOML file or a shipped name (plant, model, "
                        "model_sym; default model)")


def add_controller_options(p: argparse.ArgumentParser) -> None:
    """What `control` and `run` give the controller: model, reference, duration, design."""
    add_model(p)
    add_reference(p)
    add_duration(p)
    add_loop_options(p, delay=False, quantize=("round", "shaped"))


def add_loop_options(p: argparse.ArgumentParser, delay: bool = True,
                     quantize: tuple[str, ...] = ("none", "round", "shaped")) -> None:
    """The control law's design choices: the observer, the delay, the torque rounding."""
    p.add_argument("--dob", choices=("none", "sym", "asym"), default=None,
                   help="disturbance observer: none, symmetric or asymmetric LuGre friction "
                        "model (default: asym if the model has fc_neg/fs_neg, else sym)")
    p.add_argument("--dob-gain", choices=("poly", "exact"), default="poly",
                   help="observer gain against velocity: the seed's 4th-degree polynomial "
                        "fit (default) or the exact Riccati table")
    p.add_argument("--dob-discretisation", choices=("seed", "exact"), default="exact",
                   help="observer model over one 1 ms cycle: exact zero-order hold of the "
                        "frozen-velocity model (default; resolves pre-sliding within a "
                        "cycle) or the seed's eq. (13)")
    if delay:
        p.add_argument("--delay", type=int, choices=(0, 1), default=1,
                       help="cycles from measurement to torque: 1 as on a CAN bus with "
                            "synchronous PDOs (default), 0 as in the seed")
    p.add_argument("--quantize", choices=quantize, default="shaped",
                   help="torque command rounded to the bus's steps (per mille of the drive's "
                        "rated torque 0x6076): shaped = with error feedback (default), "
                        "round = plainly"
                        + (", none = not at all (the seed)" if "none" in quantize else ""))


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
