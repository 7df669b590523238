"""Subcommands of the `dbicp` command line (see dbicp_ros.cli)."""
