"""Runnable studies: the paper's three experiments (`experiments.paper`)."""
