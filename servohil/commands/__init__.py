"""The command-line entry points: `servohil` and its subcommands, on top of every layer.

Each subcommand's module holds its arguments and its ``main(args)``; `cli` parses and
dispatches, importing only the module of the chosen subcommand.
"""
