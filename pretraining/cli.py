"""Moved to carlalite_env/cli.py (the lowest package, so every CLI of the repo shares it); re-exported here."""
from carlalite_env.cli import REQUIRED, add_options, build_parser, given_values, option, parse_command, parse_config, run_cli  # noqa: F401
