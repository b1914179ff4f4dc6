"""The `handeye` command line: thin wiring over `pipeline`; everything here is callable from Python."""
