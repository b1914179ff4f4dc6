"""Shared foundations: SE(3) algebra, the error family, atomic file writes, setups and the records stages pass on."""
