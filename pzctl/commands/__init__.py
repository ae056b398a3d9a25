"""CLI commands: one module per top-level command, each with register(subparsers)."""
