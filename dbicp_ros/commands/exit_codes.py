"""Exit codes of every `dbicp` subcommand (one convention, used by cli.main).

- EXIT_OK (0): done.
- EXIT_FAILURE (1): the run failed on its inputs (dbicp_ros.errors.InputError: a corrupt
  bag, a missing topic, no ground truth) or could not write its outputs.
- EXIT_USAGE (2): bad arguments or configuration (argparse errors,
  dbicp_ros.errors.ConfigError and ModelError), nothing was run.
- EXIT_STOPPED (3): `dbicp train` only: stopped at its --max-minutes budget after writing
  the checkpoint; the same command with --resume continues.
- EXIT_INTERRUPTED (130): stopped by Ctrl-C (128 + SIGINT); outputs written so far are valid.
"""
EXIT_OK = 0
EXIT_FAILURE = 1
EXIT_USAGE = 2
EXIT_STOPPED = 3
EXIT_INTERRUPTED = 130
