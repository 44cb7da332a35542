"""The `bmocap` command. Each module in this package registers one command group."""
