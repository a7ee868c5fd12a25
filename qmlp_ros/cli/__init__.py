"""The `qmlp` command line: one module per subcommand group, each with `register(subparsers)`."""
