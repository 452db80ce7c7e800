"""Gain tuning with optax (issue 4). Not built yet: this package is a placeholder
so that the install layout is final; see the README's status section."""
